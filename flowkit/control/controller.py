"""The contact-flow controller: predicted contact flow -> per-arm waypoint chunks (paper Sec. III-D).

A LeRobot-style policy object: ``reset()`` at the start of an episode, ``step(prediction, arms)`` each
replanning, returning one :class:`ControlChunk` (a list of :class:`Waypoint` per arm) that the driver
executes before asking for the next prediction. Pure numpy: the simulator, the robot adapters and the
predictor are the caller's; nothing here imports them.

Per-arm state machine
---------------------
``FREE`` (jaw open, not engaged):
    Gating over the valid queries not claimed by a HOLDING arm: the first horizon step at which some
    contact exceeds ``tau_on`` (:func:`~flowkit.control.gating.first_onset_step`); the grasping queries at
    that step are clustered with radius ``r_c``; clusters go to the FREE arms by proximity of their grasp
    point to each arm's jaw midpoint (linear assignment; more clusters than arms: highest contact wins).
    An arm given a cluster emits the APPROACH chunk and becomes HOLDING; an arm without one holds still.
``APPROACH`` (one chunk, orientation fixed):
    ``[pre-grasp (standoff back along the approach axis), jaw "open"] -> [grasp pose] -> [dwell, jaw
    "close"]``. The grasp point is ``q^max`` (the cluster's highest-contact query) at its predicted
    position at the onset step; the jaw midpoint is put on it, the tip half a jaw length (plus the
    standoff) back along ``z``, as :func:`flowkit.sim.tasks.base.grasp_pose` does for the expert. The
    orientation comes from the object cloud at the query's current position
    (:mod:`flowkit.control.orientation`: tissue opposite the surface normal, needle hinge along the
    tangent, both tilted toward the arm's shaft by ``approach_tilt``).
``HOLDING`` (jaw closed):
    Each replanning, the valid queries whose next-step contact is at least ``tau_off`` are split among the
    HOLDING arms by nearest jaw midpoint, clustered with ``r_c``, and each arm's support set is its cluster
    nearest its jaw midpoint (within ``support_radius_m``). Queries in another arm's support are never in
    this one's; a support may be a single query (``min_cluster_size`` only gates new grasps). For
    ``h = 1..replan_steps`` the weights are the predicted contact ``c_{t+h}`` over the support (Eq. 11)
    and Eq. (10) is solved about ``p_t`` (:func:`~flowkit.control.fit.weighted_rigid_fit`); the waypoint
    is ``p_cmd = p_t + du``, ``R_cmd = dR R_t``, each relative to the pose at ``t`` (not chained).
    Weights that are all zero at a step: that waypoint repeats the previous one (hold).
``RELEASE``:
    When the arm has no support set (the max contact near its jaw over the chunk, or over
    ``release_window_steps``, fell below ``tau_off``) at
    ``release_confirmations`` consecutive replannings (default 1: at once; until then it holds still), the
    chunk is ``[dwell, jaw "open"] -> [retreat by release_retreat_m along the tip's -z]`` and the arm is
    FREE again.

Decisions
---------
- ``p_t`` is the **tip** position (the origin of ``T_obj_tip``, the frame the driver commands). Eq. (10)'s
  rigid motion ``x -> R x + c' - R c`` does not depend on the pivot, so the commanded tip pose equals the
  one a jaw-midpoint pivot would give; only the split into ``(dR, du)`` differs.
- Support sets use contact at the next step (``c_{t+1}``) and ``>= tau_off``; grasp onset uses
  ``> tau_on``. With ``tau_off < tau_on`` a grasp survives a dip between the two (hysteresis).
- A handover is not scripted: the receiver (FREE) gates on the queries the provider does not hold, so it
  approaches and closes while the provider still holds; the provider releases only once the predicted
  contact near its own jaw falls.
- Degenerate supports (collinear needle segments, single points) use the fit's documented fallback
  (:mod:`flowkit.control.fit`); ``rank_deficient`` is recorded in the :class:`ArmDecision`.
- The controller's own state is authoritative: ``ArmObservation.jaw_closed`` is recorded, not obeyed.
- A grasp that the perception does not show is flagged, not acted on: a HOLDING arm's decision carries how far
  its jaw and its grasped queries moved since its first tracking step, and ``object_follows = False`` once the jaw
  has moved ``follow_check_m`` and the queries less than ``follow_min_ratio`` of it (a rigid grasp carries its
  object; a perception that lost it keeps the queries where they were).
- A prediction holding NaN or inf raises :class:`flowkit.errors.InputError` naming the field (the rollout
  records it as a failure); every waypoint the controller emits is finite.

Horizon index convention: ``flow_m[:, j]`` and ``contact[:, j]`` are step ``t + j + 1``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from flowkit.control.config import ControllerConfig
from flowkit.control.fit import weighted_rigid_fit
from flowkit.control.gating import assign_clusters_to_arms, clusters_of, grasp_point, merge_close_clusters
from flowkit.control.orientation import grasp_tip_pose, needle_grasp_rotation, tissue_grasp_rotation
from flowkit.errors import ConfigError, InputError

ObjectKind = Literal["tissue", "needle"]
OBJECT_KINDS: tuple[str, ...] = ("tissue", "needle")
ArmMode = Literal["free", "holding"]
#: What an arm does in one chunk: stays put, approaches and closes, tracks the flow (Eq. 10), releases.
ArmAction = Literal["idle", "approach", "track", "release"]


def shrink_rotation(dR: np.ndarray, du: np.ndarray, q_t: np.ndarray, weights: np.ndarray, p_t: np.ndarray,
                    prior_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (10)'s ``(dR, du)`` with the rotation angle scaled by ``r^2 / (r^2 + prior_m^2)`` (``r``: the weighted
    RMS spread of ``q_t``) and the translation re-solved so the weighted centroid still lands where the fit put
    it (``ControllerConfig.rotation_prior_m``)."""
    from scipy.spatial.transform import Rotation

    w = np.clip(np.asarray(weights, float), 0.0, None)
    w = w / w.sum()
    c = w @ q_t
    r2 = float(w @ np.sum((q_t - c) ** 2, axis=1))
    k = r2 / (r2 + prior_m**2)
    dR_s = Rotation.from_rotvec(k * Rotation.from_matrix(dR).as_rotvec()).as_matrix()
    c_new = p_t + du + dR @ (c - p_t)  # where the fit moves the centroid
    return dR_s, c_new - p_t - dR_s @ (c - p_t)


