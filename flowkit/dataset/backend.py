"""The one place flowkit touches LeRobot's dataset classes: version guards and the video decoder probe.

flowkit supports lerobot >= 0.4.4, < 0.7. Keyword arguments that only some versions accept
(``vcodec``, ``streaming_encoding``, ``encoder_threads``, ...) are passed only when the installed
``LeRobotDataset`` takes them; ``finalize()`` is called where it exists (0.4.x needs it, or the parquet
footers are never written).
"""

from __future__ import annotations

import atexit
import inspect
import logging
import shutil
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.errors import ConfigError, InputError

log = logging.getLogger(__name__)

PYAV = "pyav"
TORCHCODEC = "torchcodec"


def lerobot_dataset_class() -> type:
    """``lerobot.datasets.lerobot_dataset.LeRobotDataset`` (imported lazily: it pulls in torch)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset


@cache
def _accepted(func_name: str) -> frozenset[str]:
    cls = lerobot_dataset_class()
    func = cls.create if func_name == "create" else cls.__init__
    return frozenset(inspect.signature(func).parameters)


def supported_kwargs(
    func_name: str, wanted: dict[str, Any], *, required: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Keep the entries of ``wanted`` the installed LeRobotDataset ``create``/``__init__`` accepts.

    Names in ``required`` must be accepted (a :class:`ConfigError` says which flowkit setting needs a
    newer LeRobot); other unknown names are dropped with a debug log.
    """
    accepted = _accepted(func_name)
    for name in required:
        if name in wanted and name not in accepted:
            raise ConfigError(
                f"the installed lerobot's LeRobotDataset.{func_name}() has no {name!r} argument; "
                f"unset DatasetWriterConfig.{name} or install lerobot >= 0.4.4"
            )
    dropped = sorted(set(wanted) - accepted)
    if dropped:
        log.debug("LeRobotDataset.%s() does not take %s; not passed", func_name, dropped)
    return {k: v for k, v in wanted.items() if k in accepted}


def finalize(dataset: Any) -> None:
    """Close LeRobot's parquet writers (``finalize()`` in 0.4+; older versions flush on save)."""
    fin = getattr(dataset, "finalize", None)
    if callable(fin):
        fin()


@cache
def probe_video_backend() -> str:
    """``"torchcodec"`` if it can actually decode a video here, else ``"pyav"``. Probed once per process.

    torchcodec imports fine without FFmpeg's shared libraries but fails on first use, so the probe
    encodes a 2-frame 16x16 video with PyAV and decodes it with torchcodec.
    """
    try:
        import av
        from torchcodec.decoders import VideoDecoder

        with tempfile.TemporaryDirectory(prefix="flowkit_probe_") as tmp:
            path = Path(tmp) / "probe.mp4"
            with av.open(str(path), "w") as out:
                stream = out.add_stream("h264", 10)
                stream.width, stream.height, stream.pix_fmt = 16, 16, "yuv420p"
                for _ in range(2):
                    frame = av.VideoFrame.from_ndarray(np.zeros((16, 16, 3), np.uint8), format="rgb24")
                    for packet in stream.encode(frame):
                        out.mux(packet)
                for packet in stream.encode():
                    out.mux(packet)
            decoder = VideoDecoder(str(path))
            decoder[0]
        return TORCHCODEC
    except Exception as exc:  # noqa: BLE001 - any failure means "use pyav"
        log.info("torchcodec cannot decode here (%s: %s); reading videos with pyav", type(exc).__name__, exc)
        return PYAV


def resolve_video_backend(requested: str | None) -> str:
    """``requested`` if given, else :func:`probe_video_backend`."""
    if requested is None:
        return probe_video_backend()
    if requested not in (PYAV, TORCHCODEC, "video_reader"):
        raise ConfigError(f"video_backend must be 'pyav', 'torchcodec' or None (probe), got {requested!r}")
    return requested


