"""ROS 1 ``.bag`` and ROS 2 bag (``metadata.yaml`` + ``.db3``) stereo recordings, read with ``rosbags``.

Same behaviour and options as :mod:`flowkit.io.mcap`: ``sensor_msgs/Image`` or ``CompressedImage``
topics chosen with ``left_topic``/``right_topic`` or auto-detected by the words ``left``/``right``;
left and right frames paired by header stamp after correcting a constant offset
(:mod:`flowkit.io.stamps`); calibration from the recording's ``sensor_msgs/CameraInfo`` topics.
A first pass reads only each message's log time and header stamp (parsed from the first bytes of the
serialized message); images are decoded while iterating.

A ROS 2 bag is the folder ``ros2 bag record`` writes (``metadata.yaml`` and one or more ``.db3`` files);
a bag whose storage is MCAP is read as an MCAP episode.
"""

from __future__ import annotations

import bisect
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from flowkit.calib.ros import CameraInfoFields
from flowkit.errors import InputError
from flowkit.io.mcap import (
    CAMERA_INFO_SCHEMA,
    _camera_info_fields,
    _camera_info_for_image,
    _normalize_schema,
    _why,
    header_stamp_ns,
    ros_image_to_rgb,
    select_image_topics,
    select_side_topics,
)
from flowkit.io.source import EpisodeSpec, register_source
from flowkit.io.stamps import ImageReader, StampedStereoSource

_FIX = {
    "rosbag1": "re-record it or repair it with `rosbag reindex`",
    "rosbag2": "re-record it or repair it with `ros2 bag reindex`",
}


def ros1_header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp (ns) of a ROS 1 serialized message whose first field is ``std_msgs/Header``.

    ROS 1 headers start with ``uint32 seq`` then ``time stamp`` (``uint32 secs``, ``uint32 nsecs``),
    little-endian; the image payload is not touched. Raises ValueError on a too short payload.
    """
    if len(raw) < 12:
        raise ValueError(f"ROS 1 payload of {len(raw)} bytes is too short for a std_msgs/Header")
    sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nsec


class _Bag:
    """One open bag of either kind: connections by topic, raw messages, deserialization."""

    def __init__(self, path: Path, kind: str) -> None:
        self.path, self.kind = path, kind
        try:
            if kind == "rosbag1":
                from rosbags.rosbag1 import Reader

                self.reader = Reader(path)
                self.typestore = get_typestore(Stores.ROS1_NOETIC)
            else:
                from rosbags.rosbag2 import Reader

                self.reader = Reader(path)
                self.typestore = get_typestore(Stores.LATEST)
            self.reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError and assorted parse errors
            raise InputError(f"{path}: not a readable {_kind_name(kind)} ({_why(exc)}); {_FIX[kind]}") from exc
        self.connections: dict[str, list[Any]] = {}
        for conn in self.reader.connections:
            self.connections.setdefault(conn.topic, []).append(conn)

    def close(self) -> None:
        self.reader.close()

    def topics(self) -> dict[str, str]:
        """``{topic: message type}`` (ROS 2 style names, ``sensor_msgs/msg/Image``)."""
        return {t: _normalize_schema(conns[0].msgtype) for t, conns in self.connections.items()}

    def messages(self, topics: list[str], start: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, raw bytes) of ``topics`` in log-time order, from ``start`` (inclusive)."""
        conns = [c for t in topics for c in self.connections[t]]
        try:
            for conn, log_time, raw in self.reader.messages(connections=conns, start=start):
                yield conn.topic, log_time, raw
        except InputError:
            raise
        except Exception as exc:
            raise InputError(
                f"{self.path}: {_kind_name(self.kind)} is truncated or corrupt ({_why(exc)}); {_FIX[self.kind]}"
            ) from exc

    def stamp_ns(self, raw: bytes) -> int:
        return ros1_header_stamp_ns(raw) if self.kind == "rosbag1" else header_stamp_ns(raw)

    def deserialize(self, raw: bytes, topic: str) -> Any:
        msgtype = self.connections[topic][0].msgtype
        if self.kind == "rosbag1":
            return self.typestore.deserialize_ros1(raw, msgtype)
        return self.typestore.deserialize_cdr(raw, msgtype)


def _kind_name(kind: str) -> str:
    return "ROS 1 bag" if kind == "rosbag1" else "ROS 2 bag"


def bag_path(spec: EpisodeSpec) -> Path:
    """What ``rosbags`` opens: the ``.bag`` file, or the ROS 2 bag folder (holding ``metadata.yaml``)."""
    if spec.kind == "rosbag1":
        return spec.files[0]
    return spec.path if spec.path.is_dir() else spec.path.parent


