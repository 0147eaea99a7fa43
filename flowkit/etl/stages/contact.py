"""``contact``: spatial contact evidence (Eq. 3) and the filtered contact score c_t^i (Eq. 4).

``contact: filtered``:

- Evidence, Eq. (3): ``e_t^i = exp(-max(||q_t^i - p^jaw_t|| - d_prox, 0) / lambda)``, with ``q_t^i`` the
  query's smoothed position (``positions: smooth``, from ``splines``) or its raw lifted one
  (``positions: raw``, from ``lift3d``) and ``p^jaw_t`` the jaw midpoint from ``tools``.
- Filter, Eq. (4), with ``c_0 = 0``, for ``t >= 1``::

      c_t = (1 - alpha) c_{t-1} + alpha e_t   if g_t = 1 and v_t = 1
      c_t = c_{t-1}                           if g_t = 1 and v_t = 0
      c_t = gamma c_{t-1}                     if g_t = 0

  ``v_t^i`` is ``lift3d.visibility`` (and, with smoothed positions, the spline coverage). When the jaw
  is closed but its midpoint is unknown (a tip lost), the evidence is undefined and the update holds,
  like an occluded query.
- Deviation, off by default (``occluded_by_jaw: true``): while closed, a query that is not visible and
  whose position (or, where unknown, its last known position) lies within ``d_prox`` of p^jaw is updated
  as if visible (the closing jaw hides the region it grasps); Eq. (4) holds it otherwise.
- ``g_t`` of a tool is its ``tools.jaw_closed`` where its mask (``masks.tool_mask``) lies at its tracked jaw
  keypoints (``tracks2d.tool_kp_uv``) and False elsewhere (``closed_needs_mask``, on by default): a tool mask
  that left the instrument its prompt named hands contact nothing.
- Bimanual: each tool runs its own filter (its own ``g_t``, its own evidence) and the contact field is the
  per-query maximum over tools, ``c_t^i = max_n c_t^{i,n}``: one field over the object, no tool labels.
  A tool that releases decays with ``gamma`` while the other's grasp keeps its region high.

Outputs:

- ``evidence``: (T, K) float32 in [0, 1], max over tools whose midpoint is known; NaN where the query
  position or every jaw midpoint is unknown.
- ``contact``: (T, K) float32 in [0, 1], ``c_t^i``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput


def contact_evidence(queries_m: np.ndarray, jaw_midpoint_m: np.ndarray, *, d_prox_m: float, lambda_m: float) -> np.ndarray:
    """Spatial evidence, Eq. (3), of every query against one jaw.

    Args:
        queries_m: (T, K, 3) query positions, metres, object frame; NaN where unknown.
        jaw_midpoint_m: (T, 3) jaw midpoint ``p^jaw_t``, metres, same frame; NaN where unknown.
        d_prox_m: plateau radius of maximum evidence, metres.
        lambda_m: decay length beyond the plateau, metres (> 0).

    Returns:
        (T, K) float64 ``e_t^i`` in (0, 1]; NaN where the query or the midpoint is unknown.
    """
    if not lambda_m > 0:
        raise ValueError(f"lambda_m must be > 0, got {lambda_m}")
    q = np.asarray(queries_m, dtype=np.float64)
    p = np.asarray(jaw_midpoint_m, dtype=np.float64)
    dist = np.linalg.norm(q - p[:, None, :], axis=-1)
    return np.exp(-np.maximum(dist - d_prox_m, 0.0) / lambda_m)


def contact_filter(
    evidence: np.ndarray, closed: np.ndarray, visible: np.ndarray, *, alpha: float, gamma: float,
    update_occluded: np.ndarray | None = None,
) -> np.ndarray:
    """The contact filter, Eq. (4), for one jaw.

    Args:
        evidence: (T, K) ``e_t^i``; NaN counts as not visible.
        closed: (T,) bool ``g_t``.
        visible: (T, K) bool ``v_t^i``.
        alpha: update rate in (0, 1]. gamma: decay factor in (0, 1).
        update_occluded: (T, K) bool or None; where True, a not-visible sample with finite evidence is
            updated as if visible (the ``occluded_by_jaw`` deviation, see :class:`ContactFilteredConfig`).
            None: Eq. (4) exactly.

    Returns:
        (T, K) float64 ``c_t^i``, ``c_0 = 0`` and the three cases of Eq. (4) for ``t >= 1``.
    """
    e = np.asarray(evidence, dtype=np.float64)
    g = np.asarray(closed, dtype=bool)
    v = np.asarray(visible, dtype=bool)
    if update_occluded is not None:
        v = v | np.asarray(update_occluded, dtype=bool)
    v = v & np.isfinite(e)
    T, K = e.shape
    c = np.zeros((T, K))
    for t in range(1, T):
        prev = c[t - 1]
        if g[t]:
            c[t] = np.where(v[t], (1.0 - alpha) * prev + alpha * np.where(v[t], e[t], 0.0), prev)
        else:
            c[t] = gamma * prev
    return c


def _forward_fill(x: np.ndarray) -> np.ndarray:
    """(T, K, 3) with NaN rows replaced by the last finite row before them (NaN before the first)."""
    out = np.array(x, dtype=np.float64)
    for t in range(1, out.shape[0]):
        gap = ~np.all(np.isfinite(out[t]), axis=-1)
        out[t, gap] = out[t - 1, gap]
    return out


@dataclass(frozen=True, kw_only=True)
class ContactFilteredConfig(StageConfig):
    """Eq. (3)-(4) parameters; lengths in millimetres."""

    pixel_fields = ("mask_radius_px",)

    d_prox_mm: float = 5.0
    """d_prox: plateau radius of maximum evidence around the jaw midpoint, millimetres."""
    lambda_mm: float = 2.0
    """lambda: decay length of the evidence beyond d_prox, millimetres."""
    alpha: float = 0.3
    """alpha in (0, 1]: rate at which new evidence enters the filter."""
    gamma: float = 0.8
    """gamma in (0, 1): per-frame decay while the jaw is open."""
    positions: str = "smooth"
    """Query positions q_t: ``smooth`` (splines.queries_smooth_m) or ``raw`` (lift3d.queries_obj_m)."""
    closed_needs_mask: bool = True
    """A tool counts as closed (``g_t``) only where its mask (``masks.tool_mask`` bit) lies within
    ``mask_radius_px`` of one of its tracked jaw keypoints (``tracks2d.tool_kp_uv``): where the mask left the
    instrument its prompt named (e.g. for a vessel loop of the same colour), the jaw's 3D position came from
    the wrong pixels, so that tool hands contact nothing there. Needs the pipeline's masks and tracks2d
    stages; ``tools.jaw_closed`` itself stays the geometric closure."""
    mask_radius_px: int = 6
    """Radius of the square searched around each keypoint for the tool's mask bit, pixels (for 640-px-wide
    images; scaled with the image like the tools stage's ``mask_radius_px``)."""
    occluded_by_jaw: bool = False
    """Deviation from Eq. (4), off by default: while the jaw is closed, a query that is not visible but
    whose position (where unknown: its last known one, e.g. before the spline's coverage ended) lies
    within ``d_prox`` of p^jaw is updated towards its evidence from that position as if visible, instead
    of held: the region a closing jaw grasps is the region it hides. False: Eq. (4) exactly (held)."""

    def __post_init__(self) -> None:
        if not self.d_prox_mm >= 0:
            raise ConfigError(f"ContactFilteredConfig.d_prox_mm must be >= 0 (mm), got {self.d_prox_mm!r}")
        if not self.lambda_mm > 0:
            raise ConfigError(f"ContactFilteredConfig.lambda_mm must be > 0 (mm), got {self.lambda_mm!r}")
        if not 0.0 < self.alpha <= 1.0:
            raise ConfigError(f"ContactFilteredConfig.alpha must be in (0, 1], got {self.alpha!r}")
        if not 0.0 < self.gamma < 1.0:
            raise ConfigError(f"ContactFilteredConfig.gamma must be in (0, 1), got {self.gamma!r}")
        if self.mask_radius_px < 0:
            raise ConfigError(f"ContactFilteredConfig.mask_radius_px must be >= 0 (px), got {self.mask_radius_px!r}")
        if self.positions not in ("smooth", "raw"):
            raise ConfigError(f"ContactFilteredConfig.positions must be 'smooth' or 'raw', got {self.positions!r}")