def _finite_array(name: str, value, shape_desc: str, ndim: int, last: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        raise InputError(f"ContactFlowPrediction.{name} must be {shape_desc}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise InputError(
            f"ContactFlowPrediction.{name} holds {bad} NaN/inf values; the predictor output is unusable "
            f"(check the checkpoint and the input clouds)"
        )
    return arr


# eq=False on the records below: they hold arrays, whose == is element-wise and has no truth value.
@dataclass(frozen=True, kw_only=True, eq=False)
class ContactFlowPrediction:
    """One contact-flow prediction, all in the canonical object frame, metres. Validated on construction."""

    queries_m: np.ndarray
    """(K, 3) Q_t, the query positions at time t."""
    flow_m: np.ndarray
    """(K, H, 3) predicted displacements ``q_{t+h} - q_t`` for h = 1..H."""
    contact: np.ndarray
    """(K, H) predicted contact ``c_{t+h}`` in [0, 1]."""
    valid: np.ndarray
    """(K,) bool; invalid queries (lost tracks) never gate nor support a fit."""
    cloud_m: np.ndarray
    """(N, 3) object cloud P_t (normals, needle tangents)."""
    object_kind: str
    """``tissue`` or ``needle``: picks the grasp-orientation rule."""

    def __post_init__(self) -> None:
        q = _finite_array("queries_m", self.queries_m, "(K, 3) metres", 2, 3)
        f = _finite_array("flow_m", self.flow_m, "(K, H, 3) metres", 3, 3)
        c = _finite_array("contact", self.contact, "(K, H) in [0, 1]", 2)
        cloud = _finite_array("cloud_m", self.cloud_m, "(N, 3) metres", 2, 3)
        v = np.asarray(self.valid)
        K = q.shape[0]
        if f.shape[0] != K or c.shape != f.shape[:2] or v.shape != (K,):
            raise InputError(
                f"ContactFlowPrediction: shapes disagree: queries_m {q.shape}, flow_m {f.shape} (K, H, 3), "
                f"contact {c.shape} (K, H), valid {v.shape} (K,)"
            )
        if f.shape[1] < 1:
            raise InputError("ContactFlowPrediction.flow_m has horizon H = 0; need at least one future step")
        if self.object_kind not in OBJECT_KINDS:
            raise InputError(f"ContactFlowPrediction.object_kind must be one of {OBJECT_KINDS}, got {self.object_kind!r}")
        for name, arr in (("queries_m", q), ("flow_m", f), ("contact", np.clip(c, 0.0, 1.0)), ("cloud_m", cloud)):
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "valid", v.astype(bool))

    @property
    def horizon(self) -> int:
        """H, the predicted future steps."""
        return int(self.flow_m.shape[1])


