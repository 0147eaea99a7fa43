"""Video-pair and side-by-side sources: round trips, exact counts, lazy slicing and error cases."""

from __future__ import annotations

import types
from pathlib import Path

import av
import numpy as np
import pytest
from io_fixtures import H, W, frame_level, make_frames, mean_abs_diff

from flowkit.errors import InputError
from flowkit.io import EpisodeSpec, open_source
from flowkit.io.video import VideoReader, probe_video
from flowkit.io.writers import write_sbs_video, write_video, write_video_pair

N = 6
LOSSY_TOL = 6.0  # mean |difference| in 0..255 levels allowed after h264 at crf 18


def _pair_spec(folder: Path, suffix: str = ".mp4") -> EpisodeSpec:
    return EpisodeSpec(
        name=folder.name,
        path=folder,
        kind="video_pair",
        files=(folder / f"left{suffix}", folder / f"right{suffix}"),
    )


def _sbs_spec(path: Path) -> EpisodeSpec:
    return EpisodeSpec(name=path.stem, path=path, kind="sbs", files=(path,))


@pytest.mark.parametrize("suffix", [".mp4", ".mkv", ".avi", ".mov"])
def test_video_pair_round_trip(tmp_path: Path, suffix: str) -> None:
    left, right = make_frames(N, side="left"), make_frames(N, side="right")
    write_video_pair(tmp_path / "ep", left, right, 30, suffix=suffix)
    src = open_source(_pair_spec(tmp_path / "ep", suffix))
    assert len(src) == N
    assert src.image_size == (W, H)
    assert src.fps == pytest.approx(30.0)
    got = list(src.frames())
    assert [f.index for f in got] == list(range(N))
    assert [f.stamp_s for f in got] == pytest.approx([k / 30 for k in range(N)])
    for k, frame in enumerate(got):
        assert frame.left.shape == (H, W, 3) and frame.left.dtype == np.uint8
        assert mean_abs_diff(frame.left, left[k]) < LOSSY_TOL
        assert mean_abs_diff(frame.right, right[k]) < LOSSY_TOL
        # Ordering: brightness encodes the frame index, the right eye is 9 levels brighter.
        assert frame_level(frame.left) == pytest.approx(20 + 28 * k, abs=3)
        assert frame_level(frame.right) == pytest.approx(29 + 28 * k, abs=3)


def test_frames_is_lazy_generator_and_slices(tmp_path: Path) -> None:
    write_video_pair(tmp_path / "ep", make_frames(N), make_frames(N, side="right"), 30)
    src = open_source(_pair_spec(tmp_path / "ep"))
    gen = src.frames()
    assert isinstance(gen, types.GeneratorType)
    first = next(gen)
    assert first.index == 0
    gen.close()
    assert [f.index for f in src.frames(2, 5)] == [2, 3, 4]
    assert [f.index for f in src.frames(4)] == [4, 5]
    assert [f.index for f in src.frames(-2)] == [4, 5]
    assert list(src.frames(3, 3)) == []
    assert list(src.frames(10, 20)) == []
    # Re-iterable: a second full pass yields the same frames.
    a = [f.left for f in src.frames()]
    b = [f.left for f in src.frames()]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("suffix", [".mp4", ".mkv", ".avi"])
def test_slices_after_seek_match_full_decode(tmp_path: Path, suffix: str) -> None:
    """With keyframes every 5 frames, frames(start, stop) seeks; it must return exactly the same images."""
    frames = make_frames(30)
    for k, img in enumerate(frames):
        img[20:30, k : k + 10] = 255  # moving box: neighbouring frames differ
    path = tmp_path / f"v{suffix}"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt, stream.gop_size = W, H, "yuv420p", 5
        for img in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        container.mux(stream.encode(None))
    reader = VideoReader.open(path)
    assert reader.info.n_frames == 30
    full = list(reader.iter_rgb(0, 30))
    for start, stop in [(1, 4), (7, 12), (23, 30), (29, 30)]:
        part = list(reader.iter_rgb(start, stop))
        assert len(part) == stop - start
        assert all(np.array_equal(p, f) for p, f in zip(part, full[start:stop]))


