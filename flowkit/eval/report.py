"""``OUT/report.md`` of an :class:`~flowkit.eval.run.EvalResult`: the paper's Tables I-III, figures, and where the
measured figures disagree with the paper's.

Agreement rule (written into the report): a success cell disagrees when the paper's rate lies outside the measured
Wilson 95 % interval; a grasp-error cell disagrees when the paper's median lies outside the measured IQR; a
comparison disagrees when the paper found SurgFlow significantly better (p_Holm < 0.01) and the measurement does
not.
"""

from __future__ import annotations

import math
from pathlib import Path

from flowkit.errors import ConfigError
from flowkit.eval.figures import (
    GRASP_PNG,
    STRIP_PNG,
    SUCCESS_PNG,
    grasp_figure,
    grasp_strip_figure,
    strip_states,
    success_figure,
)
from flowkit.eval.methods import PLANNED_METHODS, get_method

REPORT_FILE = "report.md"
TASK_LABELS = {"single_reveal": "Single Reveal", "bimanual_reveal": "Bimanual Reveal",
               "needle_pickup": "Needle Pickup", "needle_handover": "Needle Handover"}
PLANNED_LABELS = {"dp3": "DP3", "tool_flow": "Tool Flow", "surgflow_idm": "SurgFlow+IDM"}

#: Table I of the paper (dVRK): method -> task -> (successes, trials); None: '---'.
PAPER_TABLE_I: dict[str, dict[str, tuple[int, int] | None]] = {
    "dp3": {"single_reveal": (9, 10), "bimanual_reveal": (8, 10), "needle_pickup": (8, 10), "needle_handover": (4, 8)},
    "object_flow": {"single_reveal": (9, 10), "bimanual_reveal": (4, 10), "needle_pickup": (6, 10),
                    "needle_handover": None},
    "tool_flow": {"single_reveal": (9, 10), "bimanual_reveal": (7, 10), "needle_pickup": (8, 10),
                  "needle_handover": (0, 8)},
    "surgflow_idm": {"single_reveal": (10, 10), "bimanual_reveal": (10, 10), "needle_pickup": (9, 10),
                     "needle_handover": (4, 9)},
    "surgflow": {"single_reveal": (10, 10), "bimanual_reveal": (10, 10), "needle_pickup": (9, 10),
                 "needle_handover": (8, 9)},
}
#: Table I's row order (the oracle, flowkit's ladder top, comes after SurgFlow).
TABLE_I_ROWS = ("dp3", "object_flow", "tool_flow", "surgflow_idm", "surgflow", "surgflow_no_aug", "oracle")
#: Table II of the paper: method -> task (and ``all``) -> (median, q25, q75) mm.
PAPER_TABLE_II: dict[str, dict[str, tuple[float, float, float]]] = {
    "random": {"single_reveal": (34.3, 31.1, 41.8), "bimanual_reveal": (16.6, 14.7, 22.4),
               "needle_pickup": (15.3, 10.7, 22.2), "needle_handover": (5.1, 3.8, 9.7), "all": (15.9, 9.7, 24.3)},
    "max_flow": {"single_reveal": (6.7, 4.2, 10.4), "bimanual_reveal": (10.9, 9.5, 14.5),
                 "needle_pickup": (18.3, 17.4, 19.2), "needle_handover": (4.6, 1.7, 6.2), "all": (10.4, 5.1, 16.5)},
    "tool_flow": {"single_reveal": (6.8, 4.8, 13.0), "bimanual_reveal": (5.7, 5.2, 6.8),
                  "needle_pickup": (2.4, 1.7, 3.2), "needle_handover": (2.2, 1.3, 3.1), "all": (4.6, 2.4, 6.1)},
    "surgflow": {"single_reveal": (6.7, 6.6, 7.5), "bimanual_reveal": (3.7, 2.8, 3.8),
                 "needle_pickup": (1.3, 0.9, 1.6), "needle_handover": (2.6, 0.7, 3.3), "all": (3.3, 1.4, 4.5)},
}
#: Table II's comparisons: baseline -> (delta median, ci low, ci high, p_Holm).
PAPER_TABLE_II_COMPARISONS = {"random": (13.4, 8.9, 18.7, 3.6e-12), "max_flow": (5.9, 3.1, 8.6, 3.5e-7),
                              "tool_flow": (1.3, 0.5, 1.8, 0.007)}
#: Table III of the paper (LapSurgie, 10 trials): (method, viewpoint) -> task -> (successes, trials).
PAPER_TABLE_III: dict[tuple[str, str], dict[str, tuple[int, int]]] = {
    ("surgflow", "similar"): {"bimanual_reveal": (7, 10), "single_reveal": (10, 10)},
    ("surgflow", "extreme"): {"bimanual_reveal": (5, 10), "single_reveal": (9, 10)},
    ("surgflow_no_aug", "extreme"): {"bimanual_reveal": (1, 10), "single_reveal": (3, 10)},
    ("dp3", "similar"): {"bimanual_reveal": (0, 10), "single_reveal": (0, 10)},
}