@dataclass(frozen=True, kw_only=True, eq=False)
class ArmObservation:
    """What the controller needs to know about one arm at time t (object frame)."""

    name: str
    T_obj_tip: np.ndarray
    """(4, 4) current tip pose in the object frame; z is the approach axis."""
    jaw_closed: bool
    """Whether the jaw is closed now (recorded in the decision; the controller's own state rules)."""
    jaw_length_m: float
    """Jaw length, metres: the jaw midpoint is ``tip + jaw_length_m / 2 * z``."""
    shaft_dir_obj: np.ndarray | None = None
    """(3,) unit vector remote centre -> tip, object frame; None: no shaft tilt of the approach."""
    remote_center_obj_m: np.ndarray | None = None
    """(3,) the arm's remote centre of motion (port), object frame, or None. When given, an approach is tilted
    toward the shaft direction *through the grasp point* (remote centre -> grasp point), the direction the shaft will
    have on arrival, instead of the current ``shaft_dir_obj``: the wrist then stays in range as the scripted
    expert's ``grasp_pose`` keeps it."""

    def __post_init__(self) -> None:
        T = np.asarray(self.T_obj_tip, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"ArmObservation({self.name!r}).T_obj_tip must be a finite (4, 4) pose, got shape {T.shape}")
        object.__setattr__(self, "T_obj_tip", T)
        if not (np.isfinite(self.jaw_length_m) and self.jaw_length_m > 0):
            raise InputError(f"ArmObservation({self.name!r}).jaw_length_m must be > 0 metres, got {self.jaw_length_m!r}")
        if self.shaft_dir_obj is not None:
            s = np.asarray(self.shaft_dir_obj, dtype=np.float64).reshape(-1)
            if s.shape != (3,) or not np.all(np.isfinite(s)) or not np.linalg.norm(s) > 0:
                raise InputError(f"ArmObservation({self.name!r}).shaft_dir_obj must be a finite non-zero (3,) vector or None")
            object.__setattr__(self, "shaft_dir_obj", s / np.linalg.norm(s))

    @property
    def tip_m(self) -> np.ndarray:
        """(3,) tip position p_t, object frame."""
        return self.T_obj_tip[:3, 3]

    @property
    def jaw_midpoint_m(self) -> np.ndarray:
        """(3,) jaw midpoint, half a jaw length beyond the tip along z, object frame."""
        return self.T_obj_tip[:3, 3] + 0.5 * self.jaw_length_m * self.T_obj_tip[:3, 2]


@dataclass(frozen=True, kw_only=True, eq=False)
class Waypoint:
    """One commanded tip pose, reached at the end of ``duration_s`` (the driver interpolates)."""

    T_obj_tip: np.ndarray
    """(4, 4) target tip pose, object frame."""
    duration_s: float
    jaw: Literal["open", "close"] | None = None
    """Jaw command applied at the waypoint's start; None leaves the jaw as it is."""
    label: str = ""


