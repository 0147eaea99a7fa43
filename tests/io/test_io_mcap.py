"""MCAP (ROS 2) source: raw and compressed round trips, stamp pairing, CameraInfo and error cases."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest
from io_fixtures import H, W, frame_level, make_camera_info, make_frames, mean_abs_diff
from mcap_ros2.writer import Writer as Ros2Writer

from flowkit.errors import InputError
from flowkit.io import EpisodeSpec, open_source
from flowkit.io.mcap import (
    IMAGE_MSGDEF,
    IMAGE_SCHEMA,
    header_stamp_ns,
    pair_by_stamp,
    read_camera_infos,
    ros_image_to_rgb,
    write_stereo_mcap,
)

N = 6
FPS = 20.0


def _spec(path: Path) -> EpisodeSpec:
    return EpisodeSpec(name=path.stem, path=path, kind="mcap", files=(path,))


def _write(path: Path, frames, **kw) -> None:
    write_stereo_mcap(
        path, frames, left_info=make_camera_info("left"), right_info=make_camera_info("right"), **kw
    )


def _stereo(n: int = N):
    left, right = make_frames(n), make_frames(n, side="right")
    return [(100.0 + k / FPS, left[k], right[k]) for k in range(n)], left, right


def test_raw_round_trip(tmp_path: Path) -> None:
    frames, left, right = _stereo()
    path = tmp_path / "rec.mcap"
    _write(path, frames)
    src = open_source(_spec(path))
    assert (src.left_topic, src.right_topic) == ("/stereo/left/image_raw", "/stereo/right/image_raw")
    assert len(src) == N and src.image_size == (W, H) and src.fps == pytest.approx(FPS)
    assert src.unpaired_left == src.unpaired_right == 0 and src.warnings == []
    assert src.stamp_tolerance_s == pytest.approx(0.5 / FPS)
    gen = src.frames()
    assert isinstance(gen, types.GeneratorType)
    got = list(gen)
    for k, frame in enumerate(got):
        assert frame.index == k and frame.stamp_s == pytest.approx(k / FPS)
        assert np.array_equal(frame.left, left[k]) and np.array_equal(frame.right, right[k])
    assert [f.index for f in src.frames(2, 4)] == [2, 3]
    assert np.array_equal(next(src.frames(4)).right, right[4])
    # Going backwards restarts the reader: slices in any order give the same frames.
    assert np.array_equal(next(src.frames(1)).left, left[1])


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_round_trip(tmp_path: Path, fmt: str) -> None:
    frames, left, right = _stereo()
    path = tmp_path / "rec.mcap"
    _write(
        path,
        frames,
        compressed=True,
        compressed_format=fmt,
        left_topic="/cam/left/image/compressed",
        right_topic="/cam/right/image/compressed",
    )
    src = open_source(_spec(path))
    assert src.left_topic == "/cam/left/image/compressed" and len(src) == N
    for k, frame in enumerate(src.frames()):
        assert mean_abs_diff(frame.left, left[k]) < 4 and mean_abs_diff(frame.right, right[k]) < 4
        assert frame_level(frame.left) == pytest.approx(20 + 28 * k, abs=3)


def test_pairing_by_stamp_counts_unpaired_frames(tmp_path: Path) -> None:
    left, right = make_frames(N), make_frames(N, side="right")
    period = 1 / FPS
    frames = []
    for k in range(N):
        frames.append((k * period, left[k], None))
        if k == 2:
            continue  # right frame 2 dropped
        # Right stamps lag by 0.2 periods (within the default tolerance of half a period), except frame 4,
        # which lags 0.55 periods: on raw stamps (offset 0) too late for left 4, and right 5 is closer
        # to left 5.
        lag = 0.55 if k == 4 else 0.2
        frames.append(((k + lag) * period, None, right[k]))
    path = tmp_path / "rec.mcap"
    _write(path, frames)
    # The estimated 0.2-period offset brings right 4 within 0.35 periods of left 4: it pairs, correctly.
    estimated = open_source(_spec(path))
    assert estimated.stamp_offset_s == pytest.approx(0.2 * period)
    assert [round((frame_level(f.right) - 29) / 28) for f in estimated.frames()] == [0, 1, 3, 4, 5]
    src = open_source(_spec(path), stamp_offset_s=0.0)
    assert src.stamp_offset_s == 0.0
    assert len(src) == N - 2
    assert (src.unpaired_left, src.unpaired_right) == (2, 1)
    assert len(src.warnings) == 1 and "2 left frames" in src.warnings[0] and "1 right" in src.warnings[0]
    got = list(src.frames())
    assert [round((frame_level(f.left) - 20) / 28) for f in got] == [0, 1, 3, 5]
    assert [round((frame_level(f.right) - 29) / 28) for f in got] == [0, 1, 3, 5]
    assert [f.stamp_s for f in got] == pytest.approx([0, 1 / FPS, 3 / FPS, 5 / FPS])
    # A tolerance tighter than the jitter pairs nothing, which is an error naming the option.
    with pytest.raises(InputError, match="stamp_tolerance_s"):
        open_source(_spec(path), stamp_tolerance_s=0.001, stamp_offset_s=0.0)


def test_pair_by_stamp_unit() -> None:
    result = pair_by_stamp([0, 100, 200, 300], [5, 190, 260, 310, 900], tolerance_ns=20)
    assert result.pairs == ((0, 0), (2, 1), (3, 3))
    assert result.unpaired_left == (1,) and result.unpaired_right == (2, 4)
    # Unsorted input: ordinals refer to the input order, pairs come sorted by stamp.
    result = pair_by_stamp([200, 0], [1, 201], tolerance_ns=5)
    assert result.pairs == ((1, 0), (0, 1))
    # The closer partner wins when two fall inside the tolerance.
    assert pair_by_stamp([100], [92, 99], tolerance_ns=10).pairs == ((0, 1),)


def test_header_stamp_parsed_without_decoding() -> None:
    le = bytes([0, 1, 0, 0]) + (7).to_bytes(4, "little") + (123).to_bytes(4, "little") + b"rest"
    be = bytes([0, 0, 0, 0]) + (7).to_bytes(4, "big") + (123).to_bytes(4, "big")
    assert header_stamp_ns(le) == header_stamp_ns(be) == 7_000_000_123


def test_read_camera_infos_round_trip(tmp_path: Path) -> None:
    frames, _, _ = _stereo(2)
    path = tmp_path / "rec.mcap"
    _write(path, frames)
    left, right = read_camera_infos(path)
    want_l, want_r = make_camera_info("left"), make_camera_info("right")
    for got, want, topic in (
        (left, want_l, "/stereo/left/camera_info"),
        (right, want_r, "/stereo/right/camera_info"),
    ):
        assert (got.width, got.height) == (W, H)
        assert got.K.shape == (3, 3) and got.R.shape == (3, 3) and got.P.shape == (3, 4)
        np.testing.assert_allclose(got.K, want.K)
        np.testing.assert_allclose(got.P, want.P)
        np.testing.assert_allclose(got.D, want.D)
        assert got.frame_id == want.frame_id and got.distortion_model == "plumb_bob"
        assert got.source == f"{path}:{topic}"
    assert right.P[0, 3] == pytest.approx(-51.0 * 0.005)
    # Image topics resolve to the CameraInfo in the same namespace.
    by_image = read_camera_infos(
        path, left_topic="/stereo/left/image_raw", right_topic="/stereo/right/image_raw"
    )
    assert by_image[1].source.endswith("/stereo/right/camera_info")


def test_no_camera_info_raises(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    _write_raw_images(path, "rgb8", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(InputError, match=r"plain\.mcap.*no sensor_msgs/msg/CameraInfo.*/left/image"):
        read_camera_infos(path)


def _write_raw_images(
    path: Path,
    encoding: str,
    pixels: np.ndarray,
    *,
    topics=("/left/image", "/right/image"),
    big_endian: bool = False,
) -> None:
    h, w = pixels.shape[:2]
    data = pixels.tobytes()
    with path.open("wb") as fh:
        writer = Ros2Writer(output=fh)
        schema = writer.register_msgdef(IMAGE_SCHEMA, IMAGE_MSGDEF)
        for k in range(2):
            for topic in topics:
                msg = {
                    "header": {"stamp": {"sec": 1, "nanosec": k * 50_000_000}, "frame_id": ""},
                    "height": h,
                    "width": w,
                    "encoding": encoding,
                    "is_bigendian": int(big_endian),
                    "step": len(data) // h,
                    "data": data,
                }
                writer.write_message(topic, schema, msg, log_time=1_000_000_000 + k * 50_000_000)
        writer.finish()


@pytest.mark.parametrize(
    ("encoding", "pixels", "expected_rgb"),
    [
        ("rgb8", np.array([[[10, 20, 30]]], np.uint8), (10, 20, 30)),
        ("bgr8", np.array([[[10, 20, 30]]], np.uint8), (30, 20, 10)),
        ("rgba8", np.array([[[10, 20, 30, 255]]], np.uint8), (10, 20, 30)),
        ("bgra8", np.array([[[10, 20, 30, 255]]], np.uint8), (30, 20, 10)),
        ("mono8", np.array([[[42]]], np.uint8), (42, 42, 42)),
        ("mono16", np.array([[[0x3412]]], "<u2"), (0x34, 0x34, 0x34)),
    ],
)
def test_image_encodings(tmp_path: Path, encoding: str, pixels: np.ndarray, expected_rgb) -> None:
    path = tmp_path / "enc.mcap"
    _write_raw_images(path, encoding, np.repeat(np.repeat(pixels, 4, axis=0), 6, axis=1))
    src = open_source(_spec(path))
    frame = next(src.frames())
    assert frame.left.shape == (4, 6, 3) and frame.left.dtype == np.uint8
    assert tuple(frame.left[2, 3]) == expected_rgb


def test_image_row_padding_is_dropped() -> None:
    rows = np.arange(2 * 8, dtype=np.uint8).reshape(2, 8)  # step 8, width 2 x 3 channels = 6 used bytes
    msg = types.SimpleNamespace(
        encoding="rgb8", height=2, width=2, step=8, is_bigendian=0, data=rows.tobytes()
    )
    rgb = ros_image_to_rgb(msg, IMAGE_SCHEMA, "x.mcap:/t")
    assert rgb.tolist() == [[[0, 1, 2], [3, 4, 5]], [[8, 9, 10], [11, 12, 13]]]


def test_unsupported_encoding_raises(tmp_path: Path) -> None:
    path = tmp_path / "yuv.mcap"
    _write_raw_images(path, "yuv422", np.zeros((4, 6, 2), np.uint8))
    with pytest.raises(InputError, match=r"yuv\.mcap:/left/image.*unsupported image encoding 'yuv422'.*rgb8"):
        open_source(_spec(path))


def test_no_image_topics_lists_topics(tmp_path: Path) -> None:
    path = tmp_path / "infos.mcap"
    with path.open("wb") as fh:
        writer = Ros2Writer(output=fh)
        schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        writer.write_message("/chatter", schema, {"data": "hi"}, log_time=1)
        writer.finish()
    with pytest.raises(
        InputError, match=r"infos\.mcap.*no sensor_msgs/msg/Image.*/chatter \(std_msgs/msg/String\)"
    ):
        open_source(_spec(path))


def test_topic_selection(tmp_path: Path) -> None:
    path = tmp_path / "multi.mcap"
    frames, _, right = _stereo(3)
    write_stereo_mcap(path, frames, left_info=make_camera_info("left"), right_info=make_camera_info("right"))
    # Auto-detection on an unambiguous file, explicit topics, and swapping the eyes on purpose.
    src = open_source(_spec(path), right_topic="/stereo/right/image_raw")
    assert src.left_topic == "/stereo/left/image_raw"
    swapped = open_source(
        _spec(path), left_topic="/stereo/right/image_raw", right_topic="/stereo/left/image_raw"
    )
    assert np.array_equal(next(swapped.frames()).left, right[0])
    with pytest.raises(InputError, match=r"left image topic '/nope' not found.*/stereo/left/image_raw"):
        open_source(_spec(path), left_topic="/nope")


def test_ambiguous_topics_ask_for_option(tmp_path: Path) -> None:
    path = tmp_path / "amb.mcap"
    _write_raw_images(
        path, "rgb8", np.zeros((4, 6, 3), np.uint8), topics=("/a/left", "/a/right", "/b/left", "/b/right")
    )
    with pytest.raises(InputError, match=r"cannot tell which image topics.*left_topic"):
        open_source(_spec(path))
    assert open_source(_spec(path), left_topic="/b/left").right_topic == "/b/right"


def test_truncated_and_garbage_mcap_raise(tmp_path: Path) -> None:
    frames, _, _ = _stereo()
    path = tmp_path / "rec.mcap"
    _write(path, frames)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.mcap"):
        src = open_source(_spec(cut))
        list(src.frames())
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match=r"bad\.mcap.*not a readable MCAP"):
        open_source(_spec(bad))


def test_frame_size_mismatch_raises(tmp_path: Path) -> None:
    path = tmp_path / "sizes.mcap"
    _write(path, [(0.0, make_frames(1)[0], make_frames(1, width=32)[0])])
    with pytest.raises(InputError, match=r"frame size mismatch.*64x48.*32x48"):
        open_source(_spec(path))