def _label(name: str) -> str:
    try:
        return get_method(name).label
    except ConfigError:  # a planned method is not registered
        return PLANNED_LABELS.get(name, name)


def _cell_text(c) -> str:
    if c is None:
        return ""
    if c.status == "inapplicable":
        return "---"
    if c.status == "not run":
        return "not run"
    s = c.summary
    of = "" if c.scored_on == "all trials" else f"; {s.trials if s else 0} of {len(c.records)} trials picked up"
    if s is None or s.trials == 0:
        return f"0 scored{of}"
    return f"{s.successes}/{s.trials} ({100 * s.ci_low:.0f}–{100 * s.ci_high:.0f} %{of})"


def _fmt(x: float, nd: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _p(x: float) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.2g}" if x >= 1e-3 else f"{x:.1e}"


def _success_disagreement(c, paper: tuple[int, int] | None, what: str) -> str | None:
    if c is None or c.status != "run" or c.summary is None or c.summary.trials == 0 or paper is None:
        return None
    k, n = paper
    rate = k / n
    s = c.summary
    verdict = "agrees" if s.ci_low - 1e-9 <= rate <= s.ci_high + 1e-9 else "DISAGREES"
    return (f"{what}: measured {s.successes}/{s.trials} = {100 * s.rate:.0f} % (Wilson {100 * s.ci_low:.0f}-"
            f"{100 * s.ci_high:.0f} %), paper {k}/{n} = {100 * rate:.0f} %: {verdict}")


def table_i(result, viewpoint: str, notes: list[str]) -> list[str]:
    """Markdown of Table I (task success, methods x tasks) for one viewpoint."""
    tasks = result.config.task_list
    lines = ["| Method | " + " | ".join(TASK_LABELS.get(t, t) for t in tasks) + " |",
             "|---|" + "---|" * len(tasks)]
    names = [m for m in TABLE_I_ROWS if m in PLANNED_METHODS or any(c.method == m for c in result.cells)]
    names += [m for m in dict.fromkeys(c.method for c in result.cells) if m not in names]
    for m in names:
        if m in PLANNED_METHODS:
            lines.append(f"| {_label(m)} | " + " | ".join("not implemented" for _ in tasks) + " |")
            continue
        row = []
        for t in tasks:
            c = result.cell(m, t, viewpoint)
            row.append(_cell_text(c))
            d = _success_disagreement(c, PAPER_TABLE_I.get(m, {}).get(t), f"Table I, {_label(m)}, {t}")
            if d:
                notes.append(d)
        lines.append(f"| {_label(m)} | " + " | ".join(row) + " |")
    return lines


def table_ii(result, notes: list[str]) -> list[str]:
    """Markdown of Table II (grasp-point error median [IQR] per task and all, SurgFlow's paired comparisons)."""
    summ = result.grasp_summary
    tasks = [t for t in result.config.task_list if any(s["task"] == t for s in result.grasp_states)]
    cols = tasks + ["all"]
    lines = ["| Method | " + " | ".join(TASK_LABELS.get(t, "All" if t == "all" else t) for t in cols)
             + " | Δ [95 % CI] | p_Holm |", "|---|" + "---|" * (len(cols) + 2)]
    from flowkit.train.metrics import median_iqr

    order = [m for m in result.grasp_methods if m != "surgflow"] + (["surgflow"] if "surgflow" in result.grasp_methods
                                                                    else [])
    for m in order:
        row = []
        for t in cols:
            if summ is not None:
                med, q25, q75 = summ["median_iqr_mm"][m][t]
            else:
                med, q25, q75 = median_iqr([s["errors_mm"][m] for s in result.grasp_states if t in ("all", s["task"])])
            row.append(f"{_fmt(med)} [{_fmt(q25)}–{_fmt(q75)}]")
            paper = PAPER_TABLE_II.get(m, {}).get(t)
            if paper is not None and math.isfinite(q25):
                verdict = "agrees" if q25 - 1e-9 <= paper[0] <= q75 + 1e-9 else "DISAGREES"
                notes.append(f"Table II, {_label(m)}, {t}: measured median {_fmt(med)} mm [IQR {_fmt(q25)}-"
                             f"{_fmt(q75)}], paper {paper[0]} mm: {verdict}")
        if summ is not None and m != "surgflow":
            c = summ["comparisons"]["all"][m]
            row += [f"{_fmt(c['delta_median_mm'])} [{_fmt(c['ci_low_mm'])}–{_fmt(c['ci_high_mm'])}]", _p(c["p_holm"])]
            paper = PAPER_TABLE_II_COMPARISONS.get(m)
            if paper is not None:
                sig = math.isfinite(c["p_holm"]) and c["p_holm"] < 0.01
                notes.append(f"Table II, SurgFlow vs {_label(m)}: measured Δ {_fmt(c['delta_median_mm'])} mm, p_Holm "
                             f"{_p(c['p_holm'])}; paper Δ {paper[0]} mm, p_Holm {_p(paper[3])}: "
                             f"{'agrees' if sig else 'DISAGREES (not significant at 0.01)'}")
        else:
            row += ["---", "---"]
        lines.append(f"| {_label(m)} | " + " | ".join(row) + " |")
    return lines


