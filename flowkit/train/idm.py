"""Training the inverse dynamics model of SurgFlow+IDM (:mod:`flowkit.model.idm`) on a flowkit dataset.

``flowkit train DS --config idm_cpu --generator runs/surgflow --out runs/idm``: a training YAML whose top level says
``family: idm`` is an :class:`IDMTrainConfig` and runs :func:`train_idm` instead of the contact-flow trainer.

Samples (one per frame t): the proprio state s_t (``observation.state``), the contact flow over H of the queries
Q_t (the dataset's labels, the same targets the generator trains on, built by
:meth:`flowkit.train.data.FrameTable.batch`: displacement where ``contact_flow_valid``, contact where
``contact_flow_contact_valid``, zero elsewhere; a query is valid where it is known and has a valid displacement at
some step) and the chunk ``action[t : t + H_a]`` (past an episode's end the last action repeats, as DP3's). The
labels are teacher forcing: at deploy the generator's prediction takes their place. The contact-flow columns are
read by :func:`flowkit.train.data.load_frame_table`, the kinematics by ``LeRobotDataset(video_backend="pyav")``;
no frame is decoded.

The IDM is paired with one generator checkpoint (``generator``): the run records it, and ``flowkit deploy --policy
surgflow_idm --checkpoint runs/idm`` loads both. The run folder holds ``idm.pt`` (weights, normalisation, and what
it was trained on: tasks, robot type, arms, state size, H, K, fps, the generator) and ``idm.yaml``, the resolved
config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.model.idm import IDMConfig, InverseDynamicsModel
from flowkit.train import baselines

FAMILY = "idm"
CHECKPOINT_FILE = "idm.pt"
CONFIG_FILE = "idm.yaml"
CHECKPOINT_FORMAT = "flowkit-idm/1"
KINEMATICS_FEATURES: tuple[str, ...] = (keys.STATE, keys.ACTION)
FILES = baselines.BaselineFiles(
    family=FAMILY, label="IDM", checkpoint_file=CHECKPOINT_FILE, config_file=CONFIG_FILE,
    checkpoint_format=CHECKPOINT_FORMAT, preset="idm_cpu",
    train_command="flowkit train DS --config idm_cpu --generator runs/surgflow --out runs/idm")


@dataclass(frozen=True, kw_only=True)
class IDMTrainConfig(baselines.BaselineTrainConfig):
    """An IDM training run (``family: idm`` in a training YAML); the other fields are
    :class:`~flowkit.train.baselines.BaselineTrainConfig`'s."""

    FAMILY: ClassVar[str] = FAMILY
    family: str = FAMILY
    """Model family; ``idm`` (the key that routes ``flowkit train`` here)."""
    dataset: str = ""
    """A LeRobot dataset with ``observation.state``, ``action`` and the contact-flow labels (``flowkit sim
    dataset`` writes them)."""
    name: str = "idm"
    """The run folder is ``output_dir/name``."""
    model: IDMConfig = field(default_factory=IDMConfig)
    generator: str = ""
    """The SurgFlow generator run folder (``flowkit train``) whose predictions drive this IDM at deploy; its H must
    be the dataset's (``flowkit train ... --generator runs/surgflow``)."""


def load_idm_preset(name_or_path: str | Path, **overrides: object) -> IDMTrainConfig:
    """An IDM preset by name (``idm_cpu``) or YAML path, with top-level ``overrides`` applied."""
    return baselines.load_baseline_preset(IDMTrainConfig, "IDM", name_or_path, overrides)


@dataclass
class IDMTable:
    """The IDM's inputs and labels for every frame of a dataset (rows: the dataset's rows)."""

    state: np.ndarray  # (F, S) float32
    action: np.ndarray  # (F, S) float32, absolute next states
    queries: np.ndarray  # (F, K, 3) float32, metres, object frame
    flow: np.ndarray  # (F, K, H, 3) float32, metres (0 where not valid)
    contact: np.ndarray  # (F, K, H) float32 in [0, 1] (0 where not valid)
    query_valid: np.ndarray  # (F, K) float32 {0, 1}
    sample_valid: np.ndarray  # (F,) bool: enough cloud points and at least one valid query
    order: np.ndarray  # (F,) int64 rows in ``index`` order
    pos: np.ndarray  # (F,) int64 position of each row in ``order``
    last_pos: np.ndarray  # (F,) int64 position (in ``order``) of the last frame of each row's episode
    tasks: tuple[str, ...]
    robot_type: str
    fps: float
    root: Path

    def chunk_rows(self, rows: np.ndarray, horizon: int) -> np.ndarray:
        """(B, horizon) rows of ``action[t : t + horizon]`` for frame rows ``rows``, clamped to each episode's end."""
        rows = np.asarray(rows, dtype=np.int64)
        return self.order[np.minimum(self.pos[rows][:, None] + np.arange(horizon)[None], self.last_pos[rows][:, None])]


