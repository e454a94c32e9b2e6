"""Decode contract messages from either encoding, and turn images into arrays.

CDR messages (``ros2msg`` schemas) go through mcap-ros2-support's decoder; JSON messages are
parsed with the same field names, byte arrays as base64 strings. Both come out as the small
typed records below, so the ingest stage never cares which encoding a file used.

Every problem raises ``InputError`` naming file, topic, frame (message index within the topic)
and, where it is about one field, the key.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap_ros2.decoder import DecoderFactory

from recording.reader import RawMessage, TopicInfo
from schemas.calibration import CameraIntrinsics
from schemas.errors import InputError
from schemas.recording import COLOR_ENCODINGS, COMPRESSED_FORMATS, DEPTH_ENCODINGS

MM_PER_M = 1000.0
DEPTH_MAX_MM = 65535  # uint16 ceiling; farther readings are clipped to it


@dataclass(frozen=True)
class Where:
    """Which message a problem is in; makes the ``InputError``."""

    file: Path
    topic: str
    frame: int | None = None

    def error(self, what: str, key: str | None = None) -> InputError:
        return InputError(what, file=self.file, topic=self.topic, frame=self.frame, key=key)


@dataclass(frozen=True)
class ImageMsg:
    stamp_ns: int
    height: int
    width: int
    encoding: str
    is_bigendian: bool
    step: int
    data: bytes


@dataclass(frozen=True)
class CompressedImageMsg:
    stamp_ns: int
    format: str
    data: bytes


@dataclass(frozen=True)
class JointStateMsg:
    stamp_ns: int
    names: list[str]
    positions: list[float]


def type_basename(name: str) -> str:
    """``Image`` for ``sensor_msgs/msg/Image``, ``sensor_msgs/Image`` or ``sensor_msgs.msg.Image``.

    Compared by base name only: JSON writers name their schemas loosely, and the fields decide anyway.
    """
    return name.replace(".", "/").rsplit("/", 1)[-1]


def check_topic_type(info: TopicInfo, expected_type: str, file: Path) -> None:
    """InputError unless the topic's schema names ``expected_type`` and its encoding is readable."""
    if info.message_encoding not in ("cdr", "json"):
        raise InputError(f"unsupported message encoding {info.message_encoding!r} (the contract allows cdr and json)",
                         file=file, topic=info.topic)
    if info.message_encoding == "cdr" and info.schema_encoding != "ros2msg":
        raise InputError(f"CDR messages need a ros2msg schema, found schema encoding {info.schema_encoding!r}",
                         file=file, topic=info.topic)
    if info.schema_name and type_basename(info.schema_name) != type_basename(expected_type):
        raise InputError(f"expected message type {expected_type}, found {info.schema_name}", file=file,
                         topic=info.topic)


class MessageDecoder:
    """Raw message bytes -> field access object (CDR object or JSON dict), one decoder per channel."""

    def __init__(self, file: Path) -> None:
        self.file = file
        self._factory = DecoderFactory()
        self._cdr: dict[int, Any] = {}

    def fields(self, raw: RawMessage) -> Any:
        """The decoded message: attributes (CDR) or a dict (JSON); use ``field()`` to read it."""
        where = Where(self.file, raw.topic, raw.index)
        if raw.message_encoding == "json":
            try:
                value = json.loads(raw.data)
            except (UnicodeDecodeError, ValueError) as exc:
                raise where.error(f"message is not valid JSON: {exc}") from None
            if not isinstance(value, dict):
                raise where.error(f"JSON message must be an object, got {type(value).__name__}")
            return value
        if raw.message_encoding == "cdr":
            decoder = self._cdr.get(raw.channel_id)
            if decoder is None:
                try:
                    decoder = self._factory.decoder_for("cdr", raw.schema)
                except Exception as exc:  # noqa: BLE001 - a broken schema text, reported as such
                    raise where.error(f"cannot parse the ros2msg schema: {exc}", key="schema") from None
                if decoder is None:
                    raise where.error("CDR message without a ros2msg schema", key="schema")
                self._cdr[raw.channel_id] = decoder
            try:
                return decoder(raw.data)
            except Exception as exc:  # noqa: BLE001 - corrupt CDR bytes raise all sorts of errors
                raise where.error(f"message could not be decoded as CDR: {type(exc).__name__}: {exc}") from None
        raise where.error(f"unsupported message encoding {raw.message_encoding!r}")


# --- field access shared by both encodings -------------------------------------------------------

_MISSING = object()


def field(msg: Any, key: str, where: Where, path: str = "") -> Any:
    """``msg.key`` (CDR) or ``msg[key]`` (JSON); InputError naming the key when it is absent."""
    value = msg.get(key, _MISSING) if isinstance(msg, dict) else getattr(msg, key, _MISSING)
    if value is _MISSING:
        raise where.error("missing field", key=f"{path}{key}")
    return value


