"""The report's statistics against values computed by hand for a small table, and its layout."""

from pathlib import Path

import numpy as np
import pytest

from flowkit.deploy.run import summarize
from flowkit.eval.config import EvalSuiteConfig
from flowkit.eval.report import write_report
from flowkit.eval.run import EvalResult, SuccessCell, grasp_summary, picked_up, scored_trials


def _states():
    """Five decision states on two tasks; SurgFlow against Random and Max Flow."""
    sf = [1.0, 2.0, 3.0, 2.0, 4.0]
    rnd = [4.0, 6.0, 8.0, 3.0, 10.0]  # d = 3, 4, 5, 1, 6: all positive, distinct
    mf = [1.5, 1.0, 5.0, 2.25, 7.0]  # d = 0.5, -1, 2, 0.25, 3
    tasks = ["single_reveal"] * 3 + ["needle_pickup"] * 2
    return [{"task": t, "seed": i, "arm": "psm1", "frame": 5, "errors_mm": {"surgflow": a, "random": b, "max_flow": c}}
            for i, (t, a, b, c) in enumerate(zip(tasks, sf, rnd, mf))]


def test_grasp_statistics_match_hand_computed_values():
    s = grasp_summary(["surgflow", "random", "max_flow"], _states(), seed=0)
    med = s["median_iqr_mm"]
    assert med["surgflow"]["single_reveal"] == pytest.approx([2.0, 1.5, 2.5])
    assert med["random"]["single_reveal"] == pytest.approx([6.0, 5.0, 7.0])
    assert med["surgflow"]["all"] == pytest.approx([2.0, 2.0, 3.0])
    assert med["random"]["all"] == pytest.approx([6.0, 4.0, 8.0])
    comp = s["comparisons"]["all"]
    assert comp["random"]["delta_median_mm"] == pytest.approx(4.0)
    # Exact one-sided Wilcoxon, n = 5: all five differences positive -> p = 1/32; Max Flow's W+ = 1+2+4+5 = 12,
    # P(W+ >= 12) = 5/32 (the complements with rank sum <= 3: {}, {1}, {2}, {3}, {1,2}).
    assert comp["random"]["p"] == pytest.approx(1 / 32)
    assert comp["max_flow"]["p"] == pytest.approx(5 / 32)
    # Holm over the two baselines: 2 x 1/32 = 1/16, then max(1/16, 5/32) = 5/32
    assert comp["random"]["p_holm"] == pytest.approx(1 / 16)
    assert comp["max_flow"]["p_holm"] == pytest.approx(5 / 32)
    assert 1.0 <= comp["random"]["ci_low_mm"] <= 4.0 <= comp["random"]["ci_high_mm"] <= 6.0
    assert grasp_summary(["random"], _states(), seed=0) is None  # nothing to pair without SurgFlow


def _rec(seed, success, grasped=True):
    ev = [{"t_s": 1.0, "arm": "psm1", "kind": "grasped", "detail": ""}] if grasped else []
    return {"seed": seed, "success": success, "reason": "" if success else "timeout", "events": ev}


def test_handover_is_scored_on_trials_with_a_pickup():
    recs = [_rec(0, True), _rec(1, False), _rec(2, True), _rec(3, False, grasped=False), _rec(4, False, grasped=False)]
    assert [picked_up(r) for r in recs] == [True, True, True, False, False]
    scored, on = scored_trials("needle_handover", recs)
    assert len(scored) == 3 and on == "trials with a successful pickup"
    assert len(scored_trials("needle_pickup", recs)[0]) == 5