def _episode_ends(index: np.ndarray, episode: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows in ``index`` order, each row's position in that order, per row the position of its episode's last
    frame)."""
    order = np.argsort(index, kind="stable").astype(np.int64)
    pos = np.empty_like(order)
    pos[order] = np.arange(len(order))
    ep = episode[order]
    last = np.zeros(len(order), dtype=np.int64)
    for e in np.unique(ep):
        p = np.flatnonzero(ep == e)
        last[order[p]] = p[-1]
    return order, pos, last


def load_idm_table(root: str | Path, *, min_cloud_points: int = 1) -> IDMTable:
    """The IDM table of dataset ``root``.

    Raises :class:`InputError` naming the file and the fix when the dataset lacks the recorded kinematics or the
    contact-flow labels."""
    from flowkit.train.data import REQUIRED_FEATURES, load_frame_table

    root, info, feats = baselines.check_features(
        root, KINEMATICS_FEATURES, "the IDM trains on the recorded actions: write the dataset with `flowkit sim "
        "dataset RECORDINGS --out DS` from recordings with gt/ (dataset include_actions on)")
    missing = [k for k in REQUIRED_FEATURES if k not in feats]
    if missing:
        raise InputError(f"{info}: features {missing} missing; the IDM's input is the contact flow the generator "
                         "trains on: write the dataset with flowkit's dataset writer (`flowkit sim dataset` or "
                         "`flowkit extract`), which writes contact_flow and its masks")
    frames = load_frame_table(root)
    cols = baselines.read_lerobot_columns(root, KINEMATICS_FEATURES)
    arr = cols.arrays
    episode = arr["episode_index"].reshape(-1).astype(np.int64)
    if len(episode) != len(frames) or not np.array_equal(episode, frames.episode):
        raise InputError(f"{root}: the kinematics and the contact-flow columns disagree on the frames; re-export")
    state = baselines.check_state(arr[keys.STATE].astype(np.float32), info)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("queries", "flow", "contact", "query_valid", "ok")}
    for start in range(0, len(frames), 2048):  # the generator's batch gathering, in slices (it copies clouds too)
        b = frames.batch(np.arange(start, min(start + 2048, len(frames))), min_cloud_points=min_cloud_points)
        valid, cvalid, target = b.valid.numpy(), b.contact_weight_mask.numpy(), b.target.numpy()
        qvalid = (b.query_known.numpy() > 0) & (valid.max(-1) > 0)
        parts["queries"].append(b.queries.numpy())
        parts["flow"].append((target[..., :3] * valid[..., None]).astype(np.float32))
        parts["contact"].append((target[..., 3] * cvalid).astype(np.float32))
        parts["query_valid"].append(qvalid.astype(np.float32))
        parts["ok"].append((b.sample_valid.numpy() > 0) & qvalid.any(-1))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return IDMTable(
        state=state, action=arr[keys.ACTION].astype(np.float32), queries=cat["queries"], flow=cat["flow"],
        contact=cat["contact"], query_valid=cat["query_valid"], sample_valid=cat["ok"],
        **dict(zip(("order", "pos", "last_pos"), _episode_ends(arr["index"].reshape(-1).astype(np.int64), episode))),
        tasks=cols.tasks, robot_type=cols.robot_type, fps=float(frames.fps), root=root)


@dataclass
class IDMTrainResult(baselines.BaselineTrainResult):
    """What :func:`train_idm` did."""


def build_idm(cfg: IDMConfig, table: IDMTable, rows: np.ndarray) -> InverseDynamicsModel:
    """A fresh IDM with the min-max normalisation of ``table``'s state and action deltas over ``rows``."""
    s = table.state[rows]
    d = table.action[table.chunk_rows(rows, cfg.horizon)] - s[:, None, :]  # (R, H_a, D)
    t = torch.from_numpy
    return InverseDynamicsModel(cfg, table.flow.shape[2], s.shape[1], table.action.shape[1],
                                state_low=t(s.min(0)), state_high=t(s.max(0)), delta_low=t(d.min(0)),
                                delta_high=t(d.max(0)))


