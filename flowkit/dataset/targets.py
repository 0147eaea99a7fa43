"""Pure-numpy contact-flow targets (Eqs. 1-2) and per-episode quality figures.

Nothing here touches disk or LeRobot; the writer and :func:`flowkit.dataset.summary.summarize` call the
same functions so the figures in ``meta/flowkit/episode_*.json`` and those recomputed from the stored
arrays agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowkit.errors import InputError

# Max-over-queries contact above this marks the object as "in contact" when counting contact events.
CONTACT_EVENT_THRESHOLD = 0.5


def contact_flow_targets(
    queries_m: np.ndarray, coverage: np.ndarray, contact: np.ndarray, H: int
) -> tuple[np.ndarray, np.ndarray]:
    """Contact-flow training targets of every frame, Eqs. (1)-(2).

    ``queries_m``: (T, K, 3) float, smoothed query positions q_t, metres, object frame (NaN where not
    covered). ``coverage``: (T, K) bool, True where the smoothed track covers frame t. ``contact``:
    (T, K) float in [0, 1], filtered contact c_t (Eq. 4). ``H``: horizon, >= 1.

    Returns ``targets``: (T, K, H, 4) float32 with ``targets[t, k, h-1] = (q_{t+h} - q_t, c_{t+h})``
    and ``valid``: (T, K, H) bool, True iff query k is covered at t and at t+h and t+h < T. Invalid
    entries are exactly 0 (never NaN). Raises :class:`~flowkit.errors.InputError` when shapes disagree
    or a covered query is not finite.
    """
    queries_m = np.asarray(queries_m)
    coverage = np.asarray(coverage, dtype=bool)
    contact = np.asarray(contact)
    if queries_m.ndim != 3 or queries_m.shape[-1] != 3:
        raise InputError(f"queries_m must be (T, K, 3), got {queries_m.shape}")
    T, K, _ = queries_m.shape
    if coverage.shape != (T, K) or contact.shape != (T, K):
        raise InputError(
            f"coverage {coverage.shape} and contact {contact.shape} must both be (T, K) = {(T, K)}"
        )
    if int(H) != H or H < 1:
        raise InputError(f"horizon H must be an integer >= 1, got {H!r}")
    H = int(H)
    bad = coverage & ~np.isfinite(queries_m).all(axis=-1)
    if bad.any():
        t, k = np.argwhere(bad)[0]
        raise InputError(
            f"query {k} is marked covered at frame {t} but its position is not finite; "
            "set coverage False where queries_smooth_m is NaN"
        )
    targets = np.zeros((T, K, H, 4), dtype=np.float32)
    valid = np.zeros((T, K, H), dtype=bool)
    for h in range(1, min(H, T - 1) + 1):
        v = coverage[:-h] & coverage[h:]  # (T-h, K): covered at t and at t+h
        disp = np.where(v[..., None], queries_m[h:] - queries_m[:-h], 0.0)  # NaN only where not valid
        targets[: T - h, :, h - 1, :3] = disp
        targets[: T - h, :, h - 1, 3] = np.where(v, contact[h:], 0.0)
        valid[: T - h, :, h - 1] = v
    return targets, valid


@dataclass(frozen=True)
class EpisodeTargets:
    """Training inputs and targets of one episode built by :func:`episode_targets` (T frames, K queries).

    Attributes:
        queries_m: (T, K, 3) float32 query positions written to the dataset, metres, object frame: q_t
            where the smoothed track covers t, else the last covered position (held), 0 before the first.
        known: (T, K) bool, True where ``queries_m`` is a position of the query (covered at t or at an
            earlier frame); False for a query never seen so far (and for padded queries).
        targets: (T, K, H, 4) float32, ``(q_{t+h} - q_t, c_{t+h})`` (Eqs. 1-2): the displacement where
            ``flow_valid``, the contact where ``contact_valid``, exactly 0 elsewhere.
        flow_valid: (T, K, H) bool, the query is covered at t and at t+h, t+h < T.
        contact_valid: (T, K, H) bool, the query is ``known`` at t and t+h < T: contact c_{t+h} is defined
            while the query is hidden (Eq. 4 holds it), so it stays supervised when the track is not.
    """

    queries_m: np.ndarray
    known: np.ndarray
    targets: np.ndarray
    flow_valid: np.ndarray
    contact_valid: np.ndarray


def held_positions(queries_m: np.ndarray, coverage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each query's position at t, or its last covered one when not covered at t.

    ``queries_m``: (T, K, 3) metres (NaN where not covered); ``coverage``: (T, K) bool. Returns
    ``(held_m, known)``: (T, K, 3) float64 (0 where the query was not covered at t nor before) and
    (T, K) bool ``known``.
    """
    q = np.asarray(queries_m, dtype=np.float64)
    cov = np.asarray(coverage, dtype=bool) & np.isfinite(q).all(axis=-1)
    T, K = cov.shape
    # Row index of the last covered frame <= t (-1 before the first): a running maximum over time.
    last = np.maximum.accumulate(np.where(cov, np.arange(T)[:, None], -1), axis=0)
    known = last >= 0
    held = q[np.maximum(last, 0), np.arange(K)[None, :]]
    return np.where(known[..., None], held, 0.0), known


