"""Write contract recordings (MCAP) in either encoding the contract allows.

``RecordingWriter`` is the one writer the project uses to *produce* recordings: the sample
generator, tests and anyone who wants to hand-craft a file. It writes the contract's topics with
the contract's message types, either as ROS 2 CDR (``ros2msg`` schemas, via mcap-ros2-support's
writer, i.e. what a ROS 2 rig writes) or as JSON (``jsonschema`` schemas, ``json`` messages,
byte arrays as base64 strings), so a reader can be tested against both from the same inputs.

Time: every typed ``write_*`` takes the message's ``header.stamp`` in ns; the MCAP log time
defaults to the stamp (pass ``log_time_ns`` to model transport latency). ``/episode`` strings
have no header, so their log time *is* their time.

Example::

    with RecordingWriter(tmp_path / "a.mcap", encoding="json") as w:
        w.write_episode(0, "start:pick the cube")
        w.write_color(1_000, rgb)             # (H, W, 3) uint8, RGB order
        w.write_depth(1_000, depth_mm)        # (H, W) uint16 mm -> 16UC1; float32 m -> 32FC1
        w.write_joints(500, names, positions)
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import cv2
import numpy as np
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from schemas.calibration import CameraIntrinsics
from schemas.recording import (
    TOPIC_CAMERA_INFO,
    TOPIC_COLOR,
    TOPIC_COLOR_COMPRESSED,
    TOPIC_DEPTH,
    TOPIC_EPISODE,
    TOPIC_JOINTS,
    TYPE_CAMERA_INFO,
    TYPE_COMPRESSED_IMAGE,
    TYPE_IMAGE,
    TYPE_JOINT_STATE,
    TYPE_STRING,
)

Encoding = Literal["cdr", "json"]

# --- ROS 2 message definitions, in the concatenated form rosbag2 stores as ``ros2msg`` schemas ---

_SEP = "=" * 80
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_ROI = (
    "MSG: sensor_msgs/RegionOfInterest\n"
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
)


def _with_deps(body: str, *deps: str) -> str:
    return "\n".join([body, *[f"{_SEP}\n{d}" for d in deps]])


ROS2_MSGDEFS: dict[str, str] = {
    TYPE_IMAGE: _with_deps(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n",
        _HEADER, _TIME,
    ),
    TYPE_COMPRESSED_IMAGE: _with_deps("std_msgs/Header header\nstring format\nuint8[] data\n", _HEADER, _TIME),
    TYPE_CAMERA_INFO: _with_deps(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n",
        _HEADER, _TIME, _ROI,
    ),
    TYPE_JOINT_STATE: _with_deps(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        _HEADER, _TIME,
    ),
    TYPE_STRING: "string data\n",
}
"""``ros2msg`` schema text per contract message type."""

# --- the same types as JSON Schema (Foxglove's convention: bytes are base64 strings) ---

_J_INT = {"type": "integer"}
_J_NUM = {"type": "number"}
_J_STR = {"type": "string"}
_J_BYTES = {"type": "string", "contentEncoding": "base64"}
_J_HEADER = {
    "type": "object",
    "properties": {
        "stamp": {"type": "object", "properties": {"sec": _J_INT, "nanosec": _J_INT}},
        "frame_id": _J_STR,
    },
}


def _j_obj(title: str, **props: Any) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props}


def _j_arr(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    TYPE_IMAGE: _j_obj(TYPE_IMAGE, header=_J_HEADER, height=_J_INT, width=_J_INT, encoding=_J_STR,
                       is_bigendian=_J_INT, step=_J_INT, data=_J_BYTES),
    TYPE_COMPRESSED_IMAGE: _j_obj(TYPE_COMPRESSED_IMAGE, header=_J_HEADER, format=_J_STR, data=_J_BYTES),
    TYPE_CAMERA_INFO: _j_obj(
        TYPE_CAMERA_INFO, header=_J_HEADER, height=_J_INT, width=_J_INT, distortion_model=_J_STR,
        d=_j_arr(_J_NUM), k=_j_arr(_J_NUM), r=_j_arr(_J_NUM), p=_j_arr(_J_NUM), binning_x=_J_INT,
        binning_y=_J_INT,
        roi={"type": "object", "properties": {"x_offset": _J_INT, "y_offset": _J_INT, "height": _J_INT,
                                              "width": _J_INT, "do_rectify": {"type": "boolean"}}},
    ),
    TYPE_JOINT_STATE: _j_obj(TYPE_JOINT_STATE, header=_J_HEADER, name=_j_arr(_J_STR), position=_j_arr(_J_NUM),
                             velocity=_j_arr(_J_NUM), effort=_j_arr(_J_NUM)),
    TYPE_STRING: _j_obj(TYPE_STRING, data=_J_STR),
}
"""``jsonschema`` schema per contract message type."""


def stamp_dict(stamp_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` for a stamp in ns (sec may be negative; nanosec is always in [0, 1e9))."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def _jsonable(value: Any) -> Any:
    """Message dict -> JSON-ready: bytes become base64 (the contract's rule), arrays become lists."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _float_or_null(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


class RecordingWriter:
    """Writes one contract MCAP; use as a context manager (or call ``close()``).

    ``encoding="cdr"`` goes through mcap-ros2-support's writer (``ros2`` profile); ``"json"``
    through the plain MCAP writer. ``chunked=False`` / ``indexed=False`` (JSON only) write the
    unchunked / summary-less variants that other MCAP writers produce, so readers can be tested
    on those too.
    """

    def __init__(
        self,
        path: str | Path,
        encoding: Encoding = "cdr",
        *,
        chunk_size: int = 1024 * 1024,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        chunked: bool = True,
        indexed: bool = True,
        frame_id: str = "camera_color_optical_frame",
    ) -> None:
        if encoding not in ("cdr", "json"):
            raise ValueError(f"encoding must be 'cdr' or 'json', got {encoding!r}")
        self.path = Path(path)
        self.encoding: Encoding = encoding
        self.frame_id = frame_id
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._closed = False
        if encoding == "cdr":
            if not (chunked and indexed):
                raise ValueError("chunked=False / indexed=False are only available for encoding='json'")
            self._ros2 = Ros2Writer(self._file, chunk_size=chunk_size, compression=comp)
            self._ros2_schemas: dict[str, Any] = {}
        else:
            self._mcap = McapWriter(
                self._file, chunk_size=chunk_size, compression=comp, use_chunking=chunked,
                index_types=IndexType.ALL if indexed else IndexType.NONE, repeat_channels=indexed,
                repeat_schemas=indexed, use_statistics=indexed, use_summary_offsets=indexed,
            )
            self._mcap.start(profile="", library="airexo-adapt RecordingWriter")
            self._json_schemas: dict[str, int] = {}
            self._json_channels: dict[str, int] = {}

    # --- lowest level -------------------------------------------------------------------------

    def write_message(self, topic: str, type_name: str, message: dict[str, Any], log_time_ns: int) -> None:
        """Write one message given as a dict of the ROS 2 field names (bytes for ``uint8[]``)."""
        log_time_ns = int(log_time_ns)
        if self.encoding == "cdr":
            schema = self._ros2_schemas.get(type_name)
            if schema is None:
                schema = self._ros2.register_msgdef(type_name, ROS2_MSGDEFS[type_name])
                self._ros2_schemas[type_name] = schema
            self._ros2.write_message(topic, schema, message, log_time=log_time_ns, publish_time=log_time_ns)
            return
        data = json.dumps(_jsonable(message), allow_nan=True).encode()
        self._mcap.add_message(self._json_channel(topic, type_name), log_time=log_time_ns, data=data,
                               publish_time=log_time_ns)

    def _json_channel(self, topic: str, type_name: str) -> int:
        channel_id = self._json_channels.get(topic)
        if channel_id is None:
            schema_id = self._json_schemas.get(type_name)
            if schema_id is None:
                schema_id = self._mcap.register_schema(type_name, "jsonschema",
                                                       json.dumps(JSON_SCHEMAS[type_name]).encode())
                self._json_schemas[type_name] = schema_id
            channel_id = self._mcap.register_channel(topic, "json", schema_id)
            self._json_channels[topic] = channel_id
        return channel_id

    def write_raw_json(self, topic: str, type_name: str, data: bytes, log_time_ns: int) -> None:
        """A message whose bytes are written as given (JSON files only): for tests of corrupt messages."""
        if self.encoding != "json":
            raise ValueError("write_raw_json needs encoding='json'")
        self._mcap.add_message(self._json_channel(topic, type_name), log_time=int(log_time_ns), data=bytes(data),
                               publish_time=int(log_time_ns))

    def _header(self, stamp_ns: int) -> dict[str, Any]:
        return {"stamp": stamp_dict(stamp_ns), "frame_id": self.frame_id}

    # --- images ---------------------------------------------------------------------------------

    def write_image(
        self,
        topic: str,
        stamp_ns: int,
        *,
        height: int,
        width: int,
        encoding: str,
        step: int,
        data: bytes,
        is_bigendian: int = 0,
        log_time_ns: int | None = None,
    ) -> None:
        """A raw ``sensor_msgs/msg/Image`` with every field given (any encoding; for odd inputs)."""
        msg = {"header": self._header(stamp_ns), "height": int(height), "width": int(width), "encoding": encoding,
               "is_bigendian": int(is_bigendian), "step": int(step), "data": bytes(data)}
        self.write_message(topic, TYPE_IMAGE, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_color(
        self,
        stamp_ns: int,
        rgb: np.ndarray,
        encoding: Literal["rgb8", "bgr8"] = "rgb8",
        *,
        row_padding_bytes: int = 0,
        log_time_ns: int | None = None,
    ) -> None:
        """Colour frame on ``/camera/color/image_raw``; ``rgb`` is (H, W, 3) uint8 in RGB order.

        ``encoding="bgr8"`` stores the channels swapped (as a RealSense does) so that a reader
        must swap them back; ``row_padding_bytes`` pads every row (``step > 3 * width``).
        """
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if encoding not in ("rgb8", "bgr8"):
            raise ValueError(f"encoding must be rgb8 or bgr8, got {encoding!r}")
        pixels = rgb if encoding == "rgb8" else rgb[..., ::-1]
        self._write_pixels(TOPIC_COLOR, stamp_ns, pixels, encoding, row_padding_bytes, log_time_ns)

    def write_depth(
        self,
        stamp_ns: int,
        depth: np.ndarray,
        *,
        row_padding_bytes: int = 0,
        big_endian: bool = False,
        log_time_ns: int | None = None,
    ) -> None:
        """Depth frame on the aligned-depth topic: uint16 (mm) -> ``16UC1``, float32 (m) -> ``32FC1``."""
        depth = np.asarray(depth)
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got {depth.shape}")
        if depth.dtype == np.uint16:
            encoding = "16UC1"
        elif depth.dtype == np.float32:
            encoding = "32FC1"
        else:
            raise ValueError(f"depth must be uint16 (mm) or float32 (m), got {depth.dtype}")
        if big_endian:
            depth = depth.astype(depth.dtype.newbyteorder(">"))
        self._write_pixels(TOPIC_DEPTH, stamp_ns, depth, encoding, row_padding_bytes, log_time_ns,
                           is_bigendian=int(big_endian))

    def _write_pixels(self, topic: str, stamp_ns: int, pixels: np.ndarray, encoding: str, row_padding_bytes: int,
                      log_time_ns: int | None, is_bigendian: int = 0) -> None:
        height, width = pixels.shape[:2]
        rows = np.ascontiguousarray(pixels).reshape(height, -1).view(np.uint8)
        if row_padding_bytes:
            # Padding bytes are deliberately non-zero so that a reader ignoring `step` shows it.
            pad = np.full((height, row_padding_bytes), 0xAB, dtype=np.uint8)
            rows = np.concatenate([rows, pad], axis=1)
        self.write_image(topic, stamp_ns, height=height, width=width, encoding=encoding, step=rows.shape[1],
                         data=rows.tobytes(), is_bigendian=is_bigendian, log_time_ns=log_time_ns)

    def write_color_compressed(
        self,
        stamp_ns: int,
        rgb: np.ndarray,
        fmt: Literal["jpeg", "png"] = "jpeg",
        *,
        jpeg_quality: int = 95,
        log_time_ns: int | None = None,
    ) -> None:
        """Colour frame on ``/camera/color/image_raw/compressed``, encoded with OpenCV."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        if fmt == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        elif fmt == "png":
            ok, buf = cv2.imencode(".png", bgr)
        else:
            raise ValueError(f"fmt must be jpeg or png, got {fmt!r}")
        if not ok:
            raise RuntimeError(f"OpenCV could not encode a {fmt} image")
        self.write_compressed(stamp_ns, fmt, buf.tobytes(), log_time_ns=log_time_ns)

    def write_compressed(self, stamp_ns: int, fmt: str, data: bytes, *, log_time_ns: int | None = None) -> None:
        """A ``sensor_msgs/msg/CompressedImage`` with the given ``format`` string and bytes."""
        msg = {"header": self._header(stamp_ns), "format": fmt, "data": bytes(data)}
        self.write_message(TOPIC_COLOR_COMPRESSED, TYPE_COMPRESSED_IMAGE, msg,
                           stamp_ns if log_time_ns is None else log_time_ns)

    # --- the rest -------------------------------------------------------------------------------

    def write_camera_info(
        self,
        stamp_ns: int,
        intrinsics: CameraIntrinsics,
        *,
        distortion_model: str = "plumb_bob",
        log_time_ns: int | None = None,
    ) -> None:
        """``sensor_msgs/msg/CameraInfo``: K in ``k`` (row-major), D in ``d``, P = [K | 0]."""
        K = np.asarray(intrinsics.K, dtype=np.float64)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        msg = {
            "header": self._header(stamp_ns),
            "height": int(intrinsics.height),
            "width": int(intrinsics.width),
            "distortion_model": distortion_model,
            "d": [float(x) for x in np.asarray(intrinsics.D, dtype=np.float64).reshape(-1)],
            "k": [float(x) for x in K.reshape(-1)],
            "r": [float(x) for x in np.eye(3).reshape(-1)],
            "p": [float(x) for x in P.reshape(-1)],
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        self.write_message(TOPIC_CAMERA_INFO, TYPE_CAMERA_INFO, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_joints(
        self,
        stamp_ns: int,
        names: list[str] | tuple[str, ...],
        positions: np.ndarray | list[float],
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """``/exo/joint_states``: encoder angles (rad) under the contract's names, in any order."""
        positions = [float(p) for p in np.asarray(positions, dtype=np.float64).reshape(-1)]
        if len(positions) != len(names):
            raise ValueError(f"{len(names)} names but {len(positions)} positions")
        msg = {"header": {"stamp": stamp_dict(stamp_ns), "frame_id": ""}, "name": list(names),
               "position": positions, "velocity": [], "effort": []}
        if self.encoding == "json":
            # JSON has no NaN; write null so a NaN reading survives as "not a number" on read.
            msg["position"] = [_float_or_null(p) for p in positions]
        self.write_message(TOPIC_JOINTS, TYPE_JOINT_STATE, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_episode(self, stamp_ns: int, text: str) -> None:
        """``/episode`` marker (``start``, ``start:<task>``, ``stop``); its log time is ``stamp_ns``."""
        self.write_message(TOPIC_EPISODE, TYPE_STRING, {"data": text}, stamp_ns)

    # --- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.encoding == "cdr":
                self._ros2.finish()
            else:
                self._mcap.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
