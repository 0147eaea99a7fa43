"""ROS 1 .bag and ROS 2 .db3 sources: known-answer round trips written with the rosbags writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from io_fixtures import make_camera_info, make_frames, write_stereo_bag

from flowkit.errors import InputError
from flowkit.io import discover_episodes, open_source, scan_episodes
from flowkit.io.rosbag import ros1_header_stamp_ns

W, H, N, FPS = 32, 24, 5, 30.0


def _frames(n: int = N):
    left = make_frames(n, width=W, height=H)
    right = make_frames(n, side="right", width=W, height=H)
    return [(50.0 + k / FPS, left[k], right[k]) for k in range(n)], left, right


def _bag_path(tmp_path: Path, kind: str) -> Path:
    return tmp_path / ("rec.bag" if kind == "rosbag1" else "rec")


@pytest.mark.parametrize("kind", ["rosbag1", "rosbag2"])
def test_bag_round_trip_reads_identical_frames(tmp_path: Path, kind: str) -> None:
    frames, left, right = _frames()
    path = _bag_path(tmp_path, kind)
    write_stereo_bag(path, kind, frames, left_info=make_camera_info("left", width=W, height=H),
                     right_info=make_camera_info("right", width=W, height=H))
    [spec] = discover_episodes(path)
    assert spec.kind == kind
    src = open_source(spec)
    assert (src.left_topic, src.right_topic) == ("/stereo/left/image_raw", "/stereo/right/image_raw")
    assert len(src) == N and src.image_size == (W, H) and src.fps == pytest.approx(FPS)
    assert src.stamp_offset_s == pytest.approx(0.0, abs=1e-6) and src.warnings == []
    got = list(src.frames())
    for k, f in enumerate(got):
        assert np.array_equal(f.left, left[k]) and np.array_equal(f.right, right[k])
        assert f.stamp_s == pytest.approx(k / FPS, abs=1e-6)
    # Restarting in the middle (a second generator) gives the same frames.
    assert np.array_equal(next(src.frames(3)).right, right[3])
    # CameraInfo topics give the calibration, as for MCAP.
    calib = src.embedded_calibration()
    assert calib.image_size == (W, H)
    assert calib.K1[0, 0] == pytest.approx(50.0) and calib.K2[0, 0] == pytest.approx(51.0)
    assert np.linalg.norm(calib.T) == pytest.approx(0.005)


@pytest.mark.parametrize("kind", ["rosbag1", "rosbag2"])
def test_bag_topic_options_and_offset_pairing(tmp_path: Path, kind: str) -> None:
    frames, _, right = _frames(8)
    path = _bag_path(tmp_path, kind)
    write_stereo_bag(path, kind, frames, left_topic="/cam/a_left", right_topic="/cam/b_right",
                     right_stamp_offset_s=0.040)
    [spec] = discover_episodes(path)
    src = open_source(spec, left_topic="/cam/a_left", right_topic="/cam/b_right")
    assert src.stamp_offset_s == pytest.approx(0.040, abs=1e-6)
    assert len(src) == 8
    assert all(np.array_equal(f.right, right[f.index]) for f in src.frames())
    with pytest.raises(InputError, match="left image topic '/nope' not found"):
        open_source(spec, left_topic="/nope")
    with pytest.raises(InputError, match="no sensor_msgs/CameraInfo topics"):
        src.embedded_calibration()


def test_bare_db3_and_corrupt_bag_are_named(tmp_path: Path) -> None:
    db3 = tmp_path / "lonely.db3"
    db3.write_bytes(b"SQLite format 3\x00")
    with pytest.raises(InputError, match=r"lonely\.db3.*metadata\.yaml.*ros2 bag reindex"):
        scan_episodes(db3)
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"not a bag at all")
    [spec] = discover_episodes(bad)
    with pytest.raises(InputError, match=r"bad\.bag: not a readable ROS 1 bag"):
        open_source(spec)


def test_ros1_header_stamp() -> None:
    raw = (9).to_bytes(4, "little") + (7).to_bytes(4, "little") + (123).to_bytes(4, "little") + b"x"
    assert ros1_header_stamp_ns(raw) == 7_000_000_123
