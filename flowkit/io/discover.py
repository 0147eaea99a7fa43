"""Finding stereo episodes on disk and opening them.

:func:`discover_episodes` turns a path (one episode, or a folder of episodes) into :class:`EpisodeSpec`
values without decoding anything; :func:`open_source` opens one as a :class:`StereoSource` through the
source registry. The accepted forms are described in ``docs/inputs.md`` and in ``ACCEPTED_FORMS``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from flowkit.errors import InputError
from flowkit.io.paths import (
    IMAGE_SUFFIXES,
    ROSBAG2_METADATA,
    SBS_WORDS,
    VIDEO_SUFFIXES,
    is_db3,
    is_hidden,
    is_image,
    is_mcap,
    is_rosbag1,
    is_video,
    name_words,
    natural_key,
    natural_sorted,
    rosbag2_files,
)
from flowkit.io.source import EpisodeSpec, StereoSource, source_factory

ACCEPTED_FORMS = (
    "accepted stereo recordings: (1) an episode folder with two videos named left/right "
    f"(e.g. left.mp4 + right.mp4; {'/'.join(VIDEO_SUFFIXES)}); (2) one side-by-side video (left half | right "
    "half): a video file given directly, a folder holding exactly one video, or a video whose name contains "
    f"'sbs' or 'stereo'; (3) an episode folder with left/ and right/ folders of {'/'.join(IMAGE_SUFFIXES)} "
    "frames; (4) an .mcap file with ROS 2 sensor_msgs/msg/Image or CompressedImage topics; (5) a ROS 1 .bag "
    "file or a ROS 2 bag folder (metadata.yaml + .db3) with such topics; or a folder holding such episodes, "
    "at any depth (e.g. videos/<task>/<episode>/; see docs/inputs.md)"
)


def _visible(folder: Path) -> list[Path]:
    return natural_sorted([p for p in folder.iterdir() if not is_hidden(p)])


def _side_videos(videos: list[Path], side: str) -> list[Path]:
    other = "right" if side == "left" else "left"
    return [v for v in videos if side in name_words(v) and other not in name_words(v)]


def classify_episode_dir(folder: Path, *, check_subfolders: bool = True) -> EpisodeSpec | None:
    """The episode stored in ``folder`` itself, or None when ``folder`` is not one episode.

    Checked in order: ``left/`` + ``right/`` frame folders; one left and one right video (names containing
    the word ``left``/``right``); then, only when no sub-folder is itself an episode (so that a folder of
    episodes holding one loose video stays a folder of episodes): exactly one ``.mcap`` file (and no
    videos); exactly one video; exactly one video whose name contains ``sbs`` or ``stereo``. A ROS 2 bag
    folder (``metadata.yaml`` + ``.db3``) is checked first, a folder holding exactly one ROS 1 ``.bag`` (and
    no videos or ``.mcap``) with the single-file forms.
    """
    bag2 = rosbag2_files(folder)
    if bag2:
        return EpisodeSpec(name=folder.name, path=folder, kind="rosbag2", files=tuple(bag2))
    left_dir, right_dir = folder / "left", folder / "right"
    if left_dir.is_dir() and right_dir.is_dir():
        lefts = natural_sorted([p for p in left_dir.iterdir() if is_image(p)])
        rights = natural_sorted([p for p in right_dir.iterdir() if is_image(p)])
        if not lefts and not rights:
            raise InputError(
                f"{folder}: left/ and right/ hold no {'/'.join(IMAGE_SUFFIXES)} frames; add the "
                f"frames or remove the folders"
            )
        return EpisodeSpec(name=folder.name, path=folder, kind="frame_dirs", files=tuple(lefts + rights))
    entries = _visible(folder)
    videos = [p for p in entries if is_video(p)]
    mcaps = [p for p in entries if is_mcap(p)]
    lefts, rights = _side_videos(videos, "left"), _side_videos(videos, "right")
    if len(lefts) == 1 and len(rights) == 1:
        return EpisodeSpec(name=folder.name, path=folder, kind="video_pair", files=(lefts[0], rights[0]))
    if check_subfolders and any(p.is_dir() and _is_episode_dir(p) for p in entries):
        return None
    bags = [p for p in entries if is_rosbag1(p)]
    if len(mcaps) == 1 and not videos and not bags:
        return EpisodeSpec(name=folder.name, path=folder, kind="mcap", files=(mcaps[0],))
    if len(bags) == 1 and not videos and not mcaps:
        return EpisodeSpec(name=folder.name, path=folder, kind="rosbag1", files=(bags[0],))
    if len(videos) == 1 and not mcaps:
        return EpisodeSpec(name=folder.name, path=folder, kind="sbs", files=(videos[0],))
    sbs = [v for v in videos if name_words(v) & set(SBS_WORDS)]
    if len(sbs) == 1 and not mcaps:
        return EpisodeSpec(name=folder.name, path=folder, kind="sbs", files=(sbs[0],))
    return None


def _is_episode_dir(folder: Path) -> bool:
    """True when ``folder`` holds one episode, a broken one (e.g. empty ``left/`` and ``right/``) included."""
    try:
        return classify_episode_dir(folder, check_subfolders=False) is not None
    except InputError:
        return True


@dataclass(frozen=True)
class SkippedEpisode:
    """An entry of a folder of episodes that looks like an episode but cannot be one; ``reason`` says why
    and how to fix it."""

    name: str
    path: Path
    reason: str
    empty: bool = False
    """True for an empty sub-folder (reported by the extraction, ignored by :func:`discover_episodes`)."""


def _file_episode(path: Path) -> EpisodeSpec | None:
    if is_mcap(path):
        return EpisodeSpec(name=path.stem, path=path, kind="mcap", files=(path,))
    if is_rosbag1(path):
        return EpisodeSpec(name=path.stem, path=path, kind="rosbag1", files=(path,))
    if is_db3(path):
        bag2 = rosbag2_files(path.parent)
        if not bag2:
            raise InputError(
                f"{path}: a ROS 2 .db3 file without {ROSBAG2_METADATA} next to it; rosbags needs the bag "
                f"folder: run `ros2 bag reindex {path.parent}` to write it, then pass the folder"
            )
        return EpisodeSpec(name=path.parent.name, path=path.parent, kind="rosbag2", files=tuple(bag2))
    if is_video(path):
        return EpisodeSpec(name=path.stem, path=path, kind="sbs", files=(path,))
    return None


def _unique_names(specs: list[EpisodeSpec], root: Path) -> list[EpisodeSpec]:
    """Make episode names unique: a file episode whose stem collides gets its suffix (``ep1.mp4`` ->
    ``ep1_mp4``); episodes still colliding in different sub-folders of ``root`` get their folder path
    (``videos/suturing/ep1`` -> ``suturing_ep1``)."""
    counts = Counter(s.name for s in specs)
    out = []
    for s in specs:
        if counts[s.name] > 1 and s.path.is_file():
            s = EpisodeSpec(
                name=f"{s.path.stem}_{s.path.suffix.lstrip('.').lower()}",
                path=s.path,
                kind=s.kind,
                files=s.files,
            )
        out.append(s)
    counts = Counter(s.name for s in out)
    for i, s in enumerate(out):
        if counts[s.name] > 1:
            try:
                parents = s.path.parent.relative_to(root).parts
            except ValueError:
                parents = ()
            if parents:
                out[i] = EpisodeSpec(name="_".join([*parents, s.name]), path=s.path, kind=s.kind, files=s.files)
    dupes = sorted(n for n, c in Counter(s.name for s in out).items() if c > 1)
    if dupes:
        paths = [str(s.path) for s in out if s.name in dupes]
        raise InputError(f"episode names are not unique ({dupes}): {paths}; rename one of them")
    return out


def discover_episodes(path: Path) -> list[EpisodeSpec]:
    """Episodes at ``path`` (see :func:`scan_episodes`); a broken episode in a folder of episodes raises
    its :class:`InputError` (empty sub-folders are ignored)."""
    specs, skipped = scan_episodes(path)
    broken = [s for s in skipped if not s.empty]
    if broken:
        raise InputError(broken[0].reason)
    return specs


EMPTY_EPISODE_FOLDER = "empty episode folder (no recording in it); put the recording there or remove the folder"


def scan_episodes(path: Path) -> tuple[list[EpisodeSpec], list[SkippedEpisode]]:
    """Episodes at ``path``: one episode (file or folder), or a folder of episodes, naturally sorted.

    Nothing is decoded; :func:`open_source` does the checks that need the data. Within a folder of
    episodes each entry is one episode: a sub-folder in one of the episode forms, an ``.mcap`` or ``.bag``
    file or a side-by-side video; a sub-folder that is not an episode is searched the same way, at any
    depth (``videos/<task>/<episode>/``); other entries (sidecar files such as ``calibration.json``)
    are skipped. Episodes are named by their folder or file stem; names that collide across sub-folders
    get the sub-folder path (``suturing_ep1``). A sub-folder that is an episode but a broken one (``left/`` and ``right/`` without
    frames), and an empty sub-folder, are returned as :class:`SkippedEpisode` entries beside the good
    episodes, so that one bad episode does not stop the others. Raises :class:`InputError` on a missing
    path, an empty folder, or when nothing is recognisable (the message lists the accepted forms).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(
            f"{path}: input not found; pass an episode folder, a video/.mcap file or a folder of episodes"
        )
    if path.is_file():
        spec = _file_episode(path)
        if spec is None:
            raise InputError(
                f"{path}: not a stereo recording (unsupported file type {path.suffix!r}); {ACCEPTED_FORMS}"
            )
        return [spec], []
    try:
        entries = _visible(path)
    except OSError as exc:
        raise InputError(f"{path}: cannot list folder ({exc}); check its permissions") from exc
    if not entries:
        raise InputError(f"{path}: folder is empty; {ACCEPTED_FORMS}")
    spec = classify_episode_dir(path)
    if spec is not None:
        return [spec], []
    specs: list[EpisodeSpec] = []
    skipped: list[SkippedEpisode] = []
    _scan_folder(path, entries, specs, skipped, {path.resolve()})
    if not specs and any(not s.empty for s in skipped):
        return [], skipped
    if not specs:
        found = ", ".join(e.name + ("/" if e.is_dir() else "") for e in entries[:12])
        more = f" and {len(entries) - 12} more" if len(entries) > 12 else ""
        raise InputError(f"{path}: no stereo recording found (entries: {found}{more}); {ACCEPTED_FORMS}")
    specs = _unique_names(specs, path)
    specs.sort(key=lambda s: (natural_key(s.name), str(s.path)))
    return specs, skipped


