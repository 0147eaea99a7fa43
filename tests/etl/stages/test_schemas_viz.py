"""Each stage's outputs match schemas/stages/<stage>.schema.json, and the rerun loggers log them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from flowkit.etl.registry import available, get_stage
from flowkit.viz import extraction

SCHEMAS = Path(__file__).resolve().parents[3] / "schemas" / "stages"
STAGES = ("masks", "queries", "tracks2d", "lift3d", "splines", "tools", "contact", "pointclouds")

T, K, H, W, N, NT = 3, 4, 6, 8, 5, 2
DIMS = {"T": T, "K": K, "H": H, "W": W, "N": N, "n_tools": NT}


def _schema(stage: str) -> dict:
    return json.loads((SCHEMAS / f"{stage}.schema.json").read_text())


@pytest.mark.parametrize("stage", STAGES + ("disparity",))
def test_schema_lists_exactly_the_outputs_of_every_impl(stage):
    schema = _schema(stage)
    assert schema["x-flowkit-stage"] == stage
    for impl in schema["x-flowkit-impls"]:
        assert (stage, impl) in available(stage)
        assert tuple(get_stage(stage, impl).outputs) == tuple(schema["x-flowkit-arrays"])
    for a in schema["x-flowkit-arrays"].values():
        assert set(a) >= {"dtype", "shape", "units", "frame", "description"}


def _fake(stage: str) -> dict[str, np.ndarray]:
    """Arrays of the schema's dtypes and shapes (finite where floats), as a stage would cache them."""
    out = {}
    rng = np.random.default_rng(0)
    for name, a in _schema(stage)["x-flowkit-arrays"].items():
        shape = tuple(DIMS[d] if isinstance(d, str) else d for d in a["shape"])
        dt = np.dtype(a["dtype"])
        out[name] = rng.random(shape).astype(dt) if dt.kind == "f" else np.ones(shape, dt)
    if "roi" in out:
        out["roi"][:] = [1, 1, 4, 5]
    if "count" in out:
        out["count"][:] = 3
    return out


class _Recorder:
    """Records ``log`` calls; exposes rerun's archetypes like :class:`flowkit.viz.rr.Rec`."""

    def __init__(self):
        self.logged: dict[str, object] = {}

    def __getattr__(self, name):
        return getattr(rr, name)

    def log(self, path, entity, static=False):
        self.logged[path] = entity


def test_loggers_write_the_documented_entities():
    rec = _Recorder()
    K_rect = np.array([[80.0, 0, 4], [0, 80, 3], [0, 0, 1]])
    for stage in STAGES:
        for t in range(T):
            getattr(extraction, f"log_{stage}")(rec, _fake(stage), t, K_rect=K_rect)
    expected = {
        "world/camera/left/image/masks", "world/camera/left/image/roi", "world/camera/left/image/queries",
        "world/camera/left/image/tool_kp", "world/object", "world/object/queries", "world/object/queries_smooth",
        "world/object/tools/0/jaw", "world/object/tools/1/jaw", "world/object/points", "plots/contact_max",
    }
    assert expected <= set(rec.logged)
    # the point cloud shows only the `count` real points
    assert len(rec.logged["world/object/points"].positions.as_arrow_array()) == 3
