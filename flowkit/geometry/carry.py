"""Lost queries carried by the closed jaw that holds them (a grasp moves what it holds).

A thin object lifted by a tool is where the image trackers fail: a needle 1-4 px wide leaves its tracks on the
tissue behind it, and in 6 of 20 simulated needle_pickup recordings every query is lost at the lift
(docs/extraction.md, "lift3d"). What a grasp implies is simple: the part of the object in a closed jaw moves with
the jaw. :class:`JawCarry` applies it causally, frame by frame, in the canonical object frame:

- A query that is not visible at frame t is *attached* to tool a when tool a is closed at t and the query's last
  known position lies within ``radius_m`` of that jaw's midpoint now (a query hidden by the approaching jaw is
  grasped when the jaw closes on it). The nearest such tool wins.
- An attached query moves with the jaw midpoint from where it was at the attachment: ``q_t = q_a + (p^jaw_t -
  p^jaw_a)`` (translation only: the jaw's own rotation is not observed well enough from three keypoints; the
  scripted carries are translations), with ``p^jaw_a`` the jaw at the attachment, or at the frame before when the
  query was seen there under the closed jaw (it then moves with that frame's step). It never jumps to the jaw.
- It stays attached while that jaw is closed and the query is not visible; seen again, or the jaw open, it is
  released (an opened jaw leaves the query where it was last carried).
- A veto keeps a closure misread on the approach (a jaw that reads closed while it descends beside a static
  object) from dragging queries: in a frame where the jaw moves at least ``min_jaw_step_m`` while at least
  ``min_visible_veto`` queries visible at both frames move on average less than ``follow_ratio`` of it, an attached
  query is not carried; it stays where it is and is re-anchored to the jaw there. A static, visible object says the
  jaw is not carrying it.

With ``trust_jaw`` (the jaw state is the robot's own: kinematics and the jaw command, as a deploy loop has it) the
closure is not misread, so there is no veto; instead a *visible* query inside a closed jaw's radius that stays
behind the jaw is taken for a track left on the background: once the jaw has moved ``min_jaw_move_m`` since the
query was attached and the query less than ``follow_ratio`` of that, it is carried (and reported not visible) like
a lost one. A rigid needle lifted out of its tracks is the case (docs/benchmarks.md, session 11).

The offline ``splines`` stage (``carry_radius_mm``) runs it over the episode before smoothing; the online driver
(:mod:`flowkit.etl.online`) runs the same class frame by frame. Pure numpy; no I/O.
"""

from __future__ import annotations

import numpy as np

from flowkit.errors import ConfigError, InputError


