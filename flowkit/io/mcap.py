"""MCAP (ROS 2) stereo recordings: reading image topics lazily, CameraInfo, and writing test/sim files.

Reading makes one cheap first pass that collects only each image message's log time and header stamp
(parsed from the first bytes of the CDR payload, the image itself is not decoded); images are decoded
while iterating, two messages at a time. Left and right frames are paired by header stamp after
correcting a constant left/right offset, within a tolerance (default: half the median frame period;
see :mod:`flowkit.io.stamps`); frames left without a partner are counted in
``unpaired_left``/``unpaired_right`` and reported in ``warnings``.

Topics are chosen with ``left_topic``/``right_topic`` or auto-detected: image topics whose names contain
``left`` and ``right`` (a pair that differs only in that word wins).
"""

from __future__ import annotations

import bisect
import inspect
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from flowkit.calib.ros import CameraInfoFields
from flowkit.errors import InputError
from flowkit.io.source import EpisodeSpec, register_source
from flowkit.io.stamps import (  # noqa: F401  (pair_by_stamp & co. were defined here first)
    ImageReader,
    StampedStereoSource,
    StampPairing,
    median_period_ns,
    pair_by_stamp,
)

IMAGE_SCHEMA = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_SCHEMA = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_SCHEMA = "sensor_msgs/msg/CameraInfo"
SUPPORTED_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16")

_SEP = "=" * 80
_TIME_MSG = "int32 sec\nuint32 nanosec\n"
_HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
_ROI_MSG = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    """A ROS 2 message definition in MCAP's concatenated ``ros2msg`` format (dependencies after '===')."""
    parts = [main.rstrip("\n")]
    for name, text in deps:
        parts.append(f"{_SEP}\nMSG: {name}\n{text.rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


_HEADER_DEPS = (("std_msgs/Header", _HEADER_MSG), ("builtin_interfaces/Time", _TIME_MSG))
IMAGE_MSGDEF = _msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
    "uint8[] data\n",
    *_HEADER_DEPS,
)
COMPRESSED_IMAGE_MSGDEF = _msgdef("std_msgs/Header header\nstring format\nuint8[] data\n", *_HEADER_DEPS)
CAMERA_INFO_MSGDEF = _msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "sensor_msgs/RegionOfInterest roi\n",
    *_HEADER_DEPS,
    ("sensor_msgs/RegionOfInterest", _ROI_MSG),
)

# iter_messages' lower time bound was renamed in mcap 1.3 (start_time is deprecated since).
_STARTING_AT = (
    "starting_at"
    if "starting_at" in inspect.signature(SeekingReader.iter_messages).parameters
    else "start_time"
)


