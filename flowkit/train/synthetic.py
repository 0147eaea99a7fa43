"""Tiny synthetic contact-flow datasets in flowkit's LeRobot v3.0 layout, for tests and smoke runs.

Each episode is a rigid elongated object (an ellipsoid surface, a few cm) that a tool approaches, grasps at
its +x tip, then translates and rotates about z before releasing it. Contact follows the paper's evidence
and filter (Eqs. 3-4), targets follow Eqs. 1-2. Deterministic under ``seed``.

>>> from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset
>>> root = make_synthetic_dataset(tmp_path / "ds", SyntheticConfig(episodes=4))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowkit.dataset import keys
from flowkit.geometry.fps import farthest_point_sampling
from flowkit.model.config import Config, _check


@dataclass(frozen=True, kw_only=True)
class SyntheticConfig(Config):
    """Size and motion of the synthetic dataset."""

    episodes: int = 4
    """Number of episodes."""
    frames: int = 24
    """Frames per episode."""
    num_points: int = 64
    """N, points per cloud (resampled on the surface every frame)."""
    num_queries: int = 8
    """K, query points (farthest-point samples of the frame-0 surface)."""
    horizon: int = 4
    """H, future steps of contact_flow."""
    fps: int = 10
    """Frame rate."""
    tools: int = 1
    """Tools with jaw features (tool0 grasps; others stay idle)."""
    occlusion_prob: float = 0.1
    """Probability that a query is occluded (query_visibility 0) in a frame."""
    lost_prob: float = 0.05
    """Probability that a query's track is lost for a target step (contact_flow_valid 0)."""
    with_images: bool = False
    """Add small ``observation.images.left/right`` image features (stored as images, not videos)."""
    seed: int = 0
    """Seed of every random choice."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        for f in ("episodes", "frames", "num_points", "num_queries", "horizon", "fps", "tools"):
            _check(getattr(self, f) >= 1, c, f, getattr(self, f), "use a positive integer")
        _check(self.num_queries <= self.num_points, c, "num_queries", self.num_queries, "use <= num_points")
        _check(0 <= self.occlusion_prob < 1, c, "occlusion_prob", self.occlusion_prob, "use [0, 1)")
        _check(0 <= self.lost_prob < 1, c, "lost_prob", self.lost_prob, "use [0, 1)")


def synthetic_features(cfg: SyntheticConfig) -> dict[str, dict]:
    """The LeRobot ``features`` of a flowkit contact-flow dataset with ``cfg``'s sizes."""
    n, k, h = cfg.num_points, cfg.num_queries, cfg.horizon
    f = {
        keys.POINTCLOUD: {"dtype": "float32", "shape": (n, 3), "names": None},
        keys.POINTCLOUD_COUNT: {"dtype": "int64", "shape": (1,), "names": None},
        keys.QUERIES: {"dtype": "float32", "shape": (k, 3), "names": None},
        keys.QUERY_VISIBILITY: {"dtype": "float32", "shape": (k,), "names": None},
        keys.CONTACT: {"dtype": "float32", "shape": (k,), "names": None},
        keys.CONTACT_FLOW: {"dtype": "float32", "shape": (k, h, 4), "names": None},
        keys.CONTACT_FLOW_VALID: {"dtype": "float32", "shape": (k, h), "names": None},
    }
    for i in range(cfg.tools):
        f[keys.jaw_midpoint(i)] = {"dtype": "float32", "shape": (3,), "names": None}
        f[keys.jaw_closed(i)] = {"dtype": "float32", "shape": (1,), "names": None}
    if cfg.with_images:
        for key in (keys.IMAGE_LEFT, keys.IMAGE_RIGHT):
            f[key] = {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]}
    return f


