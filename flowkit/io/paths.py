"""File-name conventions for stereo recordings: extensions, sidecar names and natural sorting.

This module is the one place these names are spelled; :mod:`flowkit.io.discover`, the sources and
``docs/inputs.md`` all follow it.
"""

from __future__ import annotations

import re
from pathlib import Path

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".avi", ".mkv", ".mov")
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
MCAP_SUFFIXES: tuple[str, ...] = (".mcap",)
ROSBAG1_SUFFIXES: tuple[str, ...] = (".bag",)
# A ROS 2 bag is a folder: this metadata file plus its SQLite ``.db3`` storage files.
ROSBAG2_METADATA = "metadata.yaml"
ROSBAG2_SUFFIXES: tuple[str, ...] = (".db3",)

# A single calibration file next to the recording, in order of preference.
CALIBRATION_NAMES: tuple[str, ...] = (
    "calibration.json",
    "calib.json",
    "calibration.yaml",
    "calibration.yml",
    "calibration.xml",
    "calib.yaml",
    "calib.yml",
    "calib.xml",
    "stereo.yaml",
)
# A pair of ROS camera_info YAML files (left, right); calibration_path() returns the left one and the
# reader finds the right one with :func:`camera_info_pair_partner`.
CAMERA_INFO_PAIRS: tuple[tuple[str, str], ...] = (
    ("left.yaml", "right.yaml"),
    ("camera_info_left.yaml", "camera_info_right.yaml"),
)
PROMPTS_NAME = "prompts.json"
# Optional frame rate of a frame-folder episode: a text file holding one number (frames per second).
FPS_NAME = "fps.txt"
# Words in a video file name that mark it as one side-by-side stereo video.
SBS_WORDS: tuple[str, ...] = ("sbs", "stereo")

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders embedded numbers by value: ``frame2`` < ``frame10``, case-insensitive."""
    parts = _DIGITS.split(name.lower())
    # Alternate (text, number) so that comparisons never mix str and int at the same position.
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in parts)


def natural_sorted(paths: list[Path] | tuple[Path, ...]) -> list[Path]:
    """``paths`` sorted naturally by file name (then by full path, for stability)."""
    return sorted(paths, key=lambda p: (natural_key(p.name), str(p)))


def is_hidden(path: Path) -> bool:
    """True for dot-files and editor/OS litter that must never count as a recording."""
    return path.name.startswith(".") or path.name.startswith("~") or path.name == "Thumbs.db"


def is_video(path: Path) -> bool:
    """True when ``path`` is a file with a video extension (``VIDEO_SUFFIXES``)."""
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES and not is_hidden(path)


def is_image(path: Path) -> bool:
    """True when ``path`` is a file with a frame-image extension (``IMAGE_SUFFIXES``)."""
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not is_hidden(path)


def is_mcap(path: Path) -> bool:
    """True when ``path`` is a file with the ``.mcap`` extension."""
    return path.is_file() and path.suffix.lower() in MCAP_SUFFIXES and not is_hidden(path)


def is_rosbag1(path: Path) -> bool:
    """True when ``path`` is a file with the ROS 1 ``.bag`` extension."""
    return path.is_file() and path.suffix.lower() in ROSBAG1_SUFFIXES and not is_hidden(path)


def is_db3(path: Path) -> bool:
    """True when ``path`` is a ROS 2 SQLite storage file (``.db3``)."""
    return path.is_file() and path.suffix.lower() in ROSBAG2_SUFFIXES and not is_hidden(path)


def rosbag2_files(folder: Path) -> list[Path]:
    """``metadata.yaml`` and the ``.db3`` files of the ROS 2 bag ``folder``; [] when it is not one."""
    meta = folder / ROSBAG2_METADATA
    if not meta.is_file():
        return []
    db3 = natural_sorted([p for p in folder.iterdir() if is_db3(p)])
    return [meta, *db3] if db3 else []


def name_words(path: Path) -> set[str]:
    """Lower-case words of a file stem split at non-alphanumerics: ``cam_left-01`` -> {cam, left, 01}."""
    return {w for w in re.split(r"[^0-9a-z]+", path.stem.lower()) if w}


def sidecar_dir(path: Path) -> Path:
    """Folder searched for sidecar files: the episode folder, or the folder holding an episode file."""
    return path if path.is_dir() else path.parent


def find_calibration(path: Path) -> Path | None:
    """The calibration file next to the recording at ``path``, else None.

    Looks in :func:`sidecar_dir` for ``CALIBRATION_NAMES`` in order, then for a complete
    ``CAMERA_INFO_PAIRS`` pair (returning the *left* file of the pair).
    """
    folder = sidecar_dir(path)
    for name in CALIBRATION_NAMES:
        if (folder / name).is_file():
            return folder / name
    for left, right in CAMERA_INFO_PAIRS:
        if (folder / left).is_file() and (folder / right).is_file():
            return folder / left
    # the scikit-surgery text layout (<prefix>.l2r.txt beside the intrinsics and distortion files): its
    # left-to-right file stands for the set (flowkit.calib.loaders.load_sksurgery reads the whole layout)
    l2r = sorted(p for p in folder.glob("*l2r.txt") if p.is_file())
    if l2r and any(folder.glob("*intrinsics.txt")):
        return l2r[0]
    return None


def camera_info_pair_partner(left_path: Path) -> Path | None:
    """For a left ``camera_info`` YAML returned by :func:`find_calibration`, the right one, else None."""
    for left, right in CAMERA_INFO_PAIRS:
        if left_path.name == left and (left_path.parent / right).is_file():
            return left_path.parent / right
    return None


def find_prompts(path: Path) -> Path | None:
    """``prompts.json`` next to the recording at ``path``, else None."""
    candidate = sidecar_dir(path) / PROMPTS_NAME
    return candidate if candidate.is_file() else None