def _why(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _normalize_schema(name: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image`` (ROS 1 style names map to ROS 2)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else name


# ---------------------------------------------------------------------------------------------------------
# Pure helpers: header stamps, pairing, image conversion


def header_stamp_ns(cdr: bytes) -> int:
    """Header stamp (ns) of a CDR-encoded message whose first field is ``std_msgs/Header``.

    Reads only the 4-byte encapsulation header and the ``builtin_interfaces/Time`` that follows, so the
    image payload is never decoded. Raises ValueError on a payload too short to hold a header.
    """
    if len(cdr) < 12:
        raise ValueError(f"CDR payload of {len(cdr)} bytes is too short for a std_msgs/Header")
    little = cdr[1] & 1 == 1  # encapsulation kind: 0x0000 CDR_BE, 0x0001 CDR_LE
    sec, nanosec = struct.unpack_from("<iI" if little else ">iI", cdr, 4)
    return sec * 1_000_000_000 + nanosec


def ros_image_to_rgb(msg: Any, schema_name: str, where: str) -> np.ndarray:
    """Decoded ``sensor_msgs/Image`` or ``CompressedImage`` -> (H, W, 3) uint8 RGB.

    Supports ``SUPPORTED_ENCODINGS`` (16-bit mono is scaled to 8 bits by dropping the low byte) and any
    compressed format OpenCV decodes (JPEG, PNG). ``where`` (``file.mcap:/topic``) names the message in
    errors.
    """
    data = bytes(msg.data) if not isinstance(msg.data, bytes | bytearray) else msg.data
    if _normalize_schema(schema_name) == COMPRESSED_IMAGE_SCHEMA:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
        if bgr is None:
            raise InputError(
                f"{where}: cannot decode CompressedImage (format {msg.format!r}); only JPEG and "
                f"PNG payloads are supported; re-record with image_transport 'compressed'"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 1}.get(encoding)
    if channels is None:
        raise InputError(
            f"{where}: unsupported image encoding {msg.encoding!r}; supported: "
            f"{', '.join(SUPPORTED_ENCODINGS)}; convert the topic (e.g. with image_proc) first"
        )
    depth = 2 if encoding == "mono16" else 1
    row_bytes = width * channels * depth
    if step < row_bytes or len(data) < step * height:
        raise InputError(
            f"{where}: image data holds {len(data)} bytes, too few for {width}x{height} "
            f"{encoding} with step {step}; the message is corrupt"
        )
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)[:, :row_bytes]
    if depth == 2:
        mono16 = rows.copy().view(">u2" if msg.is_bigendian else "<u2").reshape(height, width)
        mono = (mono16 >> 8).astype(np.uint8)
        return np.repeat(mono[:, :, None], 3, axis=2)
    img = rows.reshape(height, width, channels)
    if encoding == "mono8":
        return np.repeat(img, 3, axis=2)
    if encoding in ("bgr8", "bgra8"):
        img = img[:, :, 2::-1]
    return np.ascontiguousarray(img[:, :, :3])


# ---------------------------------------------------------------------------------------------------------
# Topic discovery


def _open(path: Path):
    """(file handle, reader) for ``path``; InputError when it is not a readable MCAP file."""
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise InputError(
            f"{path}: cannot open MCAP file ({_why(exc)}); check the path and its permissions"
        ) from exc
    try:
        reader = make_reader(fh)
        reader.get_header()
    except (McapError, OSError, ValueError, struct.error, EOFError) as exc:
        fh.close()
        raise InputError(
            f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc}); re-record or "
            f"re-export it (`mcap recover` can repair a truncated file)"
        ) from exc
    return fh, reader


def list_topics(path: Path) -> dict[str, str]:
    """``{topic: schema name}`` of every channel in the MCAP at ``path`` (schema names ROS 2 style)."""
    fh, reader = _open(path)
    with fh:
        try:
            summary = reader.get_summary()
        except (McapError, OSError, ValueError, struct.error, EOFError):
            summary = None
        topics: dict[str, str] = {}
        if summary is not None and summary.channels:
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                topics[channel.topic] = _normalize_schema(schema.name) if schema else ""
            return topics
        # Unindexed file (no summary): one streaming pass over the records.
        try:
            for schema, channel, _ in reader.iter_messages(log_time_order=False):
                topics.setdefault(channel.topic, _normalize_schema(schema.name) if schema else "")
        except (McapError, OSError, ValueError, struct.error, EOFError) as exc:
            raise InputError(
                f"{path}: MCAP file is truncated or corrupt ({_why(exc)}); run `mcap recover` on it"
            ) from exc
        return topics


def _side_of(topic: str) -> set[str]:
    """Which of ``left``/``right`` occur in a topic name (case-insensitive substring)."""
    return {side for side in ("left", "right") if side in topic.lower()}


def _mirror(topic: str) -> str:
    return topic.replace("left", "right").replace("Left", "Right").replace("LEFT", "RIGHT")


def select_image_topics(path: Path, topics: dict[str, str | None], *, left: str | None, right: str | None,
                        image_type: str = "sensor_msgs/msg/Image") -> tuple[str, str]:
    """The (left, right) image topics of a recording whose topics are ``{topic: schema}``: the ``Image`` and
    ``CompressedImage`` topics, chosen by :func:`select_side_topics`; none is an :class:`InputError` listing
    what the file has (``image_type`` names the Image type as the recording's ROS version spells it)."""
    image_topics = sorted(t for t, s in topics.items() if s in (IMAGE_SCHEMA, COMPRESSED_IMAGE_SCHEMA))
    if not image_topics:
        present = ", ".join(f"{t} ({s or '?'})" for t, s in sorted(topics.items())) or "none"
        raise InputError(f"{path}: no {image_type} or CompressedImage topics; topics present: {present}; "
                         "record the stereo image topics")
    return select_side_topics(image_topics, left=left, right=right, what="image", path=path, option="topic")