def test_report_lays_out_tables_i_and_ii_with_wilson_intervals_and_disagreements(tmp_path):
    cfg = EvalSuiteConfig(out=tmp_path, tasks=("single_reveal", "needle_pickup", "needle_handover"),
                          methods=("surgflow", "random", "max_flow"), trials=10, decision_seeds=3)
    eight = [_rec(i, i < 8) for i in range(10)]
    hand = [_rec(0, True), _rec(1, False), _rec(2, True), _rec(3, False, grasped=False)]
    cells = [SuccessCell("surgflow", "single_reveal", "default", "run", records=eight, summary=summarize(eight)),
             SuccessCell("surgflow", "needle_pickup", "default", "run", records=eight, summary=summarize(eight)),
             SuccessCell("surgflow", "needle_handover", "default", "run", records=hand,
                         summary=summarize(scored_trials("needle_handover", hand)[0]),
                         scored_on="trials with a successful pickup")]
    states = _states()
    result = EvalResult(config=cfg, methods=["surgflow", "random", "max_flow"], not_run={"object_flow": "not run: x"},
                        cells=cells, grasp_methods=["surgflow", "random", "max_flow"], grasp_states=states,
                        grasp_summary=grasp_summary(["surgflow", "random", "max_flow"], states, seed=0),
                        grasp_notes=[], training=[])
    text = Path(write_report(result, tmp_path)).read_text()
    assert "## Table I. Task success" in text and "## Table II. Grasp point accuracy on 5 decision states" in text
    assert "| Method | Single Reveal | Needle Pickup | Needle Handover |" in text
    # Wilson 95 % of 8/10, by hand: centre 0.7167, half-width 0.2266 -> 49-94 %
    assert "| SurgFlow | 8/10 (49–94 %) | 8/10 (49–94 %) | 2/3 (21–94 %; 3 of 4 trials picked up) |" in text
    assert "not implemented" not in text and "| DP3 |" not in text  # every row registered; DP3 not run here
    # needle_pickup's Random errors 3 and 10: median 6.5, IQR 4.75-8.25; Δ 4.0 over all; p_Holm 1/16
    assert "| Random | 6.0 [5.0–7.0] | 6.5 [4.8–8.2] | 6.0 [4.0–8.0] | 4.0 [" in text and "| 0.062 |" in text
    assert "| SurgFlow | 2.0 [1.5–2.5] |" in text and text.index("| Random |") < text.index("| SurgFlow | 2.0")
    # the paper's SurgFlow single_reveal 10/10 lies outside 49-94 %: the report says so
    assert "Table I, SurgFlow, single_reveal: measured 8/10 = 80 % (Wilson 49-94 %), paper 10/10 = 100 %: DISAGREES" in text
    assert "Table I, SurgFlow, needle_pickup: measured 8/10 = 80 % (Wilson 49-94 %), paper 9/10 = 90 %: agrees" in text
    assert "SurgFlow vs Random" in text and "DISAGREES (not significant at 0.01)" in text
    assert (tmp_path / "success.png").stat().st_size > 1000 and (tmp_path / "grasp_errors.png").stat().st_size > 1000
    assert "![task success](success.png)" in text and "statistics are indicative only" in text


def test_lapsurgie_report_has_the_transfer_table(tmp_path):
    cfg = EvalSuiteConfig(out=tmp_path, robot="lapsurgie", methods=("surgflow",), trials=10, decision_seeds=0)
    recs = [_rec(i, i < 7) for i in range(10)]
    cells = [SuccessCell("surgflow", t, v, "run", records=recs, summary=summarize(recs))
             for t in cfg.task_list for v in cfg.viewpoint_list]
    result = EvalResult(config=cfg, methods=["surgflow"], not_run={}, cells=cells, grasp_methods=[], grasp_states=[],
                        grasp_summary=None, grasp_notes=[], training=[])
    text = Path(write_report(result, tmp_path)).read_text()
    assert "## Table III. Task success on LapSurgie" in text and "Table I." not in text
    assert "| Task | SurgFlow, similar view | SurgFlow, extreme view |" in text  # DP3 registered, not run here
    assert "| Bimanual Reveal | 7/10 (40–89 %) | 7/10 (40–89 %) |" in text
    assert "Table III, SurgFlow similar view, bimanual_reveal" in text and np.isfinite(cells[0].summary.rate)
