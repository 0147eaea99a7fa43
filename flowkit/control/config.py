"""``ControllerConfig``: the parameters of the contact-flow controller (paper Sec. III-D).

The paper names the thresholds (``tau_on``, the cluster radius ``r_c``) but gives no values; every default
here is a starting point chosen from the scripted experts' geometry (jaw sizes, standoffs, segment
durations in :mod:`flowkit.sim.tasks`) and is meant to be tuned by closed-loop measurement later.
Lengths are metres in the canonical object frame, durations seconds of simulated or wall time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flowkit.errors import ConfigError


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"ControllerConfig.{name} must be a finite number > 0, got {value!r}")


def _nonneg(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"ControllerConfig.{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """Gating (Sec. III-D "Contact to Gripper Action") and fitting (Eqs. 10-11) parameters.

    Defaults are chosen, not measured: they follow the scripted experts and are to be set by closed-loop
    measurement.
    """

    tau_on: float = 0.5
    """tau_on in (0, 1): a FREE arm grasps when a valid query's predicted contact exceeds it."""
    tau_off: float | None = None
    """Release threshold in (0, tau_on]: a HOLDING arm releases when the max predicted contact of its
    support set at the next step falls below it. None: equal to ``tau_on`` (the paper's rule, no
    hysteresis); after construction this field is always a float. ``tau_off < tau_on`` adds hysteresis:
    a grasp survives contact that dips below ``tau_on`` but stays above ``tau_off``."""
    release_confirmations: int = 1
    """Consecutive replannings whose prediction calls for a release before a HOLDING arm opens (a hysteresis in
    time; until then it holds still with the jaws closed). 1: at the first, the paper's rule. A learned model
    that cannot yet see that a grasp has just happened (the object has not moved) may predict the grasp onset
    still ahead for one replanning; 2 rides over it at the cost of one replanning of delay on a real release."""
    cluster_radius_m: float = 0.006
    """r_c, metres: two grasping queries closer than this share a cluster (transitively)."""
    min_cluster_size: int = 1
    """Clusters with fewer queries are ignored by the gating (1: a single query can trigger a grasp)."""
    support_radius_m: float = 0.0065
    """When two or more arms hold, an arm's support cluster must have a query within this distance of its jaw
    midpoint, metres; otherwise the arm has no support and releases (a single holding arm releases only when its
    grasped region's contact falls). The default is the radius inside which one jaw's
    evidence (Eq. 3, with the extraction's d_prox = 5 mm and lambda = 2 mm) can exceed 0.5: d_prox + lambda ln 2.
    Contact farther away is another jaw's (a handover's receiver), not this grasp's. A FREE arm's gating also
    ignores clusters within this distance of a holding arm's jaw (they are that grasp, spreading over the
    horizon as its contact rises)."""
    hold_radius_m: float = 0.005
    """When two or more arms hold, an arm keeps holding only while its support cluster has a query within this
    distance of its jaw midpoint, metres (checked after ``support_radius_m``). The default is the extraction's d_prox, the plateau of
    Eq. 3: a jaw that holds the object has queries at full evidence around it, while another jaw's contact reaching
    into this one's region stays beyond it."""
    approach_standoff_m: float = 0.01
    """Pre-grasp offset of the tip backwards along the approach axis, metres."""
    approach_duration_s: float = 1.0
    """Duration of the move to the pre-grasp pose (jaw opened at its start), seconds."""
    descend_duration_s: float = 0.6
    """Duration of the move from the pre-grasp pose onto the grasp pose, seconds."""
    close_duration_s: float = 0.3
    """Dwell at the grasp pose while the jaw closes, seconds."""
    release_duration_s: float = 0.3
    """Dwell at the current pose while the jaw opens on release, seconds."""
    release_retreat_m: float = 0.01
    """After opening, the tip backs off this far along its own -z (out of the object), metres."""
    retreat_duration_s: float = 0.5
    """Duration of the retreat after release, seconds."""
    release_window_steps: int = 0
    """Horizon steps over which a HOLDING arm's grasped region must stay below ``tau_off`` to release: its support
    is the region's queries whose contact reaches ``tau_off`` at some step of ``c_{t+1..t+w}``. 0 (default): the
    chunk about to run (``replan_steps``). A larger window (up to H) keeps a grasp whose contact the model predicts
    to return within the window, at the cost of a later release when the prediction really falls after a delay."""
    step_duration_s: float = 1.0 / 15.0
    """Duration of one horizon step, seconds: 1 / fps of the training data (15 fps)."""
    replan_steps: int = 4
    """Horizon steps of a HOLDING chunk (Eq. 10 solved for h = 1..replan_steps) before a new prediction."""
    rotation_prior_m: float = 0.0
    """0 (default): Eq. (10)'s rotation as fitted. > 0: each fitted rotation is shrunk toward none by the factor
    ``r^2 / (r^2 + rotation_prior_m^2)``, with ``r`` the support's weighted RMS spread (metres), keeping the
    support's weighted centroid on its predicted position. The rotation of a small support is ill-conditioned
    (flow noise of e mm on a support of r mm turns the tool by about e / r rad, every replanning), and under a
    learned, noisy flow those turns random-walk the wrist into its limits; the translation is unaffected. The
    loop still corrects a real rotation over the next replannings (a proportional gain below one)."""
    follow_check_m: float = 0.01
    """Plausibility check of a grasp (log only, the commands are unchanged): once a HOLDING arm's jaw midpoint has
    moved this far since its first tracking step, the grasped queries' centroid must have moved at least
    ``follow_min_ratio`` of that, or the decision says ``object_follows = False`` (the perception lost the grasped
    object, or the grasp slipped: a rigid grasp carries its object). 0 disables the check."""
    follow_min_ratio: float = 0.3
    """See ``follow_check_m``: in (0, 1]."""
    collinear_ratio: float = 0.05
    """A fit cluster whose weighted spread has 2nd/1st singular value below this counts as collinear
    (a needle segment): the rotation about its line is unobservable and the fit falls back (see
    :func:`flowkit.control.fit.weighted_rigid_fit`)."""
    approach_tilt: float = 0.35
    """In [0, 1]: 0 approaches exactly opposite the surface normal (needle: the needle plane's normal),
    1 along the arm's shaft; blends toward the shaft so the wrist stays in range (the experts use 0.35)."""
    normal_neighbors: int = 16
    """k nearest cloud points whose PCA gives the tissue normal at the grasp point."""
    tangent_radius_m: float = 0.004
    """Needle cloud points within this distance of the grasp point give its local tangent, metres."""
    up_dir_obj: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Unit-ish vector, object frame, pointing out of the surface toward the tools (the canonical object
    frame has the world's orientation, so +z is up): orients normals and the needle plane's normal."""

    def __post_init__(self) -> None:
        if not (isinstance(self.tau_on, (int, float)) and 0.0 < self.tau_on < 1.0):
            raise ConfigError(f"ControllerConfig.tau_on must be in (0, 1), got {self.tau_on!r}")
        if self.tau_off is None:
            object.__setattr__(self, "tau_off", float(self.tau_on))
        if not (isinstance(self.tau_off, (int, float)) and 0.0 < self.tau_off <= self.tau_on):
            raise ConfigError(
                f"ControllerConfig.tau_off must be in (0, tau_on={self.tau_on}] (hysteresis: tau_off <= tau_on), "
                f"got {self.tau_off!r}"
            )
        for name in (
            "cluster_radius_m", "support_radius_m", "hold_radius_m", "approach_duration_s", "descend_duration_s",
            "close_duration_s", "release_duration_s", "retreat_duration_s", "step_duration_s",
            "tangent_radius_m",
        ):
            _positive(name, getattr(self, name))
        if not (isinstance(self.follow_min_ratio, (int, float)) and 0.0 < self.follow_min_ratio <= 1.0):
            raise ConfigError(f"ControllerConfig.follow_min_ratio must be in (0, 1], got {self.follow_min_ratio!r}")
        for name in ("approach_standoff_m", "release_retreat_m", "follow_check_m"):
            _nonneg(name, getattr(self, name))
        if not (isinstance(self.release_window_steps, int) and not isinstance(self.release_window_steps, bool)
                and self.release_window_steps >= 0):
            raise ConfigError(f"ControllerConfig.release_window_steps must be an integer >= 0 (0: replan_steps), got "
                              f"{self.release_window_steps!r}")
        for name in ("min_cluster_size", "replan_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"ControllerConfig.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.normal_neighbors, int) and self.normal_neighbors >= 3):
            raise ConfigError(f"ControllerConfig.normal_neighbors must be an integer >= 3, got {self.normal_neighbors!r}")
        if not (isinstance(self.release_confirmations, int) and self.release_confirmations >= 1):
            raise ConfigError(f"ControllerConfig.release_confirmations must be an integer >= 1, got "
                              f"{self.release_confirmations!r}")
        if not (isinstance(self.rotation_prior_m, (int, float)) and self.rotation_prior_m >= 0.0):
            raise ConfigError(f"ControllerConfig.rotation_prior_m must be >= 0 metres, got {self.rotation_prior_m!r}")
        if not (isinstance(self.collinear_ratio, (int, float)) and 0.0 <= self.collinear_ratio < 1.0):
            raise ConfigError(f"ControllerConfig.collinear_ratio must be in [0, 1), got {self.collinear_ratio!r}")
        if not (isinstance(self.approach_tilt, (int, float)) and 0.0 <= self.approach_tilt <= 1.0):
            raise ConfigError(f"ControllerConfig.approach_tilt must be in [0, 1], got {self.approach_tilt!r}")
        up = self.up_dir_obj
        if not (
            isinstance(up, tuple) and len(up) == 3 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in up)
            and math.hypot(*up) > 0
        ):
            raise ConfigError(f"ControllerConfig.up_dir_obj must be a tuple of 3 finite numbers, not all 0, got {up!r}")
