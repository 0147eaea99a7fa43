"""Frame-folder source: natural sort, exact round trip, frame rate and error cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from io_fixtures import H, W, make_frames

from flowkit.errors import InputError
from flowkit.io import discover_episodes, open_source
from flowkit.io.paths import natural_sorted
from flowkit.io.writers import write_frame_dir, write_frame_dirs


def _open(ep: Path, **options):
    (spec,) = discover_episodes(ep)
    assert spec.kind == "frame_dirs"
    return open_source(spec, **options)


def test_natural_sort_orders_numbers_by_value() -> None:
    names = ["frame_10.png", "frame_2.png", "frame_1.png", "Frame_3.png", "frame_100.png"]
    assert [p.name for p in natural_sorted([Path(n) for n in names])] == [
        "frame_1.png",
        "frame_2.png",
        "Frame_3.png",
        "frame_10.png",
        "frame_100.png",
    ]


def test_frame_dirs_round_trip_in_natural_order(tmp_path: Path) -> None:
    n = 12  # frame_2 vs frame_10 ordering only matters past 10 frames
    left, right = make_frames(n), make_frames(n, side="right")
    write_frame_dirs(tmp_path / "ep", left, right, fps=12.5)
    src = _open(tmp_path / "ep")
    assert len(src) == n and src.image_size == (W, H) and src.fps == 12.5 and src.warnings == []
    got = list(src.frames())
    for k, frame in enumerate(got):
        assert frame.index == k and frame.stamp_s == pytest.approx(k / 12.5)
        assert np.array_equal(frame.left, left[k]) and np.array_equal(frame.right, right[k])  # PNG: exact
    assert [f.index for f in src.frames(9, 11)] == [9, 10]
    assert np.array_equal(next(src.frames(10)).left, left[10])


def test_jpeg_frames_and_default_fps_warning(tmp_path: Path) -> None:
    left, right = make_frames(3), make_frames(3, side="right")
    write_frame_dir(tmp_path / "ep" / "left", left, pattern="img{:d}.jpg")
    write_frame_dir(tmp_path / "ep" / "right", right, pattern="img{:d}.jpeg")
    src = _open(tmp_path / "ep")
    assert src.fps == 30.0
    assert len(src.warnings) == 1 and "fps" in src.warnings[0]
    frame = next(src.frames(1))
    assert np.abs(frame.left.astype(int) - left[1]).mean() < 4
    assert _open(tmp_path / "ep", fps=10).fps == 10.0


def test_grey_image_becomes_rgb(tmp_path: Path) -> None:
    import cv2

    for side in ("left", "right"):
        (tmp_path / "ep" / side).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "ep" / side / "0.png"), np.full((H, W), 77, np.uint8))
    frame = next(_open(tmp_path / "ep").frames())
    assert frame.left.shape == (H, W, 3) and (frame.left == 77).all()


def test_mismatched_counts_raise(tmp_path: Path) -> None:
    write_frame_dirs(tmp_path / "ep", make_frames(4), make_frames(3, side="right"))
    with pytest.raises(InputError, match=r"left has 4.*right has 3"):
        _open(tmp_path / "ep")


def test_corrupt_frame_raises_during_iteration(tmp_path: Path) -> None:
    lefts, _ = write_frame_dirs(tmp_path / "ep", make_frames(4), make_frames(4, side="right"))
    lefts[2].write_bytes(b"not a png")
    src = _open(tmp_path / "ep")  # the first frame is fine, so opening succeeds
    assert [f.index for f in src.frames(0, 2)] == [0, 1]
    with pytest.raises(InputError, match=r"frame_2\.png.*cannot decode"):
        list(src.frames())


def test_frame_size_mismatch_raises(tmp_path: Path) -> None:
    write_frame_dirs(tmp_path / "ep", make_frames(2), make_frames(2, side="right", width=32))
    with pytest.raises(InputError, match="frame size mismatch.*64x48.*32x48"):
        _open(tmp_path / "ep")
    write_frame_dirs(tmp_path / "ep2", make_frames(2), make_frames(2, side="right"))
    write_frame_dir(tmp_path / "ep2" / "left", make_frames(1, width=32), pattern="frame_9.png")
    write_frame_dir(tmp_path / "ep2" / "right", make_frames(1, width=32), pattern="frame_9.png")
    with pytest.raises(InputError, match=r"frame_9\.png.*32x48.*64x48"):
        list(_open(tmp_path / "ep2").frames())


def test_empty_frame_folder_raises(tmp_path: Path) -> None:
    write_frame_dirs(tmp_path / "ep", make_frames(2), [])
    (tmp_path / "ep" / "right").mkdir(exist_ok=True)
    with pytest.raises(InputError, match=r"right: folder holds no"):
        _open(tmp_path / "ep")


def test_bad_fps_file_raises(tmp_path: Path) -> None:
    write_frame_dirs(tmp_path / "ep", make_frames(2), make_frames(2, side="right"))
    (tmp_path / "ep" / "fps.txt").write_text("fast\n")
    with pytest.raises(InputError, match=r"fps\.txt.*one number"):
        _open(tmp_path / "ep")


def test_missing_frame_is_named_by_its_file(tmp_path: Path) -> None:
    _, rights = write_frame_dirs(tmp_path / "ep", make_frames(4), make_frames(4, side="right"))
    src = _open(tmp_path / "ep")
    rights[3].unlink()  # deleted after opening (e.g. an unmounted disk)
    with pytest.raises(InputError, match=r"right/frame_3\.png: frame image not found"):
        list(src.frames())