@dataclass(frozen=True, kw_only=True, eq=False)
class ArmDecision:
    """Why an arm got its waypoints, for logging and visualisation."""

    arm: str
    action: ArmAction
    mode_after: ArmMode
    support: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Query indices of the arm's cluster (approach) or support set (track)."""
    grasp_index: int | None = None
    """Approach: the query chosen as q^max."""
    grasp_point_m: np.ndarray | None = None
    """Approach: (3,) where the jaw midpoint is sent, object frame."""
    onset_step: int | None = None
    """Approach: horizon index j (step t + j + 1) of the first contact above tau_on."""
    fit_residual_m: float | None = None
    """Track: the largest weighted RMS residual of Eq. (10) over the chunk, metres."""
    rank_deficient: bool = False
    """Track: some step of the chunk used the collinear / single-point fallback."""
    held_steps: int = 0
    """Track: steps whose weights were all zero (the pose was held)."""
    engaged: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Approach: the queries the grasp engages (its cluster and every valid query within ``support_radius_m`` of
    the grasp point at the onset); while holding, the arm's support never leaves them (Sec. III-D: an arm releases
    when *that grasping cluster*'s contact falls, not when another grasp's contact reaches its neighbourhood)."""
    jaw_closed_observed: bool = False
    jaw_moved_m: float | None = None
    """Track: how far the jaw midpoint has moved since the grasp's first tracking step, metres."""
    object_moved_m: float | None = None
    """Track: how far the grasped queries' centroid (the valid ones) has moved over the same time, metres."""
    object_follows: bool = True
    """Track: False when the jaw has moved ``follow_check_m`` and the grasped queries less than ``follow_min_ratio``
    of it (``ControllerConfig.follow_check_m``): the perceived object does not follow the jaw that holds it."""


@dataclass(frozen=True, kw_only=True, eq=False)
class ControlChunk:
    """One chunk: per arm name, the waypoints to execute in order, and the decision that produced them."""

    waypoints: dict[str, list[Waypoint]]
    decisions: dict[str, ArmDecision]

    @property
    def duration_s(self) -> float:
        """The longest arm's total duration; arms that finish earlier hold their last pose."""
        return max((sum(w.duration_s for w in wps) for wps in self.waypoints.values()), default=0.0)


@dataclass
class _ArmState:
    mode: ArmMode = "free"
    grasp_cluster: np.ndarray | None = None
    """Query indices of the cluster this arm grasped (fixed at gating; its support never leaves it)."""
    low_replans: int = 0
    """Consecutive replannings at which this HOLDING arm's support was empty (``release_confirmations``)."""
    follow_ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """(jaw midpoint, grasped queries' positions, their validity) at the grasp's first tracking step, object frame
    (the follow check, ``ControllerConfig.follow_check_m``); None before it."""


