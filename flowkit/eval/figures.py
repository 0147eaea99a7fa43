"""PNG figures of an :class:`~flowkit.eval.run.EvalResult` (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUCCESS_PNG = "success.png"
GRASP_PNG = "grasp_errors.png"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_figure(result, path: Path) -> Path | None:
    """Grouped bars of the success rate per task and method (x viewpoint) with Wilson 95 % intervals; None when no
    cell ran."""
    from flowkit.eval.methods import get_method

    cells = [c for c in result.cells if c.status == "run" and c.summary is not None and c.summary.trials > 0]
    if not cells:
        return None
    plt = _plt()
    tasks = [t for t in result.config.task_list if any(c.task == t for c in cells)]
    series = sorted({(c.method, c.viewpoint) for c in cells},
                    key=lambda mv: (result.methods.index(mv[0]), result.config.viewpoint_list.index(mv[1])))
    fig, ax = plt.subplots(figsize=(1.6 + 1.9 * len(tasks), 3.6), dpi=110)
    width = 0.8 / len(series)
    for j, (m, vp) in enumerate(series):
        x, y, lo, hi = [], [], [], []
        for i, t in enumerate(tasks):
            c = result.cell(m, t, vp)
            if c is None or c.summary is None or c.summary.trials == 0:
                continue
            s = c.summary
            x.append(i - 0.4 + width * (j + 0.5))
            y.append(s.rate)
            lo.append(s.rate - s.ci_low)
            hi.append(s.ci_high - s.rate)
        label = get_method(m).label + ("" if len(result.config.viewpoint_list) == 1 else f" ({vp})")
        ax.bar(x, y, width * 0.9, yerr=[lo, hi], capsize=3, label=label)
    ax.set_xticks(range(len(tasks)), [t.replace("_", " ") for t in tasks])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("task success (Wilson 95 % CI)")
    ax.set_title(f"Task success, {result.config.robot}", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def grasp_figure(result, path: Path) -> Path | None:
    """Box plots of the grasp-point error (mm) per task and grasp method; None without decision states."""
    from flowkit.eval.methods import get_method

    if not result.grasp_states:
        return None
    plt = _plt()
    tasks = [t for t in result.config.task_list if any(s["task"] == t for s in result.grasp_states)]
    meths = result.grasp_methods
    fig, ax = plt.subplots(figsize=(1.6 + 1.9 * len(tasks), 3.6), dpi=110)
    width = 0.8 / len(meths)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, m in enumerate(meths):
        data, pos = [], []
        for i, t in enumerate(tasks):
            e = np.array([s["errors_mm"][m] for s in result.grasp_states if s["task"] == t], np.float64)
            e = e[np.isfinite(e)]
            if len(e):
                data.append(e)
                pos.append(i - 0.4 + width * (j + 0.5))
        if not data:
            continue
        bp = ax.boxplot(data, positions=pos, widths=width * 0.8, patch_artist=True, manage_ticks=False)
        for b in bp["boxes"]:
            b.set_facecolor(colors[j % len(colors)])
        ax.plot([], [], "s", color=colors[j % len(colors)], label=get_method(m).label)
    ax.set_xticks(range(len(tasks)), [t.replace("_", " ") for t in tasks])
    ax.set_xlim(-0.5, len(tasks) - 0.5)
    ax.set_ylabel("grasp-point error (mm)")
    ax.set_title(f"Grasp-point error, {result.config.robot}", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
