"""Small synthetic stereo fixtures for tests/io: 64x48 frames whose brightness encodes the frame index."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flowkit.calib.ros import CameraInfoFields

W, H = 64, 48


def make_frames(n: int, *, side: str = "left", width: int = W, height: int = H) -> list[np.ndarray]:
    """``n`` (H, W, 3) uint8 RGB frames; frame k has base level 20 + 28 k, right frames are shifted by 9.

    A bright vertical bar at a side-dependent column lets tests check that SBS halves are not swapped.
    """
    frames = []
    for k in range(n):
        img = np.zeros((height, width, 3), np.uint8)
        img[:] = (20 + 28 * k + (9 if side == "right" else 0)) % 256
        img[:, :, 1] = 60  # green constant: channel order must survive (RGB, not BGR)
        col = 8 if side == "left" else width - 16
        img[:, col : col + 8, 0] = 250
        frames.append(img)
    return frames


def frame_level(img: np.ndarray) -> float:
    """Mean of the blue channel away from the bar: 20 + 28 k (+9 right), robust to lossy coding."""
    return float(img[4:-4, 20:-20, 2].mean())


def mean_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def make_camera_info(
    side: str, *, width: int = W, height: int = H, baseline_m: float = 0.005
) -> CameraInfoFields:
    fx = 50.0 if side == "left" else 51.0
    K = np.array([[fx, 0, width / 2], [0, fx, height / 2], [0, 0, 1]], dtype=np.float64)
    P = np.hstack([K, np.zeros((3, 1))])
    if side == "right":
        P[0, 3] = -fx * baseline_m
    return CameraInfoFields(
        width=width,
        height=height,
        K=K,
        D=np.array([0.1, -0.01, 0.001, 0.0, 0.0]),
        R=np.eye(3),
        P=P,
        distortion_model="plumb_bob",
        frame_id=f"cam_{side}",
    )


def write_stereo_bag(
    path: Path,
    kind: str,
    frames: list[tuple[float, np.ndarray | None, np.ndarray | None]],
    *,
    left_info: CameraInfoFields | None = None,
    right_info: CameraInfoFields | None = None,
    right_stamp_offset_s: float = 0.0,
    left_topic: str = "/stereo/left/image_raw",
    right_topic: str = "/stereo/right/image_raw",
) -> None:
    """Write a stereo recording with the ``rosbags`` writers: ``kind`` "rosbag1" (a ``.bag`` file) or
    "rosbag2" (a bag folder with ``metadata.yaml`` + ``.db3``).

    ``frames``: ``(stamp_s, left, right)`` rgb8 ``sensor_msgs/Image`` messages (None skips that eye);
    with ``left_info``/``right_info`` a ``CameraInfo`` goes to ``.../camera_info`` with every image.
    Log times are the left stamps; right header stamps add ``right_stamp_offset_s``.
    """
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "rosbag1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    T = ts.types
    image_t, info_t = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"

    def header(stamp_ns: int, frame_id: str):
        stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def info_msg(info: CameraInfoFields, stamp_ns: int):
        arrays = {
            "d": np.asarray(info.D, np.float64).reshape(-1),
            "k": np.asarray(info.K, np.float64).reshape(-1),
            "r": np.asarray(info.R, np.float64).reshape(-1),
            "p": np.asarray(info.P, np.float64).reshape(-1),
        }
        if ros1:
            arrays = {k.upper(): v for k, v in arrays.items()}
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T[info_t](header=header(stamp_ns, info.frame_id), height=info.height, width=info.width,
                         distortion_model=info.distortion_model, binning_x=0, binning_y=0, roi=roi, **arrays)

    def serialize(msg, msgtype: str) -> bytes:
        return ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)

    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9)
    with writer:
        conns = {}
        infos = {left_topic: left_info, right_topic: right_info}
        for topic in (left_topic, right_topic):
            conns[topic] = writer.add_connection(topic, image_t, typestore=ts)
            if infos[topic] is not None:
                conns[topic + "#info"] = writer.add_connection(
                    topic.rsplit("/", 1)[0] + "/camera_info", info_t, typestore=ts
                )
        for stamp_s, left, right in frames:
            log_ns = round(stamp_s * 1e9)
            for image, topic, offset in ((left, left_topic, 0.0), (right, right_topic, right_stamp_offset_s)):
                if image is None:
                    continue
                stamp_ns = log_ns + round(offset * 1e9)
                h, w = image.shape[:2]
                msg = T[image_t](header=header(stamp_ns, "cam"), height=h, width=w, encoding="rgb8",
                                 is_bigendian=0, step=w * 3, data=np.ascontiguousarray(image).reshape(-1))
                writer.write(conns[topic], log_ns, serialize(msg, image_t))
                if infos[topic] is not None:
                    writer.write(conns[topic + "#info"], log_ns, serialize(info_msg(infos[topic], stamp_ns), info_t))