class _BagImageReader(ImageReader):
    """Decoded images of one bag topic by ordinal, reading on from where the last call stopped."""

    def __init__(self, path: Path, kind: str, topic: str, log_times: list[int]) -> None:
        self._bag = _Bag(path, kind)
        self._topic, self._log_times = topic, log_times
        self._schema = self._bag.topics()[topic]
        self._iter: Iterator | None = None
        self._next = 0

    def close(self) -> None:
        self._iter = None
        self._bag.close()

    def image(self, ordinal: int) -> np.ndarray:
        where = f"{self._bag.path}:{self._topic}"
        if self._iter is None or ordinal < self._next:
            start = self._log_times[ordinal]
            self._iter = self._bag.messages([self._topic], start=start)
            self._next = bisect.bisect_left(self._log_times, start)
        raw = None
        for _, _, raw in self._iter:
            self._next += 1
            if self._next > ordinal:
                break
        else:
            raise InputError(
                f"{where}: message {ordinal} seen when indexing is missing now; was the file modified?"
            )
        try:
            msg = self._bag.deserialize(raw, self._topic)
        except Exception as exc:  # the deserializers raise assorted errors on corrupt payloads
            raise InputError(f"{where}: cannot decode message {ordinal} ({_why(exc)}); the file is corrupt") from exc
        return ros_image_to_rgb(msg, self._schema, where)


class RosbagSource(StampedStereoSource):
    """Stereo frames from two image topics of a ROS 1 or ROS 2 bag, paired by header stamp.

    Options and attributes as :class:`~flowkit.io.mcap.McapSource` (see
    :class:`~flowkit.io.stamps.StampedStereoSource`).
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
        path = bag_path(spec)
        self._kind = spec.kind
        bag = _Bag(path, spec.kind)
        try:
            topics = bag.topics()
            self.left_topic, self.right_topic = select_image_topics(path, topics, left=left_topic, right=right_topic,
                                                                    image_type="sensor_msgs/Image")
            log_times: dict[str, list[int]] = {self.left_topic: [], self.right_topic: []}
            stamps: dict[str, list[int]] = {self.left_topic: [], self.right_topic: []}
            for topic, log_time, raw in bag.messages([self.left_topic, self.right_topic]):
                log_times[topic].append(log_time)
                try:
                    stamps[topic].append(bag.stamp_ns(raw))
                except (ValueError, struct.error) as exc:
                    raise InputError(
                        f"{path}:{topic}: message has no readable header ({_why(exc)}); the file is corrupt"
                    ) from exc
        finally:
            bag.close()
        self._pair_and_check(path, stamps, log_times, stamp_tolerance_s=stamp_tolerance_s,
                             stamp_offset_s=stamp_offset_s)

    def _image_readers(self) -> tuple[ImageReader, ImageReader]:
        left = _BagImageReader(self._path, self._kind, self.left_topic, self._log_times[self.left_topic])
        try:
            right = _BagImageReader(self._path, self._kind, self.right_topic, self._log_times[self.right_topic])
        except InputError:
            left.close()
            raise
        return left, right

    def read_camera_infos(self) -> tuple[CameraInfoFields, CameraInfoFields]:
        """The first left and right ``CameraInfo`` of the bag, in the namespaces of the image topics."""
        return read_bag_camera_infos(
            self._path, self._kind, left_topic=self.left_topic, right_topic=self.right_topic
        )


register_source("rosbag1")(RosbagSource)
register_source("rosbag2")(RosbagSource)


def read_bag_camera_infos(
    path: Path, kind: str, *, left_topic: str | None = None, right_topic: str | None = None
) -> tuple[CameraInfoFields, CameraInfoFields]:
    """The first ``sensor_msgs/CameraInfo`` of the left and of the right camera in a bag.

    ``kind``: ``"rosbag1"`` or ``"rosbag2"``. Topics as :func:`flowkit.io.mcap.read_camera_infos`: image
    topics map to the CameraInfo topic in the same namespace; omitted, they are auto-detected.
    """
    bag = _Bag(Path(path), kind)
    try:
        info_topics = sorted(t for t, s in bag.topics().items() if s == CAMERA_INFO_SCHEMA)
        if not info_topics:
            present = ", ".join(f"{t} ({s})" for t, s in sorted(bag.topics().items())) or "none"
            raise InputError(
                f"{path}: no sensor_msgs/CameraInfo topics; topics present: {present}; provide a "
                f"calibration file next to the recording instead"
            )
        chosen = [
            t if t is None or t in info_topics else _camera_info_for_image(t, info_topics)
            for t in (left_topic, right_topic)
        ]
        if None in chosen and (left_topic, right_topic) != (None, None):
            chosen = [None, None]  # image topics outside the CameraInfo namespaces: detect by left/right
        left, right = select_side_topics(
            info_topics, left=chosen[0], right=chosen[1], what="CameraInfo", path=Path(path), option="topic"
        )
        result = []
        for topic in (left, right):
            item = next(iter(bag.messages([topic])), None)
            if item is None:
                raise InputError(f"{path}:{topic}: topic holds no CameraInfo message; choose another topic")
            result.append(_camera_info_fields(bag.deserialize(item[2], topic), f"{path}:{topic}"))
    finally:
        bag.close()
    return result[0], result[1]
