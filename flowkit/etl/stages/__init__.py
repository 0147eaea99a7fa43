"""Built-in stage implementations, one module per stage; importing this package registers them."""

from flowkit.etl.stages import depth, disparity, rectify  # noqa: F401

# Extraction stages (issue: contact-flow extraction) register when their modules exist.
import importlib as _importlib

for _mod in ("masks", "egomotion", "queries", "tracks2d", "lift3d", "splines", "tools", "contact", "pointclouds", "stereo_check",
             "masks_sam2", "raft"):
    try:
        _importlib.import_module(f"flowkit.etl.stages.{_mod}")
    except ModuleNotFoundError as _exc:  # pragma: no cover - only while a stage module is absent
        if _exc.name != f"flowkit.etl.stages.{_mod}":
            raise