def select_side_topics(
    candidates: list[str], *, left: str | None, right: str | None, what: str, path: Path, option: str
) -> tuple[str, str]:
    """Pick the (left, right) topics among ``candidates`` (explicit choices win; see module docstring)."""
    for name, chosen in (("left", left), ("right", right)):
        if chosen is not None and chosen not in candidates:
            raise InputError(
                f"{path}: {name} {what} topic {chosen!r} not found; {what} topics present: "
                f"{sorted(candidates) or 'none'} (option {name}_{option})"
            )
    lefts = [t for t in candidates if _side_of(t) == {"left"}]
    rights = [t for t in candidates if _side_of(t) == {"right"}]
    if left is not None and right is not None:
        return left, right
    if left is not None:
        if _mirror(left) in candidates and _mirror(left) != left:
            return left, _mirror(left)
        if len(rights) == 1:
            return left, rights[0]
    elif right is not None:
        mirrored = [t for t in lefts if _mirror(t) == right]
        if len(mirrored) == 1:
            return mirrored[0], right
        if len(lefts) == 1:
            return lefts[0], right
    else:
        mirrored = [(t, _mirror(t)) for t in lefts if _mirror(t) in rights]
        if len(mirrored) == 1:
            return mirrored[0]
        if not mirrored and len(lefts) == 1 and len(rights) == 1:
            return lefts[0], rights[0]
    raise InputError(
        f"{path}: cannot tell which {what} topics are left and right among {sorted(candidates)}; pass "
        f"left_{option}=... and right_{option}=... (e.g. --left-topic/--right-topic)"
    )


# ---------------------------------------------------------------------------------------------------------
# Lazy reading


class _TopicCursor:
    """Sequential access to the messages of one topic by ordinal, restarting (by log time) when needed."""

    def __init__(self, path: Path, topic: str, log_times: list[int]) -> None:
        self.path, self.topic, self.log_times = path, topic, log_times
        self._fh, self._reader = _open(path)
        self._iter: Iterator | None = None
        self._next = 0

    def close(self) -> None:
        self._iter = None
        self._fh.close()

    def get(self, ordinal: int):
        """The (schema, channel, message) with this ordinal; InputError when the file ends first."""
        if self._iter is None or ordinal < self._next:
            start = self.log_times[ordinal]
            self._iter = self._reader.iter_messages(topics=[self.topic], **{_STARTING_AT: start})
            self._next = bisect.bisect_left(self.log_times, start)
        try:
            while True:
                item = next(self._iter)
                self._next += 1
                if self._next > ordinal:
                    return item
        except StopIteration:
            raise InputError(
                f"{self.path}:{self.topic}: message {ordinal} seen when indexing is missing now; "
                f"was the file modified while reading?"
            ) from None
        except (McapError, OSError, ValueError, struct.error, EOFError) as exc:
            raise InputError(
                f"{self.path}:{self.topic}: reading message {ordinal} failed ({_why(exc)}); the file is "
                f"corrupt; run `mcap recover` on it"
            ) from exc


class _McapImageReader(ImageReader):
    """Decoded images of one MCAP topic by ordinal (a :class:`_TopicCursor` plus the CDR decoder)."""

    def __init__(self, path: Path, topic: str, log_times: list[int], schema_name: str) -> None:
        self._cursor = _TopicCursor(path, topic, log_times)
        self._factory = DecoderFactory()
        self._path, self._schema_name = path, schema_name

    def close(self) -> None:
        self._cursor.close()

    def image(self, ordinal: int) -> np.ndarray:
        schema, channel, message = self._cursor.get(ordinal)
        where = f"{self._path}:{channel.topic}"
        decoder = self._factory.decoder_for(channel.message_encoding, schema)
        if decoder is None:
            raise InputError(
                f"{where}: messages are not ROS 2 CDR with a ros2msg schema; re-record with ROS 2"
            )
        try:
            msg = decoder(message.data)
        except Exception as exc:  # the CDR decoder raises assorted errors on corrupt payloads
            raise InputError(
                f"{where}: cannot decode message {ordinal} ({type(exc).__name__}: {exc}); the file is corrupt"
            ) from exc
        return ros_image_to_rgb(msg, self._schema_name, where)