def table_iii(result, notes: list[str]) -> list[str]:
    """Markdown of Table III (LapSurgie task success, tasks x (method, viewpoint))."""
    cfg = result.config
    cols = [(m, v) for m in dict.fromkeys(c.method for c in result.cells) for v in cfg.viewpoint_list]
    cols += [(m, v) for (m, v) in PAPER_TABLE_III if m in PLANNED_METHODS]
    head = [f"{_label(m)}, {v} view" for m, v in cols]
    lines = ["| Task | " + " | ".join(head) + " |", "|---|" + "---|" * len(cols)]
    for t in cfg.task_list:
        row = []
        for m, v in cols:
            if m in PLANNED_METHODS:
                row.append("not implemented")
                continue
            c = result.cell(m, t, v)
            row.append(_cell_text(c))
            d = _success_disagreement(c, PAPER_TABLE_III.get((m, v), {}).get(t),
                                      f"Table III, {_label(m)} {v} view, {t}")
            if d:
                notes.append(d)
        lines.append(f"| {TASK_LABELS.get(t, t)} | " + " | ".join(row) + " |")
    return lines


def recordings(result) -> list[str]:
    """Markdown of the rerun recordings of the success cells (``--save-rollouts``); [] when none was asked for."""
    n = result.config.save_rollouts
    cells = [c for c in result.cells if c.status == "run"]
    if not n or not cells:
        return []
    out = Path(result.config.out)
    lines = ["", "## Rollout recordings", "",
             f"The first {n} trial(s) of each cell, for the rerun viewer (`rerun FILE.rrd`):", ""]
    for c in cells:
        what = f"{_label(c.method)}, {c.task}, {c.viewpoint} view"
        if c.recording is not None:
            rel = Path(c.recording).relative_to(out) if Path(c.recording).is_relative_to(out) else c.recording
            lines.append(f"- {what}: `{rel}`")
        else:
            lines.append(f"- {what}: {c.recording_note or 'not recorded'}")
    return lines


def tool_flow_notes(result) -> list[str]:
    """Markdown lines on how each Tool Flow method's grasp points were chosen (the ``tool_flow`` detail of the
    decision states, :func:`flowkit.eval.grasp.tool_flow_selection`): on how many states no closing was predicted
    within the horizon (the closest-approach fallback), and how far the grasping jaw already was from the true
    grasp point at the decision frame, which Tool Flow reads as its query; [] without a Tool Flow method."""
    from flowkit.train.metrics import TOOL_CLOSURE_THRESHOLD, median_iqr

    lines = []
    for m in result.grasp_methods:
        recs = [s["tool_flow"][m] for s in result.grasp_states if m in s.get("tool_flow", {})]
        if not recs:
            continue
        fallback = sum(1 for r in recs if not all(r.get("closing", [])))
        jaw = median_iqr([r["jaw_to_truth_mm"] for r in recs if r.get("jaw_to_truth_mm") is not None])
        lines += ["", (f"{_label(m)}: on {fallback} of {len(recs)} decision states a tool's predicted closure never "
                       f"exceeded {TOOL_CLOSURE_THRESHOLD} within the horizon, and its grasp point is the query nearest its closest "
                       "predicted approach. At the decision frame (`decision_lead_frames` = "
                       f"{result.config.decision_lead_frames} before the grasp onset) the grasping jaw's midpoint, "
                       f"Tool Flow's query, was {_fmt(jaw[0])} mm [IQR {_fmt(jaw[1])}–{_fmt(jaw[2])}] from the true "
                       "grasp point (Euclidean).")]
    return lines


