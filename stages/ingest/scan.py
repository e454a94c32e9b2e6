"""Scanning a recording for its episodes (``/episode`` markers)."""

from __future__ import annotations

from pathlib import Path

from recording.decode import MessageDecoder, Where, check_topic_type, decode_string, stamp_ns
from recording.reader import McapRecording
from schemas.errors import InputError
from schemas.recording import TOPIC_EPISODE, TYPE_STRING, EpisodeSpan
from stages.ingest.open import with_recording
from stages.ingest.rules import Clock, fmt_s


def scan_episodes(mcap_path: str | Path, *, salvage: bool = False) -> list[EpisodeSpan]:
    """The episodes of one recording, from its ``/episode`` markers (time = log time).

    No markers: one whole-file episode (``start_ns = stop_ns = None``). Otherwise one span per
    ``start`` / ``start:<task>`` ... ``stop`` pair. InputError for a ``stop`` without ``start``, a
    second ``start`` before ``stop``, a ``start`` with no ``stop`` before the end of the file, a span
    of zero length, or an unknown command. With ``salvage`` a span cut off by damage ends at the
    damage (``stop_ns = None``).
    """
    path = Path(mcap_path)

    def scan(rec: McapRecording) -> list[EpisodeSpan]:
        if not rec.has_messages(TOPIC_EPISODE):
            return [EpisodeSpan(file=path, index_in_file=0)]
        check_topic_type(rec.topics[TOPIC_EPISODE], TYPE_STRING, path)
        decoder = MessageDecoder(path)
        clock = Clock(path, TOPIC_EPISODE)
        spans: list[EpisodeSpan] = []
        open_start: tuple[int, str | None, int] | None = None  # (time, task, message index)
        for raw in rec.messages([TOPIC_EPISODE]):
            where = Where(path, raw.topic, raw.index)
            msg = decoder.fields(raw)
            t = stamp_ns(msg, raw.log_time_ns, where)
            clock.accept(t, raw.index)  # equal times are fine for markers; only backwards is an error
            text = decode_string(msg, where).strip()
            command, _, rest = text.partition(":")
            command = command.strip().lower()
            if command == "start":
                if open_start is not None:
                    raise where.error(f"'start' at {fmt_s(t)} while the episode started at {fmt_s(open_start[0])} "
                                      f"(frame {open_start[2]}) has no 'stop'", key="data")
                open_start = (t, rest.strip() or None, raw.index)
            elif command == "stop" and not rest.strip():
                if open_start is None:
                    raise where.error(f"'stop' at {fmt_s(t)} without a 'start'", key="data")
                if t <= open_start[0]:
                    raise where.error(f"empty episode: 'stop' at {fmt_s(t)} is not after its 'start' "
                                      f"(frame {open_start[2]})", key="data")
                spans.append(EpisodeSpan(file=path, index_in_file=len(spans), start_ns=open_start[0], stop_ns=t,
                                         task=open_start[1]))
                open_start = None
            else:
                raise where.error(f"unknown episode marker {text!r}; expected 'start', 'start:<task>' or 'stop'",
                                  key="data")
        if open_start is not None:
            if rec.damage is None:
                raise InputError(f"'start' at {fmt_s(open_start[0])} has no 'stop' before the end of the file",
                                 file=path, topic=TOPIC_EPISODE, frame=open_start[2], key="data")
            spans.append(EpisodeSpan(file=path, index_in_file=len(spans), start_ns=open_start[0], stop_ns=None,
                                     task=open_start[1]))
        return spans

    return with_recording(path, salvage, scan)
