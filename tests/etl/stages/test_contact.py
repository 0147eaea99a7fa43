"""Eq. (3) evidence and Eq. (4) filter on hand-computed sequences, and the bimanual combination."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.etl.stages.contact import (
    ContactFiltered,
    ContactFilteredConfig,
    contact_evidence,
    contact_filter,
)

from .synth import make_ctx

MM = 1e-3


def test_evidence_plateau_and_decay():
    jaw = np.zeros((1, 3))
    q = np.array([[[1.0, 0, 0], [0, 3.0, 0], [0, 0, 5.0], [7.0, 0, 0], [np.nan, 0, 0]]]) * MM
    e = contact_evidence(q, jaw, d_prox_m=3 * MM, lambda_m=2 * MM)
    # inside and on the plateau: 1; 5 mm: exp(-(5-3)/2) = exp(-1); 7 mm: exp(-2); unknown: NaN
    np.testing.assert_allclose(e[0, :4], [1.0, 1.0, 0.36787944117144233, 0.1353352832366127], rtol=1e-12)
    assert np.isnan(e[0, 4])


def test_filter_closed_visible_occluded_open_by_hand():
    # alpha = gamma = 0.5; query 0 has evidence 1 and is occluded at t = 3; query 1 has evidence exp(-1)
    g = np.array([0, 1, 1, 1, 1, 0, 0], bool)
    e = np.tile([1.0, np.exp(-1.0)], (7, 1))
    v = np.ones((7, 2), bool)
    v[3, 0] = False
    c = contact_filter(e, g, v, alpha=0.5, gamma=0.5)
    # query 0: 0 -> .5 -> .75 -> hold .75 -> .875 -> open: .4375 -> .21875
    np.testing.assert_allclose(c[:, 0], [0.0, 0.5, 0.75, 0.75, 0.875, 0.4375, 0.21875], rtol=1e-12)
    # query 1: c_t = c/2 + e/2 with e = 0.36787944; then halved twice
    np.testing.assert_allclose(
        c[:, 1], [0.0, 0.18393972, 0.27590958, 0.32189451, 0.34488698, 0.17244349, 0.08622174], rtol=1e-6
    )


def test_filter_nan_evidence_holds_like_occlusion():
    e = np.array([[np.nan], [1.0], [np.nan], [1.0]])
    c = contact_filter(e, np.ones(4, bool), np.ones((4, 1), bool), alpha=1.0, gamma=0.5)
    np.testing.assert_allclose(c[:, 0], [0.0, 1.0, 1.0, 1.0])


def _stage_inputs():
    # Two queries at the object-frame origin and 10 mm along x; tool 0 closes on query 0 from t = 1 to 3,
    # tool 1 hovers open at query 1 throughout and closes on it at t = 4.
    T = 6
    q = np.zeros((T, 2, 3))
    q[:, 1, 0] = 10 * MM
    mid = np.zeros((T, 2, 3))
    mid[:, 1, 0] = 10 * MM
    closed = np.zeros((T, 2), bool)
    closed[1:4, 0] = True
    closed[4:, 1] = True
    vis = np.ones((T, 2), bool)
    return {
        "lift3d": {"queries_obj_m": q.astype(np.float32), "visibility": vis},
        "splines": {"queries_smooth_m": q.astype(np.float32), "coverage": vis},
        "tools": {"jaw_midpoint_obj_m": mid.astype(np.float32), "jaw_closed": closed},
    }


def test_stage_bimanual_per_tool_filter_then_max():
    cfg = ContactFilteredConfig(d_prox_mm=3.0, lambda_mm=2.0, alpha=0.5, gamma=0.5)
    arrays, out = ContactFiltered(cfg).process(make_ctx(6), _stage_inputs())
    c = arrays["contact"]
    assert c.dtype == np.float32 and c.shape == (6, 2)
    # query 0 under tool 0: .5, .75, .875 then tool 0 opens: .4375, .21875 (tool 1 gives it exp(-3.5) ~ 0)
    np.testing.assert_allclose(c[:, 0], [0, 0.5, 0.75, 0.875, 0.4375, 0.21875], atol=2e-3)
    # query 1: tool 0's evidence exp(-(10-3)/2) = 0.0302 while it is closed, then tool 1 closes at t = 4
    e_far = np.exp(-3.5)
    c1_tool0 = [0, e_far / 2, 3 * e_far / 4, 7 * e_far / 8, 7 * e_far / 16, 7 * e_far / 32]
    c1_tool1 = [0, 0, 0, 0, 0.5, 0.75]
    np.testing.assert_allclose(c[:, 1], np.maximum(c1_tool0, c1_tool1), rtol=1e-5)
    # evidence: max over tools -> 1 for both queries (each has a jaw on it)
    np.testing.assert_allclose(arrays["evidence"], 1.0)
    assert out.warnings == []


def test_config_validation_names_field():
    with pytest.raises(ConfigError, match="gamma"):
        ContactFilteredConfig(gamma=1.0)
    with pytest.raises(ConfigError, match="lambda_mm"):
        ContactFilteredConfig(lambda_mm=0.0)
    with pytest.raises(ConfigError, match="alpha.*1.5"):
        ContactFilteredConfig.from_dict({"alpha": 1.5})


def test_occluded_by_jaw_variant_by_hand():
    """Eq. (4) holds an occluded query; ``occluded_by_jaw`` updates it while it is within d_prox of p^jaw.

    alpha = gamma = 0.5, jaw closed from t = 1 to 4 at the origin. Query 0 (at the origin, inside d_prox)
    and query 1 (at 4 mm, beyond d_prox = 3 mm: evidence exp(-0.5)) are both visible at t = 1 and hidden
    by the jaw from t = 2 on, still covered by the spline."""
    T = 6
    q = np.zeros((T, 2, 3))
    q[:, 1, 0] = 4 * MM
    closed = np.zeros((T, 1), bool)
    closed[1:5, 0] = True
    vis = np.zeros((T, 2), bool)
    vis[:2] = True
    inputs = {
        "lift3d": {"queries_obj_m": q.astype(np.float32), "visibility": vis},
        "splines": {"queries_smooth_m": q.astype(np.float32), "coverage": np.ones((T, 2), bool)},
        "tools": {"jaw_midpoint_obj_m": np.zeros((T, 1, 3), np.float32), "jaw_closed": closed},
    }
    base = {"d_prox_mm": 3.0, "lambda_mm": 2.0, "alpha": 0.5, "gamma": 0.5}
    paper = ContactFiltered(ContactFilteredConfig(**base)).process(make_ctx(T), inputs)[0]["contact"]
    variant = ContactFiltered(ContactFilteredConfig(**base, occluded_by_jaw=True)).process(make_ctx(T), inputs)[0]["contact"]
    e1 = np.exp(-0.5)
    # Eq. (4): one update at t = 1, held while hidden and closed, halved once the jaw opens at t = 5
    np.testing.assert_allclose(paper[:, 0], [0, 0.5, 0.5, 0.5, 0.5, 0.25], rtol=1e-6)
    np.testing.assert_allclose(paper[:, 1], [0, e1 / 2, e1 / 2, e1 / 2, e1 / 2, e1 / 4], rtol=1e-6)
    # variant: query 0 keeps rising while hidden (.75, .875, .9375); query 1 is beyond d_prox: held as Eq. (4)
    np.testing.assert_allclose(variant[:, 0], [0, 0.5, 0.75, 0.875, 0.9375, 0.46875], rtol=1e-6)
    np.testing.assert_allclose(variant[:, 1], paper[:, 1], rtol=1e-6)
    # The spline stops covering query 0 at t = 3 (position unknown): its last known position still counts.
    q[3:, 0] = np.nan
    cov = np.ones((T, 2), bool)
    cov[3:, 0] = False
    inputs["splines"] = {"queries_smooth_m": q.astype(np.float32), "coverage": cov}
    gap = ContactFiltered(ContactFilteredConfig(**base, occluded_by_jaw=True)).process(make_ctx(T), inputs)[0]
    np.testing.assert_allclose(gap["contact"][:, 0], variant[:, 0], rtol=1e-6)
    assert np.isnan(gap["evidence"][3:, 0]).all()  # the evidence output stays Eq. (3) on known positions
    paper_gap = ContactFiltered(ContactFilteredConfig(**base)).process(make_ctx(T), inputs)[0]["contact"]
    np.testing.assert_allclose(paper_gap[:, 0], paper[:, 0], rtol=1e-6)


def test_a_tool_whose_mask_left_its_jaw_hands_contact_nothing():
    """Issue 13 §4: where tool 0's mask is not at its tracked jaw keypoints (t = 2, 3: it went to a vessel
    loop), it counts as open in Eq. 4 (decay with gamma); closed_needs_mask=False gives the bare filter."""
    inputs = _stage_inputs()
    T, H, W = 6, 40, 60
    kp = np.zeros((T, 2, 3, 2))
    kp[:, 0] = [[10, 20], [12, 20], [11, 10]]
    kp[:, 1] = [[40, 20], [42, 20], [41, 10]]
    tool_mask = np.zeros((T, H, W), np.uint8)
    tool_mask[:, 8:24, 8:15] |= 1  # tool 0 on its jaw ...
    tool_mask[2:4, 8:24, 8:15] &= ~np.uint8(1)
    tool_mask[2:4, 30:38, 50:58] |= 1  # ... except at t = 2, 3: far from it
    tool_mask[:, 8:24, 38:45] |= 2  # tool 1 always on its jaw
    inputs = {**inputs, "masks": {"tool_mask": tool_mask}, "tracks2d": {"tool_kp_uv": kp}}
    cfg = ContactFilteredConfig(d_prox_mm=3.0, lambda_mm=2.0, alpha=0.5, gamma=0.5)
    bare = ContactFiltered(cfg.replace(closed_needs_mask=False)).process(make_ctx(T), inputs)[0]["contact"]
    np.testing.assert_allclose(bare[:, 0], [0, 0.5, 0.75, 0.875, 0.4375, 0.21875], atol=2e-3)
    arrays, out = ContactFiltered(cfg).process(make_ctx(T), inputs)
    # tool 0 closed at t = 1 only where its mask is: .5, then decays .25, .125, .0625, .03125
    np.testing.assert_allclose(arrays["contact"][:, 0], [0, 0.5, 0.25, 0.125, 0.0625, 0.03125], atol=2e-3)
    np.testing.assert_allclose(arrays["contact"][4:, 1], [0.5, 0.75], atol=1e-6)  # tool 1's grasp unchanged
    assert out.meta["closed_frames_without_mask"] == 2
    # without the masks/tracks2d stages in the pipeline the gate cannot apply: the bare filter
    plain = ContactFiltered(cfg).process(make_ctx(T), _stage_inputs())[0]["contact"]
    np.testing.assert_allclose(plain, bare, atol=1e-6)
