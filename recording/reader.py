"""Streaming access to one MCAP recording, intact or damaged, without loading it whole.

Two ways in, chosen when the file is opened:

* **indexed** (the file ends with a footer, a summary and chunk indexes, as every finished MCAP
  writer leaves it): messages come from mcap's ``SeekingReader`` in log-time order, restricted
  to a log-time window, so only the chunks that overlap an episode are decompressed.
* **sequential** (no summary, unchunked, or truncated / corrupt): records are read front to
  back by a small loop of our own, so we know the byte offset of every record and can say
  exactly where readable data ends. A *survey* pass at open time lists the channels, counts
  messages and finds the damage before any decoding work is done.

Every message carries its index within its topic over the whole file (log-time order when
indexed, file order otherwise); this is the "frame" that errors and ``source_frame_index`` name.
"""

from __future__ import annotations

import io
import logging
import struct
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Schema
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary

from schemas.errors import InputError

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MAX_CHUNK_BYTES = 4 * 2**30  # a larger uncompressed size than this is a corrupt length field


class IndexedReadError(Exception):
    """The summary looked intact but reading through it failed: reopen the file sequentially."""


@dataclass(frozen=True)
class Damage:
    """Where a truncated or corrupt file stops being readable."""

    offset: int  # byte offset of the first record that could not be read
    file_size: int
    reason: str  # what was wrong there
    last_good_log_time_ns: int | None  # log time of the last message read before the damage
    last_good_topic: str | None
    last_good_index: int | None  # that message's index within its topic

    def describe(self) -> str:
        """One line for an error message or the run report."""
        if self.last_good_log_time_ns is None:
            last = "no message could be read before it"
        else:
            last = (f"the last good message is {self.last_good_topic} #{self.last_good_index} at log time "
                    f"{self.last_good_log_time_ns} ns ({self.last_good_log_time_ns / 1e9:.3f} s)")
        return (f"truncated or corrupt MCAP: readable data ends at byte {self.offset} of {self.file_size}: "
                f"{self.reason}; {last}")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form for ``IngestedEpisode.encoder_stats`` (the run report)."""
        return {"byte_offset": self.offset, "file_size": self.file_size, "reason": self.reason,
                "last_good_log_time_ns": self.last_good_log_time_ns, "last_good_topic": self.last_good_topic}


@dataclass
class TopicInfo:
    """One topic of the file: its type and encoding (from the first channel seen) and message count."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None  # None when the file has no statistics to say


@dataclass(frozen=True)
class RawMessage:
    """An undecoded message with what a decoder and an error message need."""

    topic: str
    index: int  # index within its topic over the whole file
    log_time_ns: int
    message_encoding: str
    schema: Schema | None
    channel_id: int
    data: bytes


class _Damaged(Exception):
    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"opcode 0x{opcode:02x}"