def as_int(value: Any, key: str, where: Where) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise where.error(f"expected an integer, got {value!r}", key=key)
    return int(value)


def as_str(value: Any, key: str, where: Where) -> str:
    if not isinstance(value, str):
        raise where.error(f"expected a string, got {type(value).__name__}", key=key)
    return value


def as_bytes(value: Any, key: str, where: Where) -> bytes:
    """CDR gives bytes; JSON gives a base64 string (the contract) or, leniently, a list of ints."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=False)
        except (binascii.Error, ValueError) as exc:
            raise where.error(f"byte array is not valid base64: {exc}", key=key) from None
    if isinstance(value, list):
        try:
            return bytes(value)
        except (TypeError, ValueError) as exc:
            raise where.error(f"byte array entries must be 0..255: {exc}", key=key) from None
    raise where.error(f"expected a byte array (base64 string in JSON), got {type(value).__name__}", key=key)


def as_floats(value: Any, key: str, where: Where) -> list[float]:
    """A float array; JSON ``null`` (JSON has no NaN) reads as NaN."""
    if not isinstance(value, (list, tuple)) and not hasattr(value, "__len__"):
        raise where.error(f"expected an array of numbers, got {type(value).__name__}", key=key)
    out: list[float] = []
    for i, x in enumerate(value):
        if x is None:
            out.append(math.nan)
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            out.append(float(x))
        else:
            raise where.error(f"entry {i} is not a number: {x!r}", key=key)
    return out


def stamp_ns(msg: Any, log_time_ns: int, where: Where) -> int:
    """The contract's time: ``header.stamp`` where the message has a header, else the log time."""
    header = msg.get("header", _MISSING) if isinstance(msg, dict) else getattr(msg, "header", _MISSING)
    if header is _MISSING:
        return int(log_time_ns)
    stamp = field(header, "stamp", where, "header.")
    sec = as_int(field(stamp, "sec", where, "header.stamp."), "header.stamp.sec", where)
    if isinstance(stamp, dict) and "nanosec" not in stamp and "nsec" in stamp:
        nanosec_value = stamp["nsec"]  # Foxglove / ROS 1 spelling, accepted on read
    else:
        nanosec_value = field(stamp, "nanosec", where, "header.stamp.")
    nanosec = as_int(nanosec_value, "header.stamp.nanosec", where)
    return sec * 1_000_000_000 + nanosec


# --- typed messages ------------------------------------------------------------------------------

def decode_image(msg: Any, log_time_ns: int, where: Where) -> ImageMsg:
    return ImageMsg(
        stamp_ns=stamp_ns(msg, log_time_ns, where),
        height=as_int(field(msg, "height", where), "height", where),
        width=as_int(field(msg, "width", where), "width", where),
        encoding=as_str(field(msg, "encoding", where), "encoding", where),
        is_bigendian=bool(as_int(field(msg, "is_bigendian", where), "is_bigendian", where)),
        step=as_int(field(msg, "step", where), "step", where),
        data=as_bytes(field(msg, "data", where), "data", where),
    )


def decode_compressed(msg: Any, log_time_ns: int, where: Where) -> CompressedImageMsg:
    return CompressedImageMsg(
        stamp_ns=stamp_ns(msg, log_time_ns, where),
        format=as_str(field(msg, "format", where), "format", where),
        data=as_bytes(field(msg, "data", where), "data", where),
    )


def decode_joint_state(msg: Any, log_time_ns: int, where: Where) -> JointStateMsg:
    names = field(msg, "name", where)
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise where.error("expected a list of joint names", key="name")
    positions = as_floats(field(msg, "position", where), "position", where)
    if len(positions) != len(names):
        raise where.error(f"{len(names)} joint names but {len(positions)} positions", key="position")
    return JointStateMsg(stamp_ns=stamp_ns(msg, log_time_ns, where), names=list(names), positions=positions)


def decode_string(msg: Any, where: Where) -> str:
    return as_str(field(msg, "data", where), "data", where)


