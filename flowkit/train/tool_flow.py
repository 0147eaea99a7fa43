"""Training samples of the Tool Flow baseline (ToolFlowNet-style, the paper's Table I/II "Tool Flow").

The unchanged contact-flow generator is trained to predict the *tools'* motion instead of the object's: the K
queries of a sample are the tools' jaw midpoints p^jaw_t (``observation.tool{i}.jaw_midpoint``, the points the
extraction already tracks, K = the dataset's tools), its targets the midpoints' displacement and the tools'
closure, in the same :class:`~flowkit.train.data.FrameTable` layout as SurgFlow's, so one trainer trains both
(``data: {targets: tool}``, preset ``tool_flow_cpu``)::

    target[r, i, h-1, :3] = jaw_midpoint_i(t+h) - jaw_midpoint_i(t)     metres, object frame   (Eq. 1 for a tool)
    target[r, i, h-1, 3]  = jaw_closed_i(t+h)                             the tool's "contact" is its closure
    valid[r, i, h-1]      = jaw_valid_i(t) * jaw_valid_i(t+h) * [t+h inside the episode]

for h = 1..H. ``visibility`` and ``known`` are ``jaw_valid_i(t)``; the contact channel is supervised where the
displacement is. The clouds, counts, episodes and P_{t-1} rows are :func:`~flowkit.train.data.load_frame_table`'s.
A dataset without ``jaw_valid`` columns (written before they existed, or by :mod:`flowkit.train.synthetic`)
counts every finite midpoint as located.

The run records ``data.targets: tool`` and the tools (``data.tools``) in its config.yaml (every checkpoint folder
holds a copy): :func:`read_generator_kind` reads them back, so the SurgFlow deploy refuses a tool-flow checkpoint
and the ``tool_flow`` policy (:mod:`flowkit.deploy.tool_flow_policy`) a SurgFlow one.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.train.data import FrameTable, load_frame_table, open_lerobot

log = logging.getLogger(__name__)

#: The training preset of the baseline (``pipelines/train/tool_flow_cpu.yaml``).
TOOL_FLOW_PRESET = "tool_flow_cpu"
TRAIN_COMMAND = f"flowkit train DATASET --config {TOOL_FLOW_PRESET} --out runs/tool_flow"


def dataset_tools(root: str | Path) -> int:
    """K, the tools of dataset ``root``: tool i exists when ``observation.tool{i}.jaw_midpoint`` and ``...jaw_closed``
    are features (i = 0, 1, ...). Raises :class:`InputError` naming ``meta/info.json`` and the fix when there is
    none, or when a tool has a midpoint but no closure."""
    import json

    info = Path(root) / "meta" / "info.json"
    try:
        feats = json.loads(info.read_text()).get("features", {})
    except (OSError, ValueError) as exc:
        raise InputError(f"{info}: cannot read it ({exc}); pass the root folder of a flowkit LeRobot dataset") from exc
    k = 0
    while keys.jaw_midpoint(k) in feats:
        if keys.jaw_closed(k) not in feats:
            raise InputError(f"{info}: {keys.jaw_midpoint(k)} without {keys.jaw_closed(k)}; Tool Flow needs both per "
                             "tool; re-export the dataset with flowkit's dataset writer")
        k += 1
    if k == 0:
        raise InputError(
            f"{info}: no tool columns ({keys.jaw_midpoint(0)}, {keys.jaw_closed(0)}); Tool Flow trains on the tools' "
            "jaw midpoints: re-export the dataset with flowkit's writer (`flowkit extract` or `flowkit sim dataset` "
            "write them for every tool the prompts name), or train SurgFlow on it instead (data.targets: contact_flow)")
    return k


def dataset_tool_names(root: str | Path, k: int) -> tuple[str, ...]:
    """The names of the K tools of dataset ``root`` in query order: ``meta/flowkit/episode_*.json: quality.tools``
    when every episode names the same K tools (``flowkit sim dataset`` names them after the arms, ``psm1``), else
    ``tool0, tool1, ...``."""
    from flowkit.dataset.meta import read_episode_metas

    generic = tuple(f"tool{i}" for i in range(k))
    try:
        metas = read_episode_metas(root)
    except (InputError, OSError):
        return generic
    named = {tuple(str(t) for t in (m.get("quality") or {}).get("tools") or ()) for m in metas.values()}
    if len(named) == 1:
        (names,) = named
        if len(names) == k and len(set(names)) == k:
            return names
    if metas:
        log.warning("%s: the episodes do not name the same %d tools (%s); calling them %s", root, k, sorted(named),
                    list(generic))
    return generic


def load_tool_frame_table(root: str | Path, repo_id: str = "", *, horizon: int | None = None) -> FrameTable:
    """The Tool Flow :class:`FrameTable` of dataset ``root`` (module docstring): K = the dataset's tools.

    Args:
        root: a flowkit LeRobot contact-flow dataset with ``observation.tool{i}.jaw_midpoint`` / ``jaw_closed``.
        horizon: H of the targets (default: the dataset's ``contact_flow`` horizon); the midpoints give targets for
            any H.

    Returns:
        A FrameTable whose ``queries`` (F, K, 3) are the jaw midpoints at t (0 where not located), ``target``
        (F, K, H, 4) their displacement (m, object frame) and closure, ``valid`` (F, K, H), ``visibility`` and
        ``known`` (F, K) ``jaw_valid`` at t, ``contact_valid`` None (equal to ``valid``).
    """
    k = dataset_tools(root)
    ds = open_lerobot(root, repo_id)
    base = load_frame_table(root, repo_id, dataset=ds)  # clouds, counts, episodes and lerobot's P_{t-1} rows
    info = Path(root) / "meta" / "info.json"
    if horizon is None:
        horizon = int(ds.meta.features[keys.CONTACT_FLOW]["shape"][1])
    if int(horizon) < 1:
        raise ConfigError(f"load_tool_frame_table: horizon = {horizon}; use >= 1")
    has_valid = [keys.jaw_valid(i) in ds.meta.features for i in range(k)]
    cols = [keys.jaw_midpoint(i) for i in range(k)] + [keys.jaw_closed(i) for i in range(k)]
    cols += [keys.jaw_valid(i) for i in range(k) if has_valid[i]]
    arrays = {c: np.asarray(v) for c, v in
              ds.hf_dataset.select_columns([*cols, "index", "episode_index"]).with_format("numpy")[:].items()}
    f = len(base)
    mid = np.stack([arrays[keys.jaw_midpoint(i)].reshape(f, -1) for i in range(k)], axis=1).astype(np.float64)
    if mid.shape != (f, k, 3):
        raise InputError(f"{info}: {keys.jaw_midpoint(0)} must be (3,) per frame, got {mid.shape[2:]}")
    closed = np.stack([arrays[keys.jaw_closed(i)].reshape(f) for i in range(k)], axis=1).astype(np.float32)
    located = np.isfinite(mid).all(axis=-1)
    for i in range(k):
        if has_valid[i]:
            located[:, i] &= arrays[keys.jaw_valid(i)].reshape(f) > 0.5
    mid = np.where(located[..., None], mid, 0.0)

    # Row of frame t + h: the dataset's absolute ``index`` (rows are not assumed sorted), inside t's episode.
    index = arrays["index"].astype(np.int64)
    episode = arrays["episode_index"].astype(np.int64)
    if not np.array_equal(episode, base.episode):
        raise InputError(f"{root}: lerobot returned the rows in two orders; re-export the dataset")
    ep_to = np.array([ds.meta.episodes[int(e)]["dataset_to_index"] for e in episode], dtype=np.int64)
    order = np.argsort(index)
    target = np.zeros((f, k, horizon, 4), np.float32)
    valid = np.zeros((f, k, horizon), np.float32)
    for h in range(1, horizon + 1):
        inside = index + h < ep_to  # (F,)
        ahead = order[np.clip(np.searchsorted(index[order], np.minimum(index + h, ep_to - 1)), 0, f - 1)]
        ok = inside[:, None] & located & located[ahead]  # (F, K)
        target[:, :, h - 1, :3] = np.where(ok[..., None], mid[ahead] - mid, 0.0)
        target[:, :, h - 1, 3] = np.where(ok, closed[ahead], 0.0)
        valid[:, :, h - 1] = ok
    return dataclasses.replace(
        base, queries=mid.astype(np.float32), visibility=located.astype(np.float32), target=target, valid=valid,
        known=located.astype(np.float32), contact_valid=None)


def load_tool_training_table(cfg):
    """(table, ``cfg`` with ``data.tools`` resolved) of a ``data.targets: tool`` :class:`TrainConfig`: the table of
    :func:`load_tool_frame_table` at ``cfg.model.horizon``; a non-empty ``cfg.data.tools`` that is not the
    dataset's raises :class:`ConfigError`."""
    k = dataset_tools(cfg.dataset)
    names = dataset_tool_names(cfg.dataset, k)
    if cfg.data.tools and tuple(cfg.data.tools) != names:
        raise ConfigError(f"{cfg.dataset}: its tools are {list(names)}, but data.tools = {list(cfg.data.tools)}; "
                          "leave data.tools empty (the trainer reads them from the dataset)")
    table = load_tool_frame_table(cfg.dataset, cfg.repo_id, horizon=cfg.model.horizon)
    log.info("%s: Tool Flow targets of %d tools %s, H = %d", cfg.dataset, k, list(names), table.horizon)
    return table, cfg.replace(data=cfg.data.replace(tools=names))


@dataclass(frozen=True)
class GeneratorKind:
    """What a generator checkpoint was trained to predict (its config.yaml's ``data`` section)."""

    checkpoint: Path
    """The step folder."""
    targets: str
    """``contact_flow`` (SurgFlow, also every checkpoint written before the field existed) or ``tool``."""
    tools: tuple[str, ...]
    """``tool``: the tools whose jaw midpoints are the queries, in query order."""


def read_generator_kind(path: str | Path) -> GeneratorKind:
    """:class:`GeneratorKind` of a generator run or step folder (``resolve_checkpoint``'s rules)."""
    from flowkit.model.checkpoint import CONFIG_FILE, resolve_checkpoint

    ckpt = resolve_checkpoint(path)
    f = ckpt / CONFIG_FILE
    try:
        data = yaml.safe_load(f.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise InputError(f"{f}: cannot read the run's config ({exc}); point --checkpoint at a run folder") from exc
    section = data.get("data") if isinstance(data, dict) else None
    section = section if isinstance(section, dict) else {}
    return GeneratorKind(checkpoint=ckpt, targets=str(section.get("targets", "contact_flow")),
                         tools=tuple(str(t) for t in section.get("tools") or ()))


def require_generator_kind(path: str | Path, targets: str, *, policy: str) -> GeneratorKind:
    """:func:`read_generator_kind` of ``path``, refused with :class:`ConfigError` (the fix named) unless it predicts
    ``targets`` (``contact_flow`` for SurgFlow's policies, ``tool`` for ``tool_flow``)."""
    kind = read_generator_kind(path)
    if kind.targets == targets:
        return kind
    if kind.targets == "tool":
        raise ConfigError(
            f"{kind.checkpoint}: a Tool Flow generator (config.yaml data.targets: tool, queries = the jaw midpoints "
            f"of {list(kind.tools)}); --policy {policy} needs a SurgFlow contact-flow generator: deploy this one with "
            "--policy tool_flow, or train SurgFlow with `flowkit train DATASET --config cpu_real`")
    raise ConfigError(
        f"{kind.checkpoint}: a SurgFlow contact-flow generator (config.yaml data.targets: {kind.targets}); --policy "
        f"{policy} needs a Tool Flow generator: train one with `{TRAIN_COMMAND}`")