# Files without which LeRobotDataset(...) falls back to creating ``root`` and downloading from the hub.
_REQUIRED_LOCAL = ("meta/info.json", "meta/tasks.parquet")

_hf_lock = threading.Lock()
_hf_depth = 0
_hf_saved: tuple[Any, Any] | None = None


@cache
def hf_datasets_cache_dir() -> Path:
    """The HuggingFace ``datasets`` cache of flowkit's own LeRobot loads: one temporary folder per
    process (``$TMPDIR/flowkit-hf-datasets-*``), removed when the process exits.

    LeRobot loads a dataset's parquet files with ``datasets.Dataset.from_parquet``, which converts them
    into Arrow files in ``~/.cache/huggingface/datasets`` and never removes them (about 90 MB per test
    run; one user's grew to 4 GB). The Arrow files are memory-mapped by the loaded dataset, so they must
    live as long as the process does; a killed process leaves its folder to the OS's temp cleaning.
    """
    path = Path(tempfile.mkdtemp(prefix="flowkit-hf-datasets-"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


@contextmanager
def local_lerobot() -> Iterator[None]:
    """Around flowkit's own LeRobot calls: the ``datasets`` cache in :func:`hf_datasets_cache_dir`
    instead of the user's home, and the HuggingFace hub offline (flowkit datasets are local; a
    missing file must be an error, not a download). Re-entrant and thread-safe; the previous values
    are restored when the outermost block ends."""
    global _hf_depth, _hf_saved
    import datasets.config
    import huggingface_hub.constants as hub

    with _hf_lock:
        if _hf_depth == 0:
            _hf_saved = (datasets.config.HF_DATASETS_CACHE, hub.HF_HUB_OFFLINE)
            datasets.config.HF_DATASETS_CACHE = str(hf_datasets_cache_dir())
            hub.HF_HUB_OFFLINE = True
        _hf_depth += 1
    try:
        yield
    finally:
        with _hf_lock:
            _hf_depth -= 1
            if _hf_depth == 0 and _hf_saved is not None:
                datasets.config.HF_DATASETS_CACHE, hub.HF_HUB_OFFLINE = _hf_saved
                _hf_saved = None


def check_local_dataset(root: str | Path) -> Path:
    """``root`` as a Path if it holds a local LeRobot dataset (``meta/info.json``, ``meta/tasks.parquet``
    and at least one ``data/*/*.parquet``), else :class:`InputError` naming what is missing. Never
    creates anything: LeRobot itself would create ``root`` and try the network hub."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such dataset folder; pass the --out folder of flowkit extract")
    missing = [name for name in _REQUIRED_LOCAL if not (root / name).is_file()]
    if not any((root / "data").glob("*/*.parquet")):
        missing.append("data/*/*.parquet")
    if missing:
        raise InputError(
            f"{root}: not a complete LeRobot dataset ({', '.join(missing)} missing); pass the --out folder of "
            "flowkit extract, or rerun flowkit extract to finish writing it"
        )
    return root


def open_dataset(
    root: str | Path, *, repo_id: str | None = None, video_backend: str | None = None, **kwargs: Any
):
    """Load the local LeRobot dataset at ``root`` (``repo_id`` defaults to the folder name) for reading.

    Reading never creates folders or fetches: a missing or incomplete ``root`` is an :class:`InputError`
    (:func:`check_local_dataset`), and the load runs under :func:`local_lerobot`.
    """
    root = check_local_dataset(root)
    from flowkit.dataset.meta import check_lerobot_meta

    check_lerobot_meta(root)  # a corrupt meta/info.json or stats.json is named, not a JSONDecodeError
    cls = lerobot_dataset_class()
    kwargs = supported_kwargs("init", {"video_backend": resolve_video_backend(video_backend), **kwargs})
    with local_lerobot():
        return cls(repo_id or f"local/{root.name}", root=root, **kwargs)