class McapRecording:
    """One MCAP opened for streaming. Raises ``InputError`` at open time for a file that is not
    an MCAP, and for a damaged one unless ``salvage`` is set (then reading stops at the damage
    and ``damage`` says where)."""

    def __init__(self, path: str | Path, *, salvage: bool = False, force_sequential: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("recording not found", file=self.path)
        self.salvage = salvage
        self._file = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            self.file_size = self.path.stat().st_size
            if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise InputError("not an MCAP file (the file does not start with the MCAP magic bytes)",
                                 file=self.path)
            self.damage: Damage | None = None
            self.topics: dict[str, TopicInfo] = {}
            self._summary = None if force_sequential else self._read_summary()
            self.indexed = self._summary is not None
            if self.indexed:
                self._topics_from_summary()
            else:
                self._survey()
        except BaseException:
            self._file.close()
            raise

    # --- opening ------------------------------------------------------------------------------

    def _read_summary(self) -> Summary | None:
        """The summary when the file is finished and chunk-indexed; None means: read sequentially."""
        self._file.seek(-len(MCAP_MAGIC), io.SEEK_END)
        if self.file_size < 2 * len(MCAP_MAGIC) or self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None  # no closing magic: truncated, or still being written
        try:
            self._file.seek(0)
            self._reader = SeekingReader(self._file, validate_crcs=True)
            summary = self._reader.get_summary()
        except Exception as exc:  # noqa: BLE001 - any failure parsing untrusted bytes means "not indexed"
            log.warning("%s: unreadable summary (%s); reading the file sequentially", self.path, exc)
            return None
        if summary is None or not summary.chunk_indexes:
            return None  # unchunked or summary-less: the seeking reader would load the whole file
        return summary

    def _topics_from_summary(self) -> None:
        summary = self._summary
        counts = summary.statistics.channel_message_counts if summary.statistics is not None else None
        for cid, channel in sorted(summary.channels.items()):
            self._add_channel(channel, summary.schemas.get(channel.schema_id),
                              None if counts is None else counts.get(cid, 0))

    def _add_channel(self, channel: Channel, schema: Schema | None, count: int | None) -> None:
        info = self.topics.get(channel.topic)
        if info is None:
            self.topics[channel.topic] = TopicInfo(
                topic=channel.topic,
                schema_name=schema.name if schema is not None else "",
                schema_encoding=schema.encoding if schema is not None else "",
                message_encoding=channel.message_encoding,
                message_count=count,
            )
        elif count is not None and info.message_count is not None:
            info.message_count += count  # several channels (e.g. two publishers) on one topic

    def _survey(self) -> None:
        """Sequential pass over the whole file: channels, message counts, and where damage begins."""
        counts: dict[str, int] = {}
        last: tuple[int, str, int] | None = None
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        data_ended = False
        try:
            for _, record in self._records(channels, schemas):
                if isinstance(record, Message):
                    topic = channels[record.channel_id].topic
                    index = counts.get(topic, 0)
                    counts[topic] = index + 1
                    if last is None or record.log_time >= last[0]:
                        last = (record.log_time, topic, index)
                elif isinstance(record, DataEnd):
                    data_ended = True
        except _Damaged as exc:
            if data_ended:
                # Every message was read; only the summary after the data is damaged.
                log.warning("%s: damaged summary section at byte %d (%s); all messages were read",
                            self.path, exc.offset, exc.reason)
            else:
                self.damage = Damage(exc.offset, self.file_size, exc.reason,
                                     None if last is None else last[0], None if last is None else last[1],
                                     None if last is None else last[2])
        for channel in channels.values():
            if channel.topic not in self.topics:
                self._add_channel(channel, schemas.get(channel.schema_id), counts.get(channel.topic, 0))
        if self.damage is not None:
            if not self.salvage:
                raise InputError(self.damage.describe() + "; rerun with --salvage to convert what precedes the damage",
                                 file=self.path, topic=self.damage.last_good_topic,
                                 frame=self.damage.last_good_index)
            log.warning("%s: %s; salvaging what precedes it", self.path, self.damage.describe())

    def _records(self, channels: dict[int, Channel], schemas: dict[int, Schema]) -> Iterator[tuple[int, object]]:
        """Top-level records (and those inside chunks) in file order, as (record offset, record).

        Fills ``channels`` / ``schemas`` as they appear. Raises ``_Damaged`` where the bytes stop
        making sense: the file ends inside a record, a length field points past the end, a chunk
        fails its CRC or does not decompress, a record does not parse, or there is no footer.
        """
        f = self._file
        offset = len(MCAP_MAGIC)
        first = True
        while True:
            # Seek every time: the caller may use the same file (another iteration) between yields.
            f.seek(offset)
            if offset >= self.file_size:
                raise _Damaged(offset, "the file ends without a footer")
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                raise _Damaged(offset, f"the file ends inside a record header ({len(head)} of 9 bytes)")
            opcode, length = _RECORD_HEAD.unpack(head)
            name = _opcode_name(opcode)
            present = self.file_size - offset - _RECORD_HEAD.size
            if length > present:
                raise _Damaged(offset, f"the file ends inside a {name} record (it declares {length} bytes, "
                                       f"{present} are present)")
            if opcode == 0 or (first and opcode != Opcode.HEADER):
                raise _Damaged(offset, f"expected a record, found {name}")
            first = False
            body = f.read(length)
            stream = ReadDataStream(io.BytesIO(body))
            try:
                if opcode == Opcode.SCHEMA:
                    schema = Schema.read(stream)
                    schemas.setdefault(schema.id, schema)
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(stream)
                    channels.setdefault(channel.id, channel)
                elif opcode == Opcode.MESSAGE:
                    message = Message.read(stream, length)
                    if message.channel_id not in channels:
                        raise ValueError(f"message on unknown channel id {message.channel_id}")
                    yield offset, message
                elif opcode == Opcode.CHUNK:
                    chunk = Chunk.read(stream)
                    if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
                        raise ValueError(f"implausible uncompressed size {chunk.uncompressed_size}")
                    inner = breakup_chunk(chunk, validate_crc=True)
                    for rec in inner:
                        if isinstance(rec, Schema):
                            schemas.setdefault(rec.id, rec)
                        elif isinstance(rec, Channel):
                            channels.setdefault(rec.id, rec)
                        elif isinstance(rec, Message) and rec.channel_id not in channels:
                            raise ValueError(f"message on unknown channel id {rec.channel_id}")
                    # Yield only after the whole chunk checked out: a damaged chunk loses all of it.
                    for rec in inner:
                        if isinstance(rec, Message):
                            yield offset, rec
                elif opcode == Opcode.DATA_END:
                    yield offset, DataEnd.read(stream)
                elif opcode == Opcode.FOOTER:
                    Footer.read(stream)
                    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                        raise _Damaged(offset + _RECORD_HEAD.size + length, "no closing magic after the footer")
                    return
                # Other records (indexes, attachments, metadata, statistics) carry no messages.
            except _Damaged:
                raise
            except Exception as exc:  # noqa: BLE001 - any failure parsing untrusted bytes is damage here
                raise _Damaged(offset, f"corrupt {name} record: {type(exc).__name__}: {exc}") from None
            offset += _RECORD_HEAD.size + length

    # --- reading ------------------------------------------------------------------------------

    def has_messages(self, topic: str) -> bool:
        """Whether the file holds at least one message on ``topic`` (as far as the index or survey says)."""
        info = self.topics.get(topic)
        return info is not None and (info.message_count is None or info.message_count > 0)

    def messages(
        self,
        topics: Collection[str],
        *,
        start_log_ns: int | None = None,
        end_log_ns: int | None = None,
    ) -> Iterator[RawMessage]:
        """Messages on ``topics`` with log time in ``[start_log_ns, end_log_ns]`` (None: unbounded).

        Indexed files yield in log-time order; others in file order, stopping quietly at the
        damage (the constructor has already refused a damaged file unless salvaging).
        """
        wanted = set(topics)
        if self.indexed:
            yield from self._indexed_messages(wanted, start_log_ns, end_log_ns)
        else:
            yield from self._sequential_messages(wanted, start_log_ns, end_log_ns)

    def _sequential_messages(self, wanted: set[str], start: int | None, end: int | None) -> Iterator[RawMessage]:
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        counts: dict[str, int] = {}
        try:
            for _, record in self._records(channels, schemas):
                if not isinstance(record, Message):
                    continue
                channel = channels[record.channel_id]
                if channel.topic not in wanted:
                    continue
                index = counts.get(channel.topic, 0)
                counts[channel.topic] = index + 1
                if (start is not None and record.log_time < start) or (end is not None and record.log_time > end):
                    continue
                yield RawMessage(channel.topic, index, record.log_time, channel.message_encoding,
                                 schemas.get(channel.schema_id), record.channel_id, record.data)
        except _Damaged:
            return  # known from the survey; salvage mode converts what came before

    def _indexed_messages(self, wanted: set[str], start: int | None, end: int | None) -> Iterator[RawMessage]:
        counts = self._counts_before(wanted, start) if start is not None else dict.fromkeys(wanted, 0)
        try:
            for schema, channel, message in self._reader.iter_messages(
                topics=list(wanted), log_time_order=True, starting_at=start,
                ending_before=None if end is None else end + 1,
            ):
                index = counts[channel.topic]
                counts[channel.topic] = index + 1
                yield RawMessage(channel.topic, index, message.log_time, channel.message_encoding, schema,
                                 channel.id, message.data)
        except Exception as exc:  # noqa: BLE001 - corrupt chunk behind an intact index: go sequential
            raise IndexedReadError(f"{type(exc).__name__}: {exc}") from exc

    def _counts_before(self, wanted: set[str], before_ns: int) -> dict[str, int]:
        """Messages per topic logged before ``before_ns``, from the message indexes (no decompression
        unless a chunk has no message index), so that windowed reads still number frames file-wide."""
        summary = self._summary
        ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        counts = dict.fromkeys(wanted, 0)
        try:
            for ci in summary.chunk_indexes:
                if ci.message_start_time >= before_ns:
                    continue
                if not ci.message_index_offsets:
                    self._file.seek(ci.chunk_start_offset + _RECORD_HEAD.size)
                    chunk = Chunk.read(ReadDataStream(self._file))
                    for rec in breakup_chunk(chunk, validate_crc=True):
                        if isinstance(rec, Message) and rec.channel_id in ids and rec.log_time < before_ns:
                            counts[ids[rec.channel_id]] += 1
                    continue
                for cid, topic in ids.items():
                    off = ci.message_index_offsets.get(cid)
                    if off is None:
                        continue
                    self._file.seek(off)
                    opcode, length = _RECORD_HEAD.unpack(self._file.read(_RECORD_HEAD.size))
                    if opcode != Opcode.MESSAGE_INDEX:
                        raise ValueError(f"expected a MessageIndex record at byte {off}, found {_opcode_name(opcode)}")
                    index = MessageIndex.read(ReadDataStream(io.BytesIO(self._file.read(length))))
                    counts[topic] += sum(1 for log_time, _ in index.records if log_time < before_ns)
        except Exception as exc:  # noqa: BLE001 - a broken index: let the caller go sequential
            raise IndexedReadError(f"{type(exc).__name__}: {exc}") from exc
        return counts

    # --- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> McapRecording:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