def _generator_horizon(generator: str) -> tuple[Path, int]:
    from flowkit.model.checkpoint import read_model_config, resolve_checkpoint

    p = Path(generator)
    if not p.exists():
        raise InputError(f"{p}: no such generator run; pass --generator runs/NAME, a run folder of `flowkit train`")
    ckpt = resolve_checkpoint(p)
    return p.resolve(), int(read_model_config(ckpt).horizon)


def train_idm(cfg: IDMTrainConfig) -> IDMTrainResult:
    """Train the IDM on ``cfg.dataset`` and write ``run_dir/idm.pt`` and ``run_dir/idm.yaml``."""
    ckpt = baselines.claim_run(cfg, FILES, "an")
    if not cfg.generator:
        raise ConfigError("IDMTrainConfig.generator is empty; pass the SurgFlow generator this IDM pairs with "
                          "(flowkit train DS --config idm_cpu --generator runs/surgflow)")
    gen_path, gen_h = _generator_horizon(cfg.generator)
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    table = load_idm_table(cfg.dataset, min_cloud_points=cfg.min_cloud_points)
    if gen_h != table.flow.shape[2]:
        raise InputError(f"{gen_path}: the generator predicts H = {gen_h} steps but {table.root} labels H = "
                         f"{table.flow.shape[2]}; pair the IDM with a generator trained on this dataset's horizon")
    rows = np.flatnonzero(table.sample_valid)
    if rows.size == 0:
        raise InputError(f"{table.root}: no frame has >= {cfg.min_cloud_points} cloud points and a valid query; "
                         "lower min_cloud_points or check the dataset")
    dev = baselines.device_of(cfg)
    model = build_idm(cfg.model, table, rows).to(dev)
    t = (lambda x: torch.from_numpy(x).to(dev))

    def batch_loss(b: np.ndarray) -> torch.Tensor:
        chunk = table.chunk_rows(b, cfg.model.horizon)
        return model.loss(t(table.state[b]), t(table.queries[b]), t(table.flow[b]), t(table.contact[b]),
                          t(table.query_valid[b]), t(table.action[chunk]))

    losses, wall = baselines.fit(model, cfg, rows, batch_loss, FAMILY)
    meta = {"format": CHECKPOINT_FORMAT, "dataset": str(Path(cfg.dataset).resolve()), "generator": str(gen_path),
            "tasks": list(table.tasks), "robot_type": table.robot_type,
            "n_arms": baselines.n_arms_of(table.state),
            "state_dim": int(table.state.shape[1]), "action_dim": int(table.action.shape[1]),
            "flow_horizon": int(table.flow.shape[2]), "num_queries": int(table.queries.shape[1]), "fps": table.fps,
            "steps": cfg.steps, "jaw_closed_below_rad": baselines.jaw_thresholds(table.action)}
    baselines.write_run(cfg, FILES, ckpt, meta, model)
    return IDMTrainResult(run_dir=cfg.run_dir, checkpoint=ckpt, losses=losses,
                          samples_per_s=cfg.steps * cfg.batch_size / max(wall, 1e-9))


@dataclass
class IDMCheckpoint:
    """A loaded IDM checkpoint: the model (eval mode, CPU) and what it was trained on (``meta['generator']``: the
    generator run it pairs with)."""

    model: InverseDynamicsModel
    meta: dict
    path: Path


def resolve_idm_checkpoint(path: str | Path) -> Path:
    """The ``idm.pt`` of a run folder (or the file itself); raises :class:`InputError` naming the fix."""
    return baselines.resolve_run_checkpoint(FILES, path)


def read_idm_meta(path: str | Path) -> tuple[Path, dict]:
    """(``idm.pt`` path, what it was trained on: tasks, robot_type, n_arms, state_dim, flow_horizon, generator, ...)."""
    return baselines.read_run_meta(FILES, path)


def load_idm_checkpoint(path: str | Path) -> IDMCheckpoint:
    """Load a run folder ``runs/NAME`` (or its ``idm.pt``) written by :func:`train_idm`."""
    f, blob = baselines.read_run(FILES, path)
    meta, sd = blob["meta"], blob["state_dict"]
    cfg = IDMConfig.from_dict(blob["config"], where=f"{f}: config")
    s, d = torch.zeros(meta["state_dim"]), torch.zeros(cfg.horizon, meta["action_dim"])
    model = InverseDynamicsModel(cfg, meta["flow_horizon"], meta["state_dim"], meta["action_dim"], state_low=s,
                                 state_high=s, delta_low=d, delta_high=d)
    baselines.load_weights(model, sd, f)
    return IDMCheckpoint(model=model, meta=meta, path=f)