def decode_camera_info(msg: Any, where: Where) -> CameraIntrinsics:
    """Intrinsics from ``sensor_msgs/msg/CameraInfo``: K from ``k`` (row-major), D from ``d``."""
    width = as_int(field(msg, "width", where), "width", where)
    height = as_int(field(msg, "height", where), "height", where)
    k = as_floats(field(msg, "k", where), "k", where)
    if len(k) != 9:
        raise where.error(f"expected 9 values, got {len(k)}", key="k")
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        # An all-zero K is ROS's "uncalibrated camera".
        raise where.error(f"K is not a calibrated pinhole matrix (fx={K[0, 0]}, fy={K[1, 1]})", key="k")
    d = np.asarray(as_floats(field(msg, "d", where), "d", where), dtype=np.float64)
    model = as_str(field(msg, "distortion_model", where), "distortion_model", where)
    if not np.all(np.isfinite(d)):
        raise where.error("distortion has NaN or infinite values", key="d")
    # plumb_bob's 5 coefficients are the first 5 of rational_polynomial's 8; other models differ.
    if model not in ("plumb_bob", "rational_polynomial", "") and np.any(d != 0):
        raise where.error(f"unsupported distortion model {model!r} (the contract uses plumb_bob)",
                          key="distortion_model")
    if d.size < 5:
        d = np.concatenate([d, np.zeros(5 - d.size)])
    if width <= 0 or height <= 0:
        raise where.error(f"image size {width}x{height} is empty", key="width")
    return CameraIntrinsics(width=width, height=height, K=K, D=d)


# --- pixels --------------------------------------------------------------------------------------

def _pixels(img: ImageMsg, dtype: np.dtype, channels: int, where: Where) -> np.ndarray:
    """(H, W[, C]) view of the image data honouring ``step`` (row padding) and byte order."""
    if img.height <= 0 or img.width <= 0:
        raise where.error(f"image size {img.width}x{img.height} is empty", key="width")
    bpp = dtype.itemsize * channels
    row_bytes = img.width * bpp
    if img.step < row_bytes:
        raise where.error(f"step {img.step} is less than width*{bpp} = {row_bytes} bytes", key="step")
    need = img.step * (img.height - 1) + row_bytes
    if len(img.data) < need:
        raise where.error(f"{len(img.data)} bytes of pixel data, {img.height} rows of step {img.step} need {need}",
                          key="data")
    dt = dtype.newbyteorder(">" if img.is_bigendian else "<")
    shape = (img.height, img.width) if channels == 1 else (img.height, img.width, channels)
    strides = (img.step, bpp) if channels == 1 else (img.step, bpp, dtype.itemsize)
    return np.ndarray(shape, dtype=dt, buffer=img.data, strides=strides)


def color_to_rgb(img: ImageMsg, where: Where) -> np.ndarray:
    """``rgb8`` / ``bgr8`` -> (H, W, 3) uint8 RGB, a compact copy (the message bytes can go)."""
    enc = img.encoding.lower()
    if enc not in COLOR_ENCODINGS:
        raise where.error(f"unsupported colour encoding {img.encoding!r} (expected one of {COLOR_ENCODINGS})",
                          key="encoding")
    pix = _pixels(img, np.dtype(np.uint8), 3, where)
    if enc == "bgr8":
        pix = pix[..., ::-1]
    return np.ascontiguousarray(pix)


def depth_to_mm(img: ImageMsg, where: Where) -> np.ndarray:
    """``16UC1`` (mm) or ``32FC1`` (m) -> (H, W) uint16 mm; NaN, inf and <= 0 become 0 (no reading)."""
    enc = img.encoding.upper()
    if enc not in DEPTH_ENCODINGS:
        raise where.error(f"unsupported depth encoding {img.encoding!r} (expected one of {DEPTH_ENCODINGS})",
                          key="encoding")
    if enc == "16UC1":
        return _pixels(img, np.dtype(np.uint16), 1, where).astype(np.uint16)  # native order, own copy
    metres = _pixels(img, np.dtype(np.float32), 1, where).astype(np.float64)
    valid = np.isfinite(metres) & (metres > 0)
    mm = np.where(valid, np.rint(np.where(valid, metres, 0.0) * MM_PER_M), 0.0)
    return np.clip(mm, 0, DEPTH_MAX_MM).astype(np.uint16)


def compressed_format(fmt: str, where: Where) -> str:
    """``jpeg`` or ``png`` from a CompressedImage ``format``.

    Also understands image_transport's longer strings such as ``"rgb8; jpeg compressed bgr8"``.
    """
    f = fmt.lower()
    if "jpeg" in f or "jpg" in f:
        return "jpeg"
    if "png" in f:
        return "png"
    raise where.error(f"unsupported compressed format {fmt!r} (expected one of {COMPRESSED_FORMATS})", key="format")


def compressed_to_rgb(img: CompressedImageMsg, where: Where) -> np.ndarray:
    """Decode a jpeg/png colour frame with OpenCV -> (H, W, 3) uint8 RGB."""
    fmt = compressed_format(img.format, where)
    bgr = cv2.imdecode(np.frombuffer(img.data, dtype=np.uint8), cv2.IMREAD_COLOR) if img.data else None
    if bgr is None:
        raise where.error(f"data could not be decoded as {fmt} ({len(img.data)} bytes)", key="data")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