@register_source("mcap")
class McapSource(StampedStereoSource):
    """Stereo frames from two ROS 2 image topics of one MCAP file, paired by header stamp.

    Pairing corrects a constant left/right stamp offset (:mod:`flowkit.io.stamps`). Extra attributes:
    see :class:`~flowkit.io.stamps.StampedStereoSource`.
    """

    def __init__(
        self,
        spec: EpisodeSpec,
        *,
        left_topic: str | None = None,
        right_topic: str | None = None,
        stamp_tolerance_s: float | None = None,
        stamp_offset_s: float | None = None,
        **_options,
    ) -> None:
        super().__init__(spec)
        path = spec.files[0]
        topics = list_topics(path)
        self.left_topic, self.right_topic = select_image_topics(path, topics, left=left_topic, right=right_topic)
        self._schemas = {t: topics[t] for t in (self.left_topic, self.right_topic)}

        log_times: dict[str, list[int]] = {self.left_topic: [], self.right_topic: []}
        stamps: dict[str, list[int]] = {self.left_topic: [], self.right_topic: []}
        fh, reader = _open(path)
        with fh:
            try:
                for _, channel, message in reader.iter_messages(topics=[self.left_topic, self.right_topic]):
                    log_times[channel.topic].append(message.log_time)
                    try:
                        stamps[channel.topic].append(header_stamp_ns(message.data))
                    except (ValueError, struct.error) as exc:
                        raise InputError(
                            f"{path}:{channel.topic}: message has no readable header ({_why(exc)}); "
                            f"the file is corrupt"
                        ) from exc
            except (McapError, OSError, struct.error, EOFError) as exc:
                raise InputError(
                    f"{path}: MCAP file is truncated or corrupt ({_why(exc)}); run `mcap recover` on it"
                ) from exc
        self._pair_and_check(path, stamps, log_times, stamp_tolerance_s=stamp_tolerance_s,
                             stamp_offset_s=stamp_offset_s)

    def _image_readers(self) -> tuple[ImageReader, ImageReader]:
        left = _McapImageReader(self._path, self.left_topic, self._log_times[self.left_topic],
                                self._schemas[self.left_topic])
        try:
            right = _McapImageReader(self._path, self.right_topic, self._log_times[self.right_topic],
                                     self._schemas[self.right_topic])
        except InputError:
            left.close()
            raise
        return left, right

    def read_camera_infos(self) -> tuple[CameraInfoFields, CameraInfoFields]:
        """The recording's left/right CameraInfo, in the namespaces of the chosen image topics (else the
        CameraInfo topics named ``left``/``right``)."""
        try:
            return read_camera_infos(self._path, left_topic=self.left_topic, right_topic=self.right_topic)
        except InputError:
            return read_camera_infos(self._path)


# ---------------------------------------------------------------------------------------------------------
# CameraInfo


def _camera_info_for_image(image_topic: str, info_topics: list[str]) -> str | None:
    """The CameraInfo topic sharing the longest namespace with ``image_topic`` (unique), else None."""

    def common(a: str, b: str) -> int:
        n = 0
        for x, y in zip(a.strip("/").split("/"), b.strip("/").split("/")):
            if x != y:
                break
            n += 1
        return n

    scored = sorted(((common(image_topic, t), t) for t in info_topics), reverse=True)
    if not scored or scored[0][0] == 0 or (len(scored) > 1 and scored[1][0] == scored[0][0]):
        return None
    return scored[0][1]


def _field(msg: Any, name: str) -> Any:
    value = getattr(msg, name, None)
    return getattr(msg, name.upper()) if value is None else value