def _surface(rng: np.random.Generator, n: int, axes: np.ndarray) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * axes


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_episode(cfg: SyntheticConfig, episode: int) -> list[dict[str, np.ndarray]]:
    """The frames of one synthetic episode as dicts of feature arrays (no ``task``)."""
    rng = np.random.default_rng([cfg.seed, episode])
    T, n, k, H = cfg.frames, cfg.num_points, cfg.num_queries, cfg.horizon
    axes = np.array([0.02, 0.008, 0.004]) * rng.uniform(0.8, 1.2, size=3)
    q0 = _surface(rng, 4 * n, axes)
    q0 = q0[farthest_point_sampling(q0, k, start_index=0)]
    grasp = np.array([axes[0], 0.0, 0.0])  # the +x tip, in the object's rest frame
    t_grasp = max(1, T // 4)
    t_release = max(t_grasp + 1, T - max(2, T // 6))
    angle = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle), rng.uniform(0.2, 0.6)])
    direction /= np.linalg.norm(direction)
    speed = rng.uniform(0.0008, 0.0015)  # m per frame
    omega = rng.uniform(-0.04, 0.04)  # rad per frame about z, around the grasp point

    # Rigid pose per frame: p_world = R_t (p - grasp) + grasp + u_t (object frame = frame-0 cloud centroid).
    R, u = [], []
    for t in range(T + H):
        s = np.clip(t, t_grasp, t_release) - t_grasp  # moves only while grasped
        R.append(_rot_z(omega * s))
        u.append(direction * speed * s)
    R, u = np.stack(R), np.stack(u)

    def pose(p: np.ndarray, t: int) -> np.ndarray:
        return (p - grasp) @ R[t].T + grasp + u[t]

    queries = np.stack([pose(q0, t) for t in range(T + H)])  # (T+H, K, 3)
    jaw_rest = grasp + np.array([0.0, 0.0, 0.03])
    jaw = np.zeros((T + H, 3))
    closed = np.zeros(T + H)
    for t in range(T + H):
        if t < t_grasp:
            a = t / t_grasp
            jaw[t] = (1 - a) * jaw_rest + a * grasp
        elif t <= t_release:
            jaw[t] = pose(grasp[None], t)[0]
            closed[t] = 1.0
        else:
            jaw[t] = pose(grasp[None], t_release)[0] + (t - t_release) * np.array([0.0, 0.0, 0.004])
    visible = (rng.uniform(size=(T + H, k)) >= cfg.occlusion_prob).astype(np.float32)
    # Eqs. 3-4: evidence from distance to the jaw midpoint, filtered by closure and visibility.
    d_prox, lam, alpha, gamma = 0.003, 0.002, 0.5, 0.7
    contact = np.zeros((T + H, k))
    c = np.zeros(k)
    for t in range(T + H):
        e = np.exp(-np.maximum(np.linalg.norm(queries[t] - jaw[t], axis=1) - d_prox, 0.0) / lam)
        if closed[t]:
            c = np.where(visible[t] > 0, (1 - alpha) * c + alpha * e, c)
        else:
            c = gamma * c
        contact[t] = c

    frames = []
    for t in range(T):
        cloud = pose(_surface(rng, n, axes), t).astype(np.float32)
        flow = np.zeros((k, H, 4), np.float32)
        valid = np.zeros((k, H), np.float32)
        for h in range(1, H + 1):
            flow[:, h - 1, :3] = queries[t + h] - queries[t]  # Eq. 1
            flow[:, h - 1, 3] = contact[t + h]
            valid[:, h - 1] = float(t + h < T)
        valid *= (rng.uniform(size=(k, H)) >= cfg.lost_prob).astype(np.float32)
        flow[valid == 0] = 0.0
        fr: dict[str, np.ndarray] = {
            keys.POINTCLOUD: cloud,
            keys.POINTCLOUD_COUNT: np.array([n], np.int64),
            keys.QUERIES: queries[t].astype(np.float32),
            keys.QUERY_VISIBILITY: visible[t],
            keys.CONTACT: contact[t].astype(np.float32),
            keys.CONTACT_FLOW: flow,
            keys.CONTACT_FLOW_VALID: valid,
        }
        for i in range(cfg.tools):
            fr[keys.jaw_midpoint(i)] = (jaw[t] if i == 0 else jaw_rest + 0.05).astype(np.float32)
            fr[keys.jaw_closed(i)] = np.array([closed[t] if i == 0 else 0.0], np.float32)
        if cfg.with_images:
            for key in (keys.IMAGE_LEFT, keys.IMAGE_RIGHT):
                fr[key] = np.full((16, 16, 3), 128, np.uint8)
        frames.append(fr)
    return frames


def make_synthetic_dataset(
    root: str | Path, cfg: SyntheticConfig | None = None, *, repo_id: str = "flowkit/synthetic",
    drop_features: tuple[str, ...] = (),
) -> Path:
    """Write a synthetic dataset to ``root`` (must not exist) and return ``root``.

    ``drop_features`` omits features (to test error messages for incomplete datasets).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = cfg or SyntheticConfig()
    root = Path(root)
    features = {k: v for k, v in synthetic_features(cfg).items() if k not in drop_features}
    ds = LeRobotDataset.create(repo_id=repo_id, root=root, fps=cfg.fps, features=features, use_videos=False)
    for ep in range(cfg.episodes):
        for fr in synthetic_episode(cfg, ep):
            ds.add_frame({**{k: v for k, v in fr.items() if k in features}, "task": "grasp and move the object"})
        ds.save_episode()
    if hasattr(ds, "finalize"):  # lerobot >= 0.4 writes parquet footers here
        ds.finalize()
    return root


def tiny_model_config(horizon: int = 4, **changes: object):
    """A very small :class:`ModelConfig` (width 32, 2 blocks) for tests and smoke runs on the CPU."""
    from flowkit.model.config import ModelConfig

    base = dict(horizon=horizon, width=32, depth=2, num_heads=4, sa_points=(32, 8), sa_radii=(0.01, 0.02),
                sa_samples=(8, 8), sa_mlp=(32, 32), cloud_tokens=0)
    base.update(changes)
    return ModelConfig(**base)