@register_stage
class ContactFiltered(EpisodeStage):
    """``contact: filtered``: per-tool Eq. (3)-(4), combined by the maximum over tools."""

    name = "contact"
    impl = "filtered"
    version = "2"  # 2: g_t only where the tool's mask is at its tracked jaw (closed_needs_mask)
    config_cls = ContactFilteredConfig
    inputs = ("lift3d", "splines", "tools")
    optional_inputs = ("masks", "tracks2d")
    outputs = ("evidence", "contact")

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """``evidence`` and ``contact`` (T, K) from the queries and the tools' midpoints and closure."""
        cfg = self.config
        vis = np.asarray(inputs["lift3d"]["visibility"], dtype=bool)
        if cfg.positions == "smooth":
            q = np.asarray(inputs["splines"]["queries_smooth_m"], dtype=np.float64)
            cov = np.asarray(inputs["splines"]["coverage"], dtype=bool)
            if "carried" in inputs["splines"]:  # carried by the jaw that holds it: the spline has its position
                vis = vis | np.asarray(inputs["splines"]["carried"], dtype=bool)
            vis = vis & cov
        else:
            q = np.asarray(inputs["lift3d"]["queries_obj_m"], dtype=np.float64)
            cov = np.all(np.isfinite(q), axis=-1)
        q_last = _forward_fill(np.where(cov[..., None], q, np.nan)) if cfg.occluded_by_jaw else q
        mid = np.asarray(inputs["tools"]["jaw_midpoint_obj_m"], dtype=np.float64)
        closed = np.asarray(inputs["tools"]["jaw_closed"], dtype=bool)
        T, K = vis.shape
        n = mid.shape[1]
        gated = 0
        tool_mask = inputs.get("masks", {}).get("tool_mask")
        kp_uv = inputs.get("tracks2d", {}).get("tool_kp_uv")
        if cfg.closed_needs_mask and n and tool_mask is not None and kp_uv is not None:
            from flowkit.etl.stages.tools import tool_mask_coverage

            on_mask = tool_mask_coverage(tool_mask, kp_uv, radius_px=cfg.mask_radius_px)
            gated = int(np.count_nonzero(closed & ~on_mask))
            closed = closed & on_mask
        evidence = np.full((T, K), np.nan)
        contact = np.zeros((T, K))
        for i in range(n):
            e = contact_evidence(q, mid[:, i], d_prox_m=cfg.d_prox_mm * 1e-3, lambda_m=cfg.lambda_mm * 1e-3)
            upd, e_f = None, e
            if cfg.occluded_by_jaw:
                # A hidden query's last known position (the spline covers little of what the jaw hides).
                dist = np.linalg.norm(q_last - mid[:, i][:, None, :], axis=-1)
                upd = dist <= cfg.d_prox_mm * 1e-3  # NaN distances compare False
                e_last = contact_evidence(q_last, mid[:, i], d_prox_m=cfg.d_prox_mm * 1e-3, lambda_m=cfg.lambda_mm * 1e-3)
                e_f = np.where(np.isfinite(e), e, e_last)
            c = contact_filter(e_f, closed[:, i], vis, alpha=cfg.alpha, gamma=cfg.gamma, update_occluded=upd)
            evidence = np.fmax(evidence, e)  # fmax ignores NaN unless both are NaN
            contact = np.maximum(contact, c)
        warnings = [] if n else [f"episode {ctx.episode}: no tools in the prompts; contact is 0 everywhere"]
        meta = {"max_contact": float(contact.max()) if contact.size else 0.0,
                "closed_frames_without_mask": gated}
        return {"evidence": evidence.astype(np.float32), "contact": contact.astype(np.float32)}, StageOutput(
            meta=meta, warnings=warnings
        )
