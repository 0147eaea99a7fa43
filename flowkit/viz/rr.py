"""The one place flowkit creates rerun recordings; every other viz module logs through these."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import rerun as rr

APP_ID = "flowkit"


class Rec:
    """A rerun recording that also exposes rerun's archetypes (``rec.Points3D``) next to ``rec.log``.

    Stage loggers take one of these so that they can be written as ``rec.log(path, rec.Points3D(...))``.
    """

    def __init__(self, stream: rr.RecordingStream):
        self.stream = stream

    def __getattr__(self, name: str) -> Any:
        return getattr(rr, name)

    def log(self, path: str, *args: Any, **kwargs: Any) -> None:
        self.stream.log(path, *args, **kwargs)

    def set_time(self, timeline: str, **kwargs: Any) -> None:
        self.stream.set_time(timeline, **kwargs)

    def frame(self, t: int) -> None:
        """Set the ``frame`` sequence timeline."""
        self.stream.set_time("frame", sequence=int(t))


def open_recording(name: str, *, save: Path | None = None, spawn: bool = False) -> tuple[Rec, Path | None]:
    """A new recording that saves to ``save`` (.rrd) or streams to a spawned viewer.

    Headless machines cannot spawn a viewer; then the recording is saved to ``flowkit-<name>.rrd`` in the
    working directory and that path is returned so the caller can say where it went.
    """
    stream = rr.RecordingStream(APP_ID, recording_id=name)
    path = None
    if save is not None:
        path = Path(save)
        path.parent.mkdir(parents=True, exist_ok=True)
        stream.save(str(path))
    elif spawn:
        try:
            stream.spawn()
        except Exception:  # no viewer binary / no display: fall back to a file
            path = Path(f"flowkit-{name}.rrd").absolute()
            stream.save(str(path))
    else:
        path = Path(f"flowkit-{name}.rrd").absolute()
        stream.save(str(path))
    return Rec(stream), path


def close(rec: Rec) -> None:
    """Flush and disconnect a recording (the .rrd is complete afterwards)."""
    try:
        rec.stream.flush(blocking=True)
    except TypeError:  # older rerun
        rec.stream.flush()
    rec.stream.disconnect()