def _camera_info_fields(msg: Any, source: str) -> CameraInfoFields:
    return CameraInfoFields(
        width=int(msg.width),
        height=int(msg.height),
        K=np.asarray(_field(msg, "k"), dtype=np.float64).reshape(3, 3),
        D=np.asarray(_field(msg, "d"), dtype=np.float64).reshape(-1),
        R=np.asarray(_field(msg, "r"), dtype=np.float64).reshape(3, 3),
        P=np.asarray(_field(msg, "p"), dtype=np.float64).reshape(3, 4),
        distortion_model=str(msg.distortion_model),
        frame_id=str(msg.header.frame_id),
        source=source,
    )


def read_camera_infos(
    path: Path, *, left_topic: str | None = None, right_topic: str | None = None
) -> tuple[CameraInfoFields, CameraInfoFields]:
    """The first ``sensor_msgs/msg/CameraInfo`` of the left and of the right camera in an MCAP file.

    ``left_topic``/``right_topic`` may name the CameraInfo topics or the image topics (then the CameraInfo
    topic in the same namespace is used); when omitted, CameraInfo topics are auto-detected by the words
    ``left``/``right``. K and R are returned as (3, 3), P as (3, 4); ``source`` is ``"<path>:<topic>"``.
    Raises :class:`InputError` when no CameraInfo topics are present or a chosen topic holds no message.
    """
    path = Path(path)
    topics = list_topics(path)
    info_topics = sorted(t for t, s in topics.items() if s == CAMERA_INFO_SCHEMA)
    if not info_topics:
        present = ", ".join(f"{t} ({s or '?'})" for t, s in sorted(topics.items())) or "none"
        raise InputError(
            f"{path}: no sensor_msgs/msg/CameraInfo topics; topics present: {present}; provide "
            f"a calibration file next to the recording instead"
        )
    chosen: list[str | None] = []
    for name, topic in (("left", left_topic), ("right", right_topic)):
        if topic is not None and topic not in info_topics:
            info = _camera_info_for_image(topic, info_topics)
            if info is None:
                raise InputError(
                    f"{path}: no CameraInfo topic found for {name} topic {topic!r}; CameraInfo topics "
                    f"present: {info_topics} (pass the CameraInfo topic itself)"
                )
            topic = info
        chosen.append(topic)
    left, right = select_side_topics(
        info_topics, left=chosen[0], right=chosen[1], what="CameraInfo", path=path, option="topic"
    )
    fh, reader = _open(path)
    factory = DecoderFactory()
    result = []
    with fh:
        for topic in (left, right):
            try:
                item = next(iter(reader.iter_messages(topics=[topic])), None)
            except (McapError, OSError, ValueError, struct.error, EOFError) as exc:
                raise InputError(
                    f"{path}:{topic}: reading CameraInfo failed ({_why(exc)}); the file is corrupt"
                ) from exc
            if item is None:
                raise InputError(f"{path}:{topic}: topic holds no CameraInfo message; choose another topic")
            schema, channel, message = item
            msg = factory.decoder_for(channel.message_encoding, schema)(message.data)
            result.append(_camera_info_fields(msg, f"{path}:{topic}"))
    return result[0], result[1]


# ---------------------------------------------------------------------------------------------------------
# Writing


def _stamp_msg(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}


