"""The one place flowkit touches LeRobot's dataset classes: version guards and the video decoder probe.

flowkit supports lerobot >= 0.4.4, < 0.7. Keyword arguments that only some versions accept
(``vcodec``, ``streaming_encoding``, ``encoder_threads``, ...) are passed only when the installed
``LeRobotDataset`` takes them; ``finalize()`` is called where it exists (0.4.x needs it, or the parquet
footers are never written).
"""

from __future__ import annotations

import inspect
import logging
import tempfile
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.errors import ConfigError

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


def open_dataset(
    root: str | Path, *, repo_id: str | None = None, video_backend: str | None = None, **kwargs: Any
):
    """Load the LeRobot dataset at ``root`` (``repo_id`` defaults to the folder name) for reading."""
    cls = lerobot_dataset_class()
    root = Path(root)
    kwargs = supported_kwargs("init", {"video_backend": resolve_video_backend(video_backend), **kwargs})
    return cls(repo_id or f"local/{root.name}", root=root, **kwargs)