def test_sbs_split(tmp_path: Path) -> None:
    left, right = make_frames(N, side="left"), make_frames(N, side="right")
    path = tmp_path / "ep_sbs.mp4"
    write_sbs_video(path, left, right, 25)
    src = open_source(_sbs_spec(path))
    assert len(src) == N and src.image_size == (W, H) and src.fps == pytest.approx(25)
    got = list(src.frames())
    for k, frame in enumerate(got):
        assert frame.left.shape == frame.right.shape == (H, W, 3)
        assert mean_abs_diff(frame.left, left[k]) < LOSSY_TOL
        assert mean_abs_diff(frame.right, right[k]) < LOSSY_TOL
        # The red bar is on the left of the left eye and on the right of the right eye.
        assert frame.left[:, 8:16, 0].mean() > 200 and frame.right[:, W - 16 : W - 8, 0].mean() > 200
    assert [f.index for f in src.frames(1, 3)] == [1, 2]


def test_sbs_odd_width_raises(tmp_path: Path) -> None:
    path = tmp_path / "odd_sbs.mkv"
    write_video(path, make_frames(3, width=65), 30, codec="ffv1", pix_fmt="bgr0")
    with pytest.raises(InputError, match=r"odd_sbs\.mkv.*odd width"):
        open_source(_sbs_spec(path))


def test_lossless_video_is_exact(tmp_path: Path) -> None:
    frames = make_frames(4)
    path = tmp_path / "lossless.mkv"
    write_video(path, frames, 30, codec="ffv1", pix_fmt="bgr0")
    reader = VideoReader.open(path)
    assert all(np.array_equal(a, b) for a, b in zip(reader.iter_rgb(0, 4), frames, strict=True))


def test_mismatched_frame_counts_name_both_files(tmp_path: Path) -> None:
    ep = tmp_path / "ep"
    write_video(ep / "left.mp4", make_frames(5), 30)
    write_video(ep / "right.mp4", make_frames(4, side="right"), 30)
    with pytest.raises(InputError) as err:
        open_source(_pair_spec(ep))
    msg = str(err.value)
    assert "left.mp4 has 5" in msg and "right.mp4 has 4" in msg


def test_mismatched_frame_sizes(tmp_path: Path) -> None:
    ep = tmp_path / "ep"
    write_video(ep / "left.mp4", make_frames(4), 30)
    write_video(ep / "right.mp4", make_frames(4, width=32, height=24), 30)
    with pytest.raises(InputError, match="different frame sizes.*64x48.*32x24"):
        open_source(_pair_spec(ep))


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("cut.mp4", {}),  # moov at the end: the cut file does not open
        (
            "cut_faststart.mp4",
            {"container_options": {"movflags": "+faststart"}},
        ),  # index survives, data does not
        ("cut.mkv", {}),
        ("cut.avi", {"codec": "mpeg4"}),
    ],
)
def test_truncated_video_raises(tmp_path: Path, name: str, options: dict) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(8)]  # noise: big packets
    path = tmp_path / name
    write_video(path, frames, 30, **options)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=rf"{name}.*(truncated|corrupt)"):
        reader = VideoReader.open(path)
        list(reader.iter_rgb(0, reader.info.n_frames))


def test_decoding_fewer_frames_than_announced_raises(tmp_path: Path) -> None:
    """Iteration checks the count even when the open-time check was fooled."""
    path = tmp_path / "v.mp4"
    write_video(path, make_frames(4), 30)
    info = probe_video(path)
    lying = VideoReader(type(info)(**{**info.__dict__, "n_frames": 6}))
    with pytest.raises(InputError, match=r"v\.mp4.*announces 6 frames.*only 4"):
        list(lying.iter_rgb(0, 6))


def test_unreadable_video_raises(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mp4"
    path.write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match=r"garbage\.mp4.*cannot open video"):
        open_source(_sbs_spec(path))
    with pytest.raises(InputError, match=r"missing\.mp4.*not found"):
        open_source(_sbs_spec(tmp_path / "missing.mp4"))


def test_file_without_video_stream_raises(tmp_path: Path) -> None:
    path = tmp_path / "audio.mkv"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
        frame.sample_rate = 8000
        container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    with pytest.raises(InputError, match=r"audio\.mkv.*no video stream"):
        open_source(_sbs_spec(path))
