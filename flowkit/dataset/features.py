"""The LeRobot feature dictionary of a flowkit dataset, built from :mod:`flowkit.dataset.keys`.

``schemas/dataset.schema.json`` documents the same features with symbolic shapes; a test checks the two
agree, and :func:`flowkit.dataset.validate.validate` checks stored datasets against the schema.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from typing import Any

from flowkit.dataset import keys
from flowkit.errors import ConfigError
from flowkit.resources import data_dir

SCHEMA_PATH = data_dir("schemas") / "dataset.schema.json"


@dataclass(frozen=True, kw_only=True)
class DatasetLayout:
    """Sizes that fix a dataset's features; every episode of one dataset shares them.

    ``K`` queries, ``N`` cloud points, ``H`` horizon steps, ``n_tools`` tools (0 for a tool-free
    recording: no ``observation.tool{i}.*`` features, see docs/dataset.md), ``image_hw`` (height,
    width) of one rectified eye in pixels, ``n_arms`` arms of the optional action labels (None: no
    ``observation.state``/``action``).
    """

    K: int
    N: int
    H: int
    n_tools: int
    image_hw: tuple[int, int]
    n_arms: int | None = None

    def __post_init__(self) -> None:
        for name in ("K", "N", "H"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"DatasetLayout.{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.n_tools, int) or self.n_tools < 0:
            # 0: a tool-free recording (tissue motion only): no per-tool features, contact all 0 (absent)
            raise ConfigError(f"DatasetLayout.n_tools must be an integer >= 0, got {self.n_tools!r}")
        if len(self.image_hw) != 2 or min(self.image_hw) < 1:
            raise ConfigError(f"DatasetLayout.image_hw must be (height, width) > 0, got {self.image_hw!r}")
        if self.n_arms is not None and self.n_arms < 1:
            raise ConfigError(f"DatasetLayout.n_arms must be None or >= 1, got {self.n_arms!r}")

    def to_json(self) -> dict[str, Any]:
        """JSON form, as stored in ``meta/flowkit/dataset.json``."""
        return {
            "K": self.K,
            "N": self.N,
            "H": self.H,
            "n_tools": self.n_tools,
            "image_hw": list(self.image_hw),
            "n_arms": self.n_arms,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> DatasetLayout:
        """Inverse of :meth:`to_json`."""
        return cls(
            K=int(data["K"]),
            N=int(data["N"]),
            H=int(data["H"]),
            n_tools=int(data["n_tools"]),
            image_hw=(int(data["image_hw"][0]), int(data["image_hw"][1])),
            n_arms=None if data.get("n_arms") is None else int(data["n_arms"]),
        )


def build_features(layout: DatasetLayout) -> dict[str, dict[str, Any]]:
    """LeRobot ``features`` dict for :meth:`LeRobotDataset.create` (LeRobot adds its own index columns)."""
    h, w = layout.image_hw
    K, N, H = layout.K, layout.N, layout.H
    feats: dict[str, dict[str, Any]] = {}
    for key in keys.IMAGE_KEYS:
        feats[key] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    feats[keys.POINTCLOUD] = {"dtype": "float32", "shape": (N, 3), "names": ["points", "xyz"]}
    feats[keys.POINTCLOUD_COUNT] = {"dtype": "int64", "shape": (1,), "names": None}
    feats[keys.QUERIES] = {"dtype": "float32", "shape": (K, 3), "names": ["queries", "xyz"]}
    feats[keys.QUERY_VISIBILITY] = {"dtype": "float32", "shape": (K,), "names": None}
    feats[keys.QUERY_KNOWN] = {"dtype": "float32", "shape": (K,), "names": None}
    feats[keys.CONTACT] = {"dtype": "float32", "shape": (K,), "names": None}
    for tool in range(layout.n_tools):
        feats[keys.jaw_midpoint(tool)] = {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]}
        feats[keys.jaw_closed(tool)] = {"dtype": "float32", "shape": (1,), "names": None}
        feats[keys.jaw_valid(tool)] = {"dtype": "float32", "shape": (1,), "names": None}
    feats[keys.CONTACT_FLOW] = {
        "dtype": "float32",
        "shape": (K, H, 4),
        "names": ["queries", "horizon", "dx_dy_dz_contact"],
    }
    feats[keys.CONTACT_FLOW_VALID] = {"dtype": "float32", "shape": (K, H), "names": ["queries", "horizon"]}
    feats[keys.CONTACT_VALID] = {"dtype": "float32", "shape": (K, H), "names": ["queries", "horizon"]}
    if layout.n_arms is not None:
        names = [f"arm{a}.{n}" for a in range(layout.n_arms) for n in keys.STATE_NAMES_PER_ARM]
        for key in (keys.STATE, keys.ACTION):
            feats[key] = {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    return feats


@cache
def load_schema() -> dict[str, Any]:
    """The parsed ``schemas/dataset.schema.json``."""
    try:
        return json.loads(SCHEMA_PATH.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{SCHEMA_PATH}: cannot read the dataset schema ({exc}); restore it from the flowkit repository"
        ) from exc


def expected_features(layout: DatasetLayout) -> dict[str, dict[str, Any]]:
    """Features the schema requires for ``layout``: key -> {dtype, shape (ints), range, values, ...}.

    Expands the schema's per-tool templates (``{tool}``) and symbolic sizes (K, N, H, H_img, W_img,
    STATE_DIM) in shapes and ranges into concrete keys and numbers.
    """
    schema = load_schema()
    sizes = {
        "K": layout.K,
        "N": layout.N,
        "H": layout.H,
        "H_img": layout.image_hw[0],
        "W_img": layout.image_hw[1],
        "STATE_DIM": len(keys.STATE_NAMES_PER_ARM) * (layout.n_arms or 0),
    }
    out: dict[str, dict[str, Any]] = {}
    for template, spec in schema["x-flowkit-features"].items():
        if spec.get("optional") and layout.n_arms is None:
            continue
        names = (
            [template.format(tool=t) for t in range(layout.n_tools)] if "{tool}" in template else [template]
        )
        shape = tuple(sizes[s] if isinstance(s, str) else int(s) for s in spec["shape"])
        resolved = {**spec, "shape": shape}
        if "range" in spec:
            resolved["range"] = tuple(sizes[v] if isinstance(v, str) else float(v) for v in spec["range"])
        for name in names:
            out[name] = resolved
    return out