def episode_targets(
    queries_m: np.ndarray, coverage: np.ndarray, contact: np.ndarray, H: int
) -> EpisodeTargets:
    """Query inputs and contact-flow targets of one episode, contact kept while a query is hidden.

    Same inputs as :func:`contact_flow_targets`. The displacement of Eq. (1) needs the track at t and
    t+h; the contact c_{t+h} does not: Eq. (4) defines it at every frame (held while the query is
    occluded), so its target is valid wherever the query has a position at t (its last covered one
    when hidden, see :func:`held_positions`) and t+h lies inside the episode. Returns
    :class:`EpisodeTargets`.
    """
    targets, flow_valid = contact_flow_targets(queries_m, coverage, contact, H)
    held, known = held_positions(queries_m, np.asarray(coverage, dtype=bool))
    contact = np.asarray(contact, dtype=np.float64)
    T, K = known.shape
    H = int(H)
    contact_valid = np.zeros((T, K, H), dtype=bool)
    for h in range(1, min(H, T - 1) + 1):
        contact_valid[: T - h, :, h - 1] = known[: T - h]
        targets[: T - h, :, h - 1, 3] = np.where(known[: T - h], contact[h:], 0.0)
    return EpisodeTargets(
        queries_m=held.astype(np.float32), known=known, targets=targets, flow_valid=flow_valid,
        contact_valid=contact_valid,
    )


def rising_edges(signal: np.ndarray, threshold: float = CONTACT_EVENT_THRESHOLD) -> int:
    """Number of times ``signal`` (T,) goes from <= ``threshold`` to > ``threshold``; starting above
    the threshold counts as one rising edge (the signal is taken as 0 before frame 0)."""
    above = np.asarray(signal) > threshold
    if above.size == 0:
        return 0
    return int(above[0]) + int(np.count_nonzero(above[1:] & ~above[:-1]))


def episode_quality(visibility: np.ndarray, contact: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Quality figures of one episode, from the arrays as stored in the dataset.

    ``visibility``: (T, K) {0, 1}; ``contact``: (T, K) in [0, 1]; ``valid``: optional (T, K, H)
    target validity. Returns a JSON-able dict: ``queries_lost`` (fraction of queries with visibility 0
    at the last frame), ``mean_visibility``, ``contact_events`` (rising edges of the max-over-queries
    contact above 0.5), ``max_contact`` and, with ``valid``, ``valid_target_fraction``.
    """
    visibility = np.asarray(visibility, dtype=np.float64)
    contact = np.asarray(contact, dtype=np.float64)
    T = visibility.shape[0]
    out = {
        "frames": int(T),
        "queries_lost": float(np.mean(visibility[-1] == 0)) if T else 0.0,
        "mean_visibility": float(visibility.mean()) if visibility.size else 0.0,
        "contact_events": rising_edges(contact.max(axis=1)) if contact.size else 0,
        "max_contact": float(contact.max()) if contact.size else 0.0,
    }
    if valid is not None:
        out["valid_target_fraction"] = float(np.mean(valid)) if np.size(valid) else 0.0
    return out