def _camera_info_msg(info: CameraInfoFields, stamp_ns: int) -> dict[str, Any]:
    return {
        "header": {"stamp": _stamp_msg(stamp_ns), "frame_id": info.frame_id},
        "height": int(info.height),
        "width": int(info.width),
        "distortion_model": info.distortion_model,
        "d": [float(x) for x in np.asarray(info.D, dtype=np.float64).reshape(-1)],
        "k": [float(x) for x in np.asarray(info.K, dtype=np.float64).reshape(-1)],
        "r": [float(x) for x in np.asarray(info.R, dtype=np.float64).reshape(-1)],
        "p": [float(x) for x in np.asarray(info.P, dtype=np.float64).reshape(-1)],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _image_msg(
    rgb: np.ndarray, stamp_ns: int, frame_id: str, compressed_format: str | None
) -> dict[str, Any]:
    header = {"stamp": _stamp_msg(stamp_ns), "frame_id": frame_id}
    if compressed_format is None:
        h, w = rgb.shape[:2]
        return {
            "header": header,
            "height": h,
            "width": w,
            "encoding": "rgb8",
            "is_bigendian": 0,
            "step": w * 3,
            "data": np.ascontiguousarray(rgb).tobytes(),
        }
    ext = {"jpeg": ".jpg", "png": ".png"}[compressed_format]
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {compressed_format}")
    return {"header": header, "format": f"rgb8; {compressed_format} compressed bgr8", "data": buf.tobytes()}


def _check_rgb(image: np.ndarray, what: str) -> None:
    if not (
        isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    ):
        raise ValueError(
            f"{what} must be an (H, W, 3) uint8 RGB array, got "
            f"{getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}"
        )


def write_stereo_mcap(
    path: Path,
    frames: Iterable[tuple[float, np.ndarray | None, np.ndarray | None]],
    *,
    left_info: CameraInfoFields,
    right_info: CameraInfoFields,
    compressed: bool = False,
    compressed_format: str = "jpeg",
    left_topic: str = "/stereo/left/image_raw",
    right_topic: str = "/stereo/right/image_raw",
    left_info_topic: str | None = None,
    right_info_topic: str | None = None,
    start_time_ns: int = 0,
    right_stamp_offset_s: float = 0.0,
) -> None:
    """Write a ROS 2 stereo recording to ``path`` (atomically: a temp file renamed at the end).

    ``frames``: ``(stamp_s, left, right)`` with (H, W, 3) uint8 RGB images; either image may be None to
    write only the other side (e.g. to simulate a dropped frame). Header stamps and log times are
    ``start_time_ns + stamp_s * 1e9``. Images are ``sensor_msgs/msg/Image`` (``rgb8``) or, with
    ``compressed=True``, ``sensor_msgs/msg/CompressedImage`` (``compressed_format``: ``"jpeg"`` or ``"png"``).
    With every image, the side's ``sensor_msgs/msg/CameraInfo`` is written to ``*_info_topic`` (default:
    ``camera_info`` next to the image topic, e.g. ``/stereo/left/camera_info``).
    ``right_stamp_offset_s`` is added to the right images' header stamps only (not to their log times):
    a right camera whose driver stamps late, as in recordings whose eyes are offset by a constant.
    """
    if compressed_format not in ("jpeg", "png"):
        raise ValueError(f"compressed_format must be 'jpeg' or 'png', got {compressed_format!r}")
    path = Path(path)
    left_info_topic = left_info_topic or left_topic.rsplit("/", 1)[0] + "/camera_info"
    right_info_topic = right_info_topic or right_topic.rsplit("/", 1)[0] + "/camera_info"
    fmt = compressed_format if compressed else None
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with tmp.open("wb") as fh:
            writer = Ros2Writer(output=fh)
            image_schema = writer.register_msgdef(
                COMPRESSED_IMAGE_SCHEMA if compressed else IMAGE_SCHEMA,
                COMPRESSED_IMAGE_MSGDEF if compressed else IMAGE_MSGDEF,
            )
            info_schema = writer.register_msgdef(CAMERA_INFO_SCHEMA, CAMERA_INFO_MSGDEF)
            sequence = {left_topic: 0, right_topic: 0}
            for k, (stamp_s, left, right) in enumerate(frames):
                stamp_ns = start_time_ns + round(stamp_s * 1e9)
                if stamp_ns < 0:
                    raise ValueError(
                        f"frame {k}: stamp {stamp_s} s gives a negative time; raise start_time_ns"
                    )
                right_ns = stamp_ns + round(right_stamp_offset_s * 1e9)
                for image, topic, info, info_topic, header_ns in (
                    (left, left_topic, left_info, left_info_topic, stamp_ns),
                    (right, right_topic, right_info, right_info_topic, right_ns),
                ):
                    if image is None:
                        continue
                    _check_rgb(image, f"frame {k} {topic}")
                    writer.write_message(
                        info_topic,
                        info_schema,
                        _camera_info_msg(info, header_ns),
                        log_time=stamp_ns,
                        publish_time=stamp_ns,
                        sequence=sequence[topic],
                    )
                    writer.write_message(
                        topic,
                        image_schema,
                        _image_msg(image, header_ns, info.frame_id, fmt),
                        log_time=stamp_ns,
                        publish_time=stamp_ns,
                        sequence=sequence[topic],
                    )
                    sequence[topic] += 1
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