class ContactFlowController:
    """Sec. III-D controller: gating for grasp/release, Eq. (10)-(11) fits for motion (module docstring)."""

    name = "contact_flow"

    def __init__(self, cfg: ControllerConfig, arm_names: tuple[str, ...]):
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"ContactFlowController: cfg must be a ControllerConfig, got {type(cfg).__name__}")
        names = tuple(arm_names)
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"ContactFlowController: arm_names must be non-empty and unique, got {names!r}")
        self.cfg = cfg
        self.arm_names = names
        self._state: dict[str, _ArmState] = {}
        self.reset()

    def reset(self) -> None:
        """Every arm FREE (start of an episode)."""
        self._state = {n: _ArmState() for n in self.arm_names}

    def mode(self, arm: str) -> ArmMode:
        """The arm's mode after the last :meth:`step`."""
        return self._state[arm].mode

    # --- the policy step ---------------------------------------------------------------------------------

    def step(self, pred: ContactFlowPrediction, arms: list[ArmObservation]) -> ControlChunk:
        """One replanning: waypoints for every arm from the prediction at time t.

        Args:
            pred: the contact-flow prediction at t (object frame).
            arms: one observation per name in ``arm_names`` (any order).

        Returns:
            A :class:`ControlChunk` with a (non-empty) waypoint list and a decision for every arm.

        Raises:
            InputError: an arm is missing or unknown (the prediction validates itself).
        """
        if not isinstance(pred, ContactFlowPrediction):
            raise InputError(f"ContactFlowController.step: pred must be a ContactFlowPrediction, got {type(pred).__name__}")
        obs = {a.name: a for a in arms}
        if set(obs) != set(self.arm_names) or len(obs) != len(arms):
            raise InputError(
                f"ContactFlowController.step: got observations for {[a.name for a in arms]}, "
                f"expected one for each of {list(self.arm_names)}"
            )
        K = pred.queries_m.shape[0]
        claimed = np.zeros(K, dtype=bool)
        waypoints: dict[str, list[Waypoint]] = {}
        decisions: dict[str, ArmDecision] = {}

        # HOLDING arms first: their support sets are excluded from the FREE arms' gating.
        holding = [n for n in self.arm_names if self._state[n].mode == "holding"]
        supports = self._support_sets(pred, [obs[n] for n in holding])
        for n in holding:
            sup = supports[n]
            st = self._state[n]
            if sup.size == 0:
                st.low_replans += 1
                if st.low_replans >= self.cfg.release_confirmations:
                    waypoints[n], decisions[n] = self._release(obs[n])
                    st.mode, st.low_replans = "free", 0
                else:  # not confirmed yet: keep the jaws closed and hold still
                    waypoints[n], decisions[n] = self._hold(pred, obs[n])
            else:
                st.low_replans = 0
                claimed[sup] = True
                waypoints[n], decisions[n] = self._track(pred, obs[n], sup)
                decisions[n] = self._follow_check(pred, obs[n], st, decisions[n])

        free = [n for n in self.arm_names if self._state[n].mode == "free" and n not in decisions]
        held_mids = [obs[n].jaw_midpoint_m for n in holding if self._state[n].mode == "holding"]
        for n, (wps, dec) in self._gate(pred, [obs[n] for n in free], claimed, held_mids).items():
            waypoints[n], decisions[n] = wps, dec
            self._state[n].mode = dec.mode_after
            if dec.action == "approach":
                self._state[n].grasp_cluster = np.asarray(dec.engaged, dtype=np.int64)
                self._state[n].follow_ref = None

        for n, wps in waypoints.items():  # invariant, not input validation
            for w in wps:
                if not np.all(np.isfinite(w.T_obj_tip)):
                    raise RuntimeError(f"ContactFlowController produced a non-finite pose for arm {n} ({w.label})")
        order = {n: i for i, n in enumerate(self.arm_names)}
        return ControlChunk(
            waypoints=dict(sorted(waypoints.items(), key=lambda kv: order[kv[0]])),
            decisions=dict(sorted(decisions.items(), key=lambda kv: order[kv[0]])),
        )

    # --- HOLDING -----------------------------------------------------------------------------------------

    def _support_sets(self, pred: ContactFlowPrediction, arms: list[ArmObservation]) -> dict[str, np.ndarray]:
        """Per HOLDING arm, the query indices of its support set (empty: release)."""
        cfg = self.cfg
        out = {a.name: np.zeros(0, dtype=np.int64) for a in arms}
        if not arms:
            return out
        q = pred.queries_m
        # Over the chunk about to run: an arm releases when its region's contact stays below tau_off for the whole
        # chunk, not when it has not yet risen at the first step (a grasp just closed: Eq. 4 rises by alpha a frame).
        steps = cfg.release_window_steps or cfg.replan_steps
        window = pred.contact[:, : max(1, min(steps, pred.horizon))].max(axis=1)
        above = np.flatnonzero(pred.valid & (window >= cfg.tau_off))
        if above.size == 0:
            return out
        mids = np.stack([a.jaw_midpoint_m for a in arms])
        dist = np.linalg.norm(q[above][:, None, :] - mids[None], axis=-1)  # (m, A)
        nearest = np.argmin(dist, axis=1)
        for ai, a in enumerate(arms):
            cell = above[nearest == ai]
            # Sec. III-D: the arm releases when *that grasping cluster*'s contact falls: its support stays within
            # the queries it grasped (another grasp's contact reaching them does not hold this arm).
            grasped = self._state[a.name].grasp_cluster
            if grasped is not None:
                cell = np.intersect1d(cell, grasped)
            best, best_d = None, np.inf
            for cl in clusters_of(cell, q, cfg.cluster_radius_m, 1):
                d = float(np.min(np.linalg.norm(q[cl] - mids[ai], axis=1)))
                if d < best_d:
                    best, best_d = cl, d
            # The radii tell this jaw's contact from another holding jaw's; with one arm holding, all contact is its
            # own and it holds while its grasped region's contact lasts (perceived queries can sit mm off its jaw).
            if best is not None and (len(arms) == 1 or best_d <= min(cfg.support_radius_m, cfg.hold_radius_m)):
                out[a.name] = best
        return out

    def _follow_check(self, pred: ContactFlowPrediction, arm: ArmObservation, st: _ArmState,
                      dec: ArmDecision) -> ArmDecision:
        """``dec`` with the follow check's fields (``ControllerConfig.follow_check_m``): the jaw's and the grasped
        queries' displacement since the grasp's first tracking step, over the queries valid at both times."""
        idx = st.grasp_cluster if st.grasp_cluster is not None and st.grasp_cluster.size else dec.support
        if st.follow_ref is None:
            st.follow_ref = (arm.jaw_midpoint_m.copy(), pred.queries_m[idx].copy(), pred.valid[idx].copy())
            return dataclasses.replace(dec, jaw_moved_m=0.0, object_moved_m=0.0)
        jaw0, q0, v0 = st.follow_ref
        both = v0 & pred.valid[idx]
        jaw_moved = float(np.linalg.norm(arm.jaw_midpoint_m - jaw0))
        obj_moved = (float(np.linalg.norm(pred.queries_m[idx][both].mean(0) - q0[both].mean(0))) if both.any()
                     else 0.0)  # every grasped query lost since: nothing of the object is seen to follow
        follows = not (self.cfg.follow_check_m > 0 and jaw_moved >= self.cfg.follow_check_m
                       and obj_moved < self.cfg.follow_min_ratio * jaw_moved)
        return dataclasses.replace(dec, jaw_moved_m=jaw_moved, object_moved_m=obj_moved, object_follows=follows)

    def _track(self, pred: ContactFlowPrediction, arm: ArmObservation, sup: np.ndarray) -> tuple[list[Waypoint], ArmDecision]:
        """Eq. (10)-(11) for h = 1..replan_steps over the support ``sup``; zero weights hold the pose."""
        cfg = self.cfg
        T_t = arm.T_obj_tip
        p_t, R_t = T_t[:3, 3], T_t[:3, :3]
        q_t = pred.queries_m[sup]
        wps: list[Waypoint] = []
        T_prev = T_t
        residual, rank_def, held = 0.0, False, 0
        for j in range(min(cfg.replan_steps, pred.horizon)):
            w = pred.contact[sup, j]
            if not np.sum(w) > 0:
                T = T_prev  # Eq. (11) undefined: hold
                held += 1
            else:
                delta = weighted_rigid_fit(q_t, q_t + pred.flow_m[sup, j], w, p_t, collinear_ratio=cfg.collinear_ratio)
                dR, du = delta.dR, delta.du
                if cfg.rotation_prior_m > 0:
                    dR, du = shrink_rotation(dR, du, q_t, w, p_t, cfg.rotation_prior_m)
                T = np.eye(4)
                T[:3, :3] = dR @ R_t
                T[:3, 3] = p_t + du
                residual = max(residual, delta.residual_m)
                rank_def = rank_def or delta.rank_deficient
            wps.append(Waypoint(T_obj_tip=T, duration_s=cfg.step_duration_s, jaw=None, label="track"))
            T_prev = T
        dec = ArmDecision(
            arm=arm.name, action="track", mode_after="holding", support=sup, fit_residual_m=residual,
            rank_deficient=rank_def, held_steps=held, jaw_closed_observed=bool(arm.jaw_closed),
        )
        return wps, dec

    def _stay(self, pred: ContactFlowPrediction, arm: ArmObservation, label: str) -> tuple[list[Waypoint], int]:
        """One waypoint at the arm's current pose for a chunk's duration, and the chunk's steps."""
        n = min(self.cfg.replan_steps, pred.horizon)
        return [Waypoint(T_obj_tip=arm.T_obj_tip.copy(), duration_s=self.cfg.step_duration_s * n, jaw=None,
                         label=label)], n

    def _hold(self, pred: ContactFlowPrediction, arm: ArmObservation) -> tuple[list[Waypoint], ArmDecision]:
        """A HOLDING arm whose release is not confirmed yet: jaws stay closed, the pose stays."""
        wps, n = self._stay(pred, arm, "hold")
        return wps, ArmDecision(arm=arm.name, action="track", mode_after="holding", support=np.zeros(0, np.int64),
                                held_steps=n, jaw_closed_observed=bool(arm.jaw_closed))

    def _release(self, arm: ArmObservation) -> tuple[list[Waypoint], ArmDecision]:
        """Open in place, then back off along the tip's -z."""
        cfg = self.cfg
        T = arm.T_obj_tip
        back = T.copy()
        back[:3, 3] = T[:3, 3] - cfg.release_retreat_m * T[:3, 2]
        wps = [
            Waypoint(T_obj_tip=T.copy(), duration_s=cfg.release_duration_s, jaw="open", label="release"),
            Waypoint(T_obj_tip=back, duration_s=cfg.retreat_duration_s, jaw=None, label="retreat"),
        ]
        return wps, ArmDecision(arm=arm.name, action="release", mode_after="free", jaw_closed_observed=bool(arm.jaw_closed))

    # --- FREE --------------------------------------------------------------------------------------------

    def _idle(self, pred: ContactFlowPrediction, arm: ArmObservation) -> tuple[list[Waypoint], ArmDecision]:
        wps, _ = self._stay(pred, arm, "idle")
        return wps, ArmDecision(arm=arm.name, action="idle", mode_after="free", jaw_closed_observed=bool(arm.jaw_closed))

    def _gate(
        self, pred: ContactFlowPrediction, arms: list[ArmObservation], claimed: np.ndarray,
        held_mids: list[np.ndarray] | None = None,
    ) -> dict[str, tuple[list[Waypoint], ArmDecision]]:
        """Sec. III-D gating for the FREE ``arms`` over the unclaimed valid queries.

        The onset is the first horizon step with a *new* cluster, clustered over the unclaimed valid
        above-threshold queries farther than ``support_radius_m`` from every holding arm's jaw midpoint (the ones
        nearer are that grasp's contact spreading as it rises; leaving them out before clustering also keeps them
        from chaining a new region to the held one). A cluster whose grasp point lies within
        ``support_radius_m + cluster_radius_m / 2`` of a held jaw (at t) is the rim of that held region and is
        skipped too: two grasps need that much room, and for the same reason clusters whose grasp points are nearer
        each other than that are fragments of one region and merged (:func:`merge_close_clusters`).
        """
        cfg = self.cfg
        out = {a.name: self._idle(pred, a) for a in arms}
        if not arms:
            return out
        eligible = pred.valid & ~claimed
        mids = np.zeros((0, 3)) if not held_mids else np.stack([np.asarray(m, dtype=np.float64) for m in held_mids])
        for j in range(pred.horizon):
            q_on = pred.queries_m + pred.flow_m[:, j]
            c_on = pred.contact[:, j]
            cand = eligible & (c_on > cfg.tau_on)
            if mids.size:  # next to a held jaw: that grasp's contact spreading as it rises
                # (distances at t: a held jaw moves with its queries, so compare where both are now)
                cand &= np.min(np.linalg.norm(pred.queries_m[:, None] - mids[None], axis=-1), axis=1) > cfg.support_radius_m
            clusters = clusters_of(np.flatnonzero(cand), q_on, cfg.cluster_radius_m, cfg.min_cluster_size)
            g_idx = [grasp_point(cl, c_on, q_on) for cl in clusters]
            if mids.size:  # the rim of a held region: its best query borders the held jaw
                keep = [i for i, g in enumerate(g_idx)
                        if float(np.min(np.linalg.norm(pred.queries_m[g] - mids, axis=1)))
                        > cfg.support_radius_m + 0.5 * cfg.cluster_radius_m]
                clusters, g_idx = [clusters[i] for i in keep], [g_idx[i] for i in keep]
            # Fragments of one region (queries sparser than r_c) are one grasp: the same room two grasps need.
            clusters, g_idx = merge_close_clusters(clusters, g_idx, q_on, c_on,
                                                   cfg.support_radius_m + 0.5 * cfg.cluster_radius_m)
            if not clusters:
                continue
            # Proximity to each arm's port when every arm gives one (where an arm can reach from does not change
            # with where it was parked), else to its jaw midpoint.
            anchors = ([a.remote_center_obj_m for a in arms] if all(a.remote_center_obj_m is not None for a in arms)
                       else [a.jaw_midpoint_m for a in arms])
            assignment = assign_clusters_to_arms(
                q_on[g_idx], np.stack([np.asarray(x, dtype=np.float64) for x in anchors]), np.array([c_on[g] for g in g_idx])
            )
            for ci, ai in assignment.items():
                arm = arms[ai]
                out[arm.name] = self._approach(pred, arm, clusters[ci], g_idx[ci], q_on[g_idx[ci]], j)
            return out
        return out

    def _approach(
        self, pred: ContactFlowPrediction, arm: ArmObservation, cluster: np.ndarray, g: int, point_m: np.ndarray, j: int
    ) -> tuple[list[Waypoint], ArmDecision]:
        """Pre-grasp (jaw open) -> grasp -> close, orientation fixed."""
        cfg = self.cfg
        up = np.asarray(cfg.up_dir_obj, dtype=np.float64)
        R_cur = arm.T_obj_tip[:3, :3]
        at = pred.queries_m[g]  # the geometry is read from P_t at the query's current position
        shaft = arm.shaft_dir_obj
        if arm.remote_center_obj_m is not None:
            d = np.asarray(point_m, dtype=np.float64) - np.asarray(arm.remote_center_obj_m, dtype=np.float64)
            if np.linalg.norm(d) > 1e-9:
                shaft = d / np.linalg.norm(d)
        if pred.object_kind == "needle":
            R = needle_grasp_rotation(
                pred.cloud_m, at, up_dir=up, R_current=R_cur, shaft_dir=shaft, tilt=cfg.approach_tilt,
                radius_m=cfg.tangent_radius_m,
            )
        else:
            R = tissue_grasp_rotation(
                pred.cloud_m, at, up_dir=up, R_current=R_cur, shaft_dir=shaft, tilt=cfg.approach_tilt,
                k=cfg.normal_neighbors,
            )
        T_pre = grasp_tip_pose(point_m, R, jaw_length_m=arm.jaw_length_m, standoff_m=cfg.approach_standoff_m)
        T_grasp = grasp_tip_pose(point_m, R, jaw_length_m=arm.jaw_length_m)
        wps = [
            Waypoint(T_obj_tip=T_pre, duration_s=cfg.approach_duration_s, jaw="open", label="approach"),
            Waypoint(T_obj_tip=T_grasp, duration_s=cfg.descend_duration_s, jaw=None, label="descend"),
            Waypoint(T_obj_tip=T_grasp.copy(), duration_s=cfg.close_duration_s, jaw="close", label="grasp"),
        ]
        q_on = pred.queries_m + pred.flow_m[:, j]
        engaged = np.union1d(np.asarray(cluster, dtype=np.int64), np.flatnonzero(
            pred.valid & (np.linalg.norm(q_on - np.asarray(point_m, dtype=np.float64), axis=1) <= cfg.support_radius_m)))
        dec = ArmDecision(
            arm=arm.name, action="approach", mode_after="holding", support=np.asarray(cluster, dtype=np.int64),
            engaged=engaged,
            grasp_index=int(g), grasp_point_m=np.asarray(point_m, dtype=np.float64).copy(), onset_step=int(j),
            jaw_closed_observed=bool(arm.jaw_closed),
        )
        return wps, dec