def _scan_folder(
    folder: Path,
    entries: list[Path],
    specs: list[EpisodeSpec],
    skipped: list[SkippedEpisode],
    seen: set[Path],
) -> None:
    """Collect the episodes among ``entries`` of ``folder``, descending into sub-folders that are not
    episodes themselves (``videos/<task>/<episode>/``, any depth); ``seen`` stops symlink loops."""
    for entry in entries:
        if entry.is_dir():
            real = entry.resolve()
            if real in seen:
                continue
            seen.add(real)
            try:
                inner = _visible(entry)
                if not inner:
                    skipped.append(SkippedEpisode(entry.name, entry, f"{entry}: {EMPTY_EPISODE_FOLDER}", empty=True))
                    continue
                child = classify_episode_dir(entry)
            except (InputError, OSError) as exc:
                reason = str(exc) if isinstance(exc, InputError) else f"{entry}: cannot list folder ({exc})"
                skipped.append(SkippedEpisode(entry.name, entry, reason))
                continue
            if child is None:
                _scan_folder(entry, inner, specs, skipped, seen)
                continue
        else:
            try:
                child = _file_episode(entry)
            except InputError as exc:
                skipped.append(SkippedEpisode(entry.stem, entry, str(exc)))
                continue
        if child is not None:
            specs.append(child)


def open_source(
    spec: EpisodeSpec,
    *,
    left_topic: str | None = None,
    right_topic: str | None = None,
    stamp_tolerance_s: float | None = None,
    stamp_offset_s: float | None = None,
    fps: float | None = None,
) -> StereoSource:
    """Open the episode ``spec`` as a lazily streamed :class:`StereoSource` (registered by ``spec.kind``).

    ``left_topic``/``right_topic``/``stamp_tolerance_s``/``stamp_offset_s`` apply to MCAP and ROS bag
    episodes (topics are auto-detected when omitted; the tolerance defaults to half the median frame
    period; the right-minus-left stamp offset is estimated when None, see :mod:`flowkit.io.stamps`); ``fps`` sets the frame rate of
    frame-folder episodes (else ``fps.txt``, else 30 with a warning). Options that do not apply to the
    episode's kind are ignored. Raises :class:`InputError` when the recording is unreadable or inconsistent.
    """
    # Every source takes all options and ignores those that do not apply to it.
    return source_factory(spec.kind)(
        spec,
        left_topic=left_topic,
        right_topic=right_topic,
        stamp_tolerance_s=stamp_tolerance_s,
        stamp_offset_s=stamp_offset_s,
        fps=fps,
    )
