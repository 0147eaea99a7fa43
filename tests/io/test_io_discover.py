"""Episode discovery over mixed folders, sidecar lookup, fingerprints and the discovery errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from io_fixtures import make_camera_info, make_frames

from flowkit.errors import InputError
from flowkit.io import ACCEPTED_FORMS, discover_episodes, open_source
from flowkit.io.mcap import write_stereo_mcap
from flowkit.io.paths import camera_info_pair_partner
from flowkit.io.writers import write_frame_dirs, write_sbs_video, write_video, write_video_pair

N = 4


def _lr(n: int = N):
    return make_frames(n), make_frames(n, side="right")


def _mcap(path: Path, n: int = N) -> None:
    left, right = _lr(n)
    write_stereo_mcap(
        path,
        [(k / 10, left[k], right[k]) for k in range(n)],
        left_info=make_camera_info("left"),
        right_info=make_camera_info("right"),
    )


def test_folder_of_mixed_episodes(tmp_path: Path) -> None:
    root = tmp_path / "data"
    left, right = _lr()
    write_video_pair(root / "ep10_pair", left, right, 30, suffix=".mkv")
    write_frame_dirs(root / "ep2_frames", left, right, fps=30)
    write_sbs_video(root / "ep3_single" / "recording.mp4", left, right, 30)  # folder with exactly one video
    write_sbs_video(root / "ep4_marked" / "cam_sbs.mp4", left, right, 30)
    write_video(root / "ep4_marked" / "overview.mp4", left, 30)  # a second video: the 'sbs' name decides
    _mcap(root / "ep5.mcap")
    write_sbs_video(root / "ep1.avi", left, right, 30)
    (root / "calibration.json").write_text("{}")  # sidecars and unrecognised entries are skipped
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("hi")
    specs = discover_episodes(root)
    assert [(s.name, s.kind) for s in specs] == [
        ("ep1", "sbs"),
        ("ep2_frames", "frame_dirs"),
        ("ep3_single", "sbs"),
        ("ep4_marked", "sbs"),
        ("ep5", "mcap"),
        ("ep10_pair", "video_pair"),
    ]
    by_name = {s.name: s for s in specs}
    assert by_name["ep10_pair"].files == (root / "ep10_pair" / "left.mkv", root / "ep10_pair" / "right.mkv")
    assert by_name["ep4_marked"].files == (root / "ep4_marked" / "cam_sbs.mp4",)
    assert len(by_name["ep2_frames"].files) == 2 * N
    for spec in specs:
        src = open_source(spec)
        assert len(src) == N and src.image_size == (64, 48)
        assert next(src.frames(N - 1)).index == N - 1


@pytest.mark.parametrize("kind", ["video_pair", "frame_dirs", "mcap", "sbs"])
def test_single_episode_paths(tmp_path: Path, kind: str) -> None:
    left, right = _lr()
    ep = tmp_path / "my_episode"
    if kind == "video_pair":
        write_video(ep / "cam_left.mov", left, 30)
        write_video(ep / "cam_right.mov", right, 30)
    elif kind == "frame_dirs":
        write_frame_dirs(ep, left, right)
    elif kind == "mcap":
        _mcap(ep / "bag.mcap")
    else:
        write_sbs_video(ep / "stereo.mkv", left, right, 30)
    (spec,) = discover_episodes(ep)
    assert (spec.name, spec.kind, spec.path) == ("my_episode", kind, ep)


def test_file_given_directly(tmp_path: Path) -> None:
    left, right = _lr()
    write_sbs_video(tmp_path / "take_7.mp4", left, right, 30)
    _mcap(tmp_path / "bag.mcap")
    (spec,) = discover_episodes(tmp_path / "take_7.mp4")
    assert (spec.name, spec.kind) == ("take_7", "sbs")
    (spec,) = discover_episodes(tmp_path / "bag.mcap")
    assert (spec.name, spec.kind) == ("bag", "mcap")


def test_colliding_names_are_made_unique(tmp_path: Path) -> None:
    left, right = _lr()
    write_sbs_video(tmp_path / "ep1.mp4", left, right, 30)
    write_frame_dirs(tmp_path / "ep1", left, right)
    names = [s.name for s in discover_episodes(tmp_path)]
    assert sorted(names) == ["ep1", "ep1_mp4"]


def test_missing_path_raises(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nowhere: input not found"):
        discover_episodes(tmp_path / "nowhere")


def test_empty_folder_raises(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".DS_Store").write_text("")
    with pytest.raises(InputError, match=r"empty: folder is empty; accepted stereo recordings"):
        discover_episodes(tmp_path / "empty")


def test_nothing_recognisable_lists_accepted_forms(tmp_path: Path) -> None:
    folder = tmp_path / "junk"
    folder.mkdir()
    (folder / "notes.txt").write_text("x")
    (folder / "img.png").write_bytes(b"x")
    with pytest.raises(InputError) as err:
        discover_episodes(folder)
    assert "no stereo recording found" in str(err.value) and "notes.txt" in str(err.value)
    assert ACCEPTED_FORMS in str(err.value)
    with pytest.raises(InputError, match=r"notes\.txt: not a stereo recording.*'\.txt'"):
        discover_episodes(folder / "notes.txt")


def test_frame_folders_without_images_raise(tmp_path: Path) -> None:
    (tmp_path / "ep" / "left").mkdir(parents=True)
    (tmp_path / "ep" / "right").mkdir()
    with pytest.raises(InputError, match=r"ep: left/ and right/ hold no"):
        discover_episodes(tmp_path / "ep")


def test_unreadable_episode_file_raises_at_open(tmp_path: Path) -> None:
    (tmp_path / "ep").mkdir()
    (tmp_path / "ep" / "left.mp4").write_bytes(b"\x00" * 64)
    (tmp_path / "ep" / "right.mp4").write_bytes(b"\x00" * 64)
    (spec,) = discover_episodes(tmp_path / "ep")
    with pytest.raises(InputError, match=r"left\.mp4: cannot open video"):
        open_source(spec)


def test_sidecar_lookup(tmp_path: Path) -> None:
    left, right = _lr()
    ep = tmp_path / "ep"
    write_video_pair(ep, left, right, 30)
    src = open_source(discover_episodes(ep)[0])
    assert src.calibration_path() is None and src.prompts_path() is None
    (ep / "left.yaml").write_text("x")
    assert src.calibration_path() is None  # a camera_info pair needs both files
    (ep / "right.yaml").write_text("x")
    assert src.calibration_path() == ep / "left.yaml"
    assert camera_info_pair_partner(ep / "left.yaml") == ep / "right.yaml"
    (ep / "calib.yaml").write_text("x")
    assert src.calibration_path() == ep / "calib.yaml"
    (ep / "calibration.json").write_text("{}")
    assert src.calibration_path() == ep / "calibration.json"
    (ep / "prompts.json").write_text("{}")
    assert src.prompts_path() == ep / "prompts.json"
    # A file episode looks next to the file.
    _mcap(tmp_path / "bag.mcap")
    (tmp_path / "stereo.yaml").write_text("x")
    assert (
        open_source(discover_episodes(tmp_path / "bag.mcap")[0]).calibration_path()
        == tmp_path / "stereo.yaml"
    )


def test_fingerprint_is_stable_and_tracks_content(tmp_path: Path) -> None:
    left, right = _lr()
    ep = tmp_path / "ep"
    write_frame_dirs(ep, left, right)
    fp = open_source(discover_episodes(ep)[0]).fingerprint()
    assert len(fp) == 64 and int(fp, 16) >= 0
    assert open_source(discover_episodes(ep)[0]).fingerprint() == fp  # same files, same key
    moved = tmp_path / "elsewhere" / "ep"
    shutil.copytree(ep, moved)
    assert open_source(discover_episodes(moved)[0]).fingerprint() == fp  # location does not matter
    write_frame_dirs(moved, make_frames(N, side="right"), right)  # same names and sizes? content differs
    assert open_source(discover_episodes(moved)[0]).fingerprint() != fp


def test_mcap_fingerprint_includes_topic_choice(tmp_path: Path) -> None:
    _mcap(tmp_path / "bag.mcap")
    (spec,) = discover_episodes(tmp_path / "bag.mcap")
    a = open_source(spec).fingerprint()
    b = open_source(
        spec, left_topic="/stereo/right/image_raw", right_topic="/stereo/left/image_raw"
    ).fingerprint()
    assert a != b


def test_one_broken_episode_does_not_stop_the_folder(tmp_path: Path) -> None:
    """Empty left/ and right/ in one episode, and an empty episode folder, are reported beside the good one."""
    from flowkit.io import scan_episodes

    root = tmp_path / "data"
    write_frame_dirs(root / "ep1", *_lr(), fps=30)
    (root / "ep2" / "left").mkdir(parents=True)
    (root / "ep2" / "right").mkdir()
    (root / "ep3").mkdir()
    specs, skipped = scan_episodes(root)
    assert [s.name for s in specs] == ["ep1"]
    assert [(s.name, s.empty) for s in skipped] == [("ep2", False), ("ep3", True)]
    assert "ep2: left/ and right/ hold no" in skipped[0].reason
    assert "ep3: empty episode folder" in skipped[1].reason and "remove the folder" in skipped[1].reason
    # the strict form raises for the broken episode (and ignores the empty folder)
    with pytest.raises(InputError, match=r"ep2: left/ and right/ hold no"):
        discover_episodes(root)
    shutil.rmtree(root / "ep2")
    assert [s.name for s in discover_episodes(root)] == ["ep1"]


def test_only_empty_sub_folders_is_nothing_recognisable(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with pytest.raises(InputError, match="no stereo recording found"):
        discover_episodes(tmp_path)


def test_task_folders_are_searched_recursively(tmp_path: Path) -> None:
    root = tmp_path / "videos"
    left, right = _lr()
    write_video_pair(root / "suturing" / "ep1", left, right, fps=10)
    write_video_pair(root / "suturing" / "ep2", left, right, fps=10)
    write_video_pair(root / "knot_tying" / "ep1", left, right, fps=10)
    _mcap(root / "retraction" / "day1" / "ep7.mcap")  # a deeper level (two files: not one episode folder)
    _mcap(root / "retraction" / "day1" / "ep8.mcap")
    (root / "README.txt").write_text("not an episode")
    specs = discover_episodes(root)
    # Names collide across task folders: those get their folder path, the others keep their own name.
    assert [(s.name, s.kind) for s in specs] == [
        ("ep2", "video_pair"), ("ep7", "mcap"), ("ep8", "mcap"), ("knot_tying_ep1", "video_pair"),
        ("suturing_ep1", "video_pair"),
    ]
    assert specs[1].path == root / "retraction" / "day1" / "ep7.mcap"
    assert len(open_source(specs[3])) == N


def test_a_broken_episode_deep_down_is_reported_not_fatal(tmp_path: Path) -> None:
    from flowkit.io import scan_episodes

    root = tmp_path / "videos"
    write_video_pair(root / "task_a" / "ep1", *_lr(), fps=10)
    (root / "task_b" / "ep2" / "left").mkdir(parents=True)
    (root / "task_b" / "ep2" / "right").mkdir()
    specs, skipped = scan_episodes(root)
    assert [s.name for s in specs] == ["ep1"]
    assert [s.name for s in skipped] == ["ep2"] and "hold no" in skipped[0].reason