class JawCarry:
    """Causal jaw carry of lost queries (module docstring). Call :meth:`step` once per frame, in order."""

    def __init__(self, num_queries: int, num_tools: int, *, radius_m: float, min_visible_veto: int = 3,
                 follow_ratio: float = 0.5, min_jaw_step_m: float = 5e-4, trust_jaw: bool = False,
                 min_jaw_move_m: float = 0.003):
        if not radius_m > 0:
            raise ConfigError(f"JawCarry radius_m must be > 0 metres, got {radius_m!r}")
        if not 0.0 < follow_ratio <= 1.0:
            raise ConfigError(f"JawCarry follow_ratio must be in (0, 1], got {follow_ratio!r}")
        if min_visible_veto < 1:
            raise ConfigError(f"JawCarry min_visible_veto must be >= 1, got {min_visible_veto!r}")
        K, n = int(num_queries), int(num_tools)
        self.radius_m, self.min_visible_veto = float(radius_m), int(min_visible_veto)
        self.follow_ratio, self.min_jaw_step_m = float(follow_ratio), float(min_jaw_step_m)
        self.trust_jaw, self.min_jaw_move_m = bool(trust_jaw), float(min_jaw_move_m)
        self._n = n
        self._last_q = np.full((K, 3), np.nan)  # last seen (or last carried) position
        self._attached = np.full(K, -1)
        self._offset = np.zeros((K, 3))
        self._prev_q = np.full((K, 3), np.nan)
        self._prev_vis = np.zeros(K, dtype=bool)  # visible at the previous frame
        self._prev_jaw = np.full((n, 3), np.nan)
        self._prev_closed = np.zeros(n, dtype=bool)
        self._vis_tool = np.full(K, -1)  # trust_jaw: the closed tool a visible query sits in (-1: none)
        self._vis_q0 = np.full((K, 3), np.nan)  # ... its observed position when it entered it
        self._vis_jaw0 = np.full((K, 3), np.nan)  # ... and that jaw's midpoint then

    def step(self, queries_m: np.ndarray, visible: np.ndarray, jaw_m: np.ndarray, closed: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """One frame: ``queries_m`` (K, 3) (any value where not visible), ``visible`` (K,) bool, ``jaw_m`` (n, 3)
        jaw midpoints (NaN: not seen), ``closed`` (n,) bool. Returns ``(positions (K, 3), carried (K,) bool)``:
        the input positions where visible, the carried ones where ``carried``, NaN elsewhere."""
        q = np.asarray(queries_m, dtype=np.float64)
        vis = np.asarray(visible, dtype=bool) & np.isfinite(q).all(axis=-1)
        jaw = np.asarray(jaw_m, dtype=np.float64).reshape(-1, 3)
        K, n = self._last_q.shape[0], self._n
        closed = np.asarray(closed, dtype=bool).reshape(-1)
        if q.shape != (K, 3) or vis.shape != (K,) or jaw.shape != (n, 3) or closed.shape != (n,):
            raise InputError(f"JawCarry.step: expected queries (K={K}, 3), visible (K,), jaw (n={n}, 3), closed (n,); "
                             f"got {q.shape}, {vis.shape}, {jaw.shape}, {closed.shape}")
        closed = closed & np.isfinite(jaw).all(axis=-1)

        if self.trust_jaw:  # a track left behind by its closed jaw (now or before) is carried, not believed
            self._left_behind(q, vis, jaw, closed)
            stuck = vis & (self._attached >= 0)
            stuck &= closed[np.maximum(self._attached, 0)] if n else False
            vis = vis & ~stuck
        out = np.full((K, 3), np.nan)
        carried = np.zeros(K, dtype=bool)
        out[vis] = q[vis]
        self._last_q[vis] = q[vis]
        self._attached[vis] = -1

        for k in np.flatnonzero(~vis):
            a = self._attached[k]
            if a >= 0 and not closed[a]:
                self._attached[k] = a = -1  # the jaw opened: the query stays where it was last carried
            if a < 0 and np.isfinite(self._last_q[k]).all():
                a = self._attach(k, jaw, closed)
            if a < 0:
                continue
            if not self.trust_jaw and self._vetoed(a, jaw, q, vis):
                self._offset[k] = self._last_q[k] - jaw[a]  # re-anchored where it is: it stays, for now
                continue
            out[k] = jaw[a] + self._offset[k]
            carried[k] = True
            self._last_q[k] = out[k]
        self._prev_q, self._prev_vis = np.where(vis[:, None], q, np.nan), vis.copy()
        self._prev_jaw, self._prev_closed = jaw.copy(), closed.copy()
        return out, carried

    def _attach(self, k: int, jaw: np.ndarray, closed: np.ndarray) -> int:
        """The closed tool query ``k`` attaches to now (-1: none): the nearest within ``radius_m``. Its reference
        is the jaw at the previous frame when the query was seen there and the jaw was closed then too (it moves
        with this frame's step), else the jaw now (it stays where it is at this frame: no jump)."""
        d = np.linalg.norm(jaw - self._last_q[k], axis=-1)
        d = np.where(closed, d, np.inf)
        a = int(np.argmin(d)) if d.size else -1
        if a < 0 or not d[a] <= self.radius_m:
            return -1
        ref = self._prev_jaw[a] if self._prev_vis[k] and self._prev_closed[a] else jaw[a]
        self._attached[k] = a
        self._offset[k] = self._last_q[k] - (ref if np.isfinite(ref).all() else jaw[a])
        return a

    def _left_behind(self, q: np.ndarray, vis: np.ndarray, jaw: np.ndarray, closed: np.ndarray) -> None:
        """trust_jaw: a visible query found, this frame, to stay behind the closed jaw it sits in (module docstring) is
        attached to that jaw, from where it entered it."""
        for k in np.flatnonzero(vis):
            a = self._vis_tool[k]
            if a >= 0 and not closed[a]:
                self._vis_tool[k] = a = -1
            if a < 0 and self._attached[k] < 0:
                d = np.where(closed, np.linalg.norm(jaw - q[k], axis=-1), np.inf)
                b = int(np.argmin(d)) if d.size else -1
                if b >= 0 and d[b] <= self.radius_m:
                    self._vis_tool[k], self._vis_q0[k], self._vis_jaw0[k] = b, q[k], jaw[b]
                continue
            if a < 0:
                continue
            jaw_moved = float(np.linalg.norm(jaw[a] - self._vis_jaw0[k]))
            q_moved = float(np.linalg.norm(q[k] - self._vis_q0[k]))
            if jaw_moved >= self.min_jaw_move_m and q_moved < self.follow_ratio * jaw_moved:
                self._attached[k] = a  # a track on the background: carry it from where it entered the jaw
                self._offset[k] = self._vis_q0[k] - self._vis_jaw0[k]
                self._last_q[k] = self._vis_q0[k]
                self._vis_tool[k] = -1

    def _vetoed(self, a: int, jaw: np.ndarray, q: np.ndarray, vis: np.ndarray) -> bool:
        """The veto: this frame, the jaw moved at least ``min_jaw_step_m`` while at least ``min_visible_veto``
        queries visible now and at the previous frame moved (on average) less than ``follow_ratio`` of it."""
        both = vis & self._prev_vis
        if int(both.sum()) < self.min_visible_veto or not np.isfinite(self._prev_jaw[a]).all():
            return False
        jaw_step = float(np.linalg.norm(jaw[a] - self._prev_jaw[a]))
        if jaw_step < self.min_jaw_step_m:
            return False
        obj_step = float(np.linalg.norm(q[both].mean(axis=0) - self._prev_q[both].mean(axis=0)))
        return obj_step < self.follow_ratio * jaw_step


def carry_with_jaws(queries_m: np.ndarray, visible: np.ndarray, jaw_m: np.ndarray, closed: np.ndarray, *,
                    radius_m: float, min_visible_veto: int = 3, follow_ratio: float = 0.5,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:class:`JawCarry` over a whole episode: ``queries_m`` (T, K, 3), ``visible`` (T, K), ``jaw_m`` (T, n, 3),
    ``closed`` (T, n). Returns ``(positions (T, K, 3) float64, carried (T, K) bool)``."""
    q = np.asarray(queries_m, dtype=np.float64)
    T, K = q.shape[:2]
    jaw = np.asarray(jaw_m, dtype=np.float64).reshape(T, -1, 3)
    carry = JawCarry(K, jaw.shape[1], radius_m=radius_m, min_visible_veto=min_visible_veto, follow_ratio=follow_ratio)
    out = np.full((T, K, 3), np.nan)
    carried = np.zeros((T, K), dtype=bool)
    for t in range(T):
        out[t], carried[t] = carry.step(q[t], np.asarray(visible[t], bool), jaw[t], np.asarray(closed[t], bool))
    return out, carried