def write_report(result, out: Path) -> Path:
    """Write ``out/report.md`` and its PNG figures; returns the report's path."""
    out = Path(out)
    cfg = result.config
    notes: list[str] = []
    seeds = cfg.trial_seeds
    lines = [f"# flowkit eval: suite `{cfg.suite}` on `{cfg.robot}`", "",
             (f"- Tasks: {', '.join(cfg.task_list)}; viewpoints: {', '.join(cfg.viewpoint_list)}; perception: "
              f"`{cfg.perception}` at {cfg.resolution[0]}x{cfg.resolution[1]}."),
             f"- Task-success seeds: {seeds[0]}-{seeds[-1]} ({cfg.trials} per cell); decision-state seeds: "
             + (f"{cfg.grasp_seeds[0]}-{cfg.grasp_seeds[-1]}" if cfg.grasp_seeds else "none") + "."]
    for t in result.training:
        if t["seeds"]:
            rng = "; ".join(f"{k}: {v[0]}-{v[1]} ({v[2]} recordings)" for k, v in t["seeds"].items())
            lines.append(f"- Training seeds of `{t['checkpoint']}` (dataset `{t['dataset']}`): {rng}; disjoint from "
                         "the evaluation seeds (checked).")
        else:
            lines.append(f"- Training seeds of `{t['checkpoint']}` unknown ({t['note']}): disjointness not checked.")
    for m, why in result.not_run.items():
        lines.append(f"- **{_label(m)}** (`{m}`): {why}.")
    for m, what in PLANNED_METHODS.items():
        lines.append(f"- **{_label(m)}** (`{m}`): not implemented yet ({what}).")
    if cfg.robot != "lapsurgie":
        for vp in cfg.viewpoint_list:
            lines += ["", f"## Table I. Task success on the {cfg.robot} ({vp} view)", "",
                      "Successful trials over scored trials (Wilson 95 % interval); '---': inapplicable."]
            if "needle_handover" in cfg.task_list:
                lines.append("Needle handover is scored on the trials with a successful pickup (a `grasped` event "
                             "in the rollout log), as in the paper.")
            lines += [""] + table_i(result, vp, notes)
    else:
        lines += ["", "## Table III. Task success on LapSurgie (zero-shot)", "",
                  ("Successful trials over scored trials (Wilson 95 % interval); the paper's 'Ex-vivo retraction' "
                   "is `single_reveal`."), ""] + table_iii(result, notes)
    n = len(result.grasp_states)
    lines += ["", f"## Table II. Grasp point accuracy on {n} decision states ({cfg.robot})", ""]
    if n:
        lines += [("Errors: median [IQR] in mm (tissue Euclidean, needles along the arc). Δ: median paired "
                   "improvement of SurgFlow over the baseline on all states with a bootstrap 95 % interval; p_Holm: "
                   "one-sided paired Wilcoxon, Holm-corrected over the baselines."), ""] + table_ii(result, notes)
        if result.grasp_summary is None:
            lines += ["", "SurgFlow was not run: no paired comparison."]
        few = {s["task"] for s in result.grasp_states}
        few = sorted(t for t in few if sum(s["task"] == t for s in result.grasp_states) < 10)
        if few:
            lines += ["", (f"Fewer than the paper's 10 decision states for {', '.join(few)}: the statistics are "
                          "indicative only (raise --decision-seeds).")]
        lines += tool_flow_notes(result)
    else:
        lines.append("No decision state: " + ("; ".join(result.grasp_notes) or "no grasp method was run") + ".")
    for note in result.grasp_notes:
        lines.append(f"- {note}")
    lines += ["", "## Figures", ""]
    if success_figure(result, out / SUCCESS_PNG):
        lines.append(f"![task success]({SUCCESS_PNG})")
    if grasp_figure(result, out / GRASP_PNG):
        lines.append(f"![grasp-point error]({GRASP_PNG})")
    if grasp_strip_figure(result, out / STRIP_PNG):
        lines += ["", ("Selected grasp points against the truth at the first decision states of each task (object "
                       "frame, mm, on the two axes of largest spread of the queries):"), "",
                  f"![grasp points against the truth]({STRIP_PNG})"]
    skipped = strip_states(result)[1]
    if skipped:
        lines += ["", (f"{skipped} decision state(s) of `grasp.jsonl` were logged before it kept the grasp points and "
                       "are not drawn in the strip (delete `grasp.jsonl` to measure them again with their points).")]
    lines += recordings(result)
    lines += ["", "## Against the paper", "",
              ("A success cell disagrees when the paper's rate is outside the measured Wilson interval, a "
               "grasp-error cell when the paper's median is outside the measured IQR, a comparison when the paper's "
               "p_Holm < 0.01 is not reproduced. Where SurgFlow falls short, compare with the oracle row (the ladder "
               "of docs/deploy.md): the oracle isolates perception, controller and execution from the model."), ""]
    lines += [f"- {x}" for x in notes] or ["- nothing measured that the paper reports"]
    lines += ["", "Every trial and decision state: `trials.jsonl`. Per-cell rollout logs: `rollouts/`.", ""]
    path = out / REPORT_FILE
    path.write_text("\n".join(lines))
    return path
