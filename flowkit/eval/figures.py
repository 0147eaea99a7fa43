"""PNG figures of an :class:`~flowkit.eval.run.EvalResult` (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUCCESS_PNG = "success.png"
GRASP_PNG = "grasp_errors.png"
STRIP_PNG = "grasp_strip.png"
#: Decision states drawn per task row of the strip (the first ones, in seed order).
STRIP_STATES = 6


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


def pca_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane of largest spread of ``points`` (K, 3): ``(centre (3,), axes (2, 3))``, orthonormal rows, the
    first principal axis first; each axis's largest component is made positive so a figure does not flip between
    runs. Units and frame are the points' (the strip figure: mm, object frame)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return np.zeros(3), np.eye(3)[:2]
    centre = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - centre, full_matrices=True)
    axes = vt[:2].copy()
    for a in axes:
        if a[np.argmax(np.abs(a))] < 0:
            a *= -1.0
    return centre, axes


def project_to_plane(points: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(n, 3) points -> (n, 2) coordinates on the plane ``(centre, axes)`` of :func:`pca_plane` (same units)."""
    return (np.asarray(points, np.float64).reshape(-1, 3) - centre) @ np.asarray(axes, np.float64).T


def strip_states(result) -> tuple[list[dict], int]:
    """The decision states the strip can draw (those whose grasp-log record kept ``queries_obj_mm`` and
    ``truth_obj_mm``) and how many it cannot (logged before the points were recorded)."""
    ok = [s for s in result.grasp_states if s.get("queries_obj_mm") is not None and s.get("truth_obj_mm") is not None]
    return ok, len(result.grasp_states) - len(ok)


def grasp_strip_figure(result, path: Path) -> Path | None:
    """Per task (rows), up to :data:`STRIP_STATES` decision states side by side: the object's valid queries (grey),
    the true grasp point (black star) and each grasp method's selected point(s) (one colour per method), object
    frame, mm, projected on the two axes of largest spread of the queries (:func:`pca_plane`). States without
    points in the log are skipped (:func:`strip_states`); None when none is left."""
    from flowkit.eval.methods import get_method

    states, _ = strip_states(result)
    if not states:
        return None
    plt = _plt()
    tasks = [t for t in result.config.task_list if any(s["task"] == t for s in states)]
    tasks += sorted({s["task"] for s in states} - set(tasks))
    rows = {t: [s for s in states if s["task"] == t][:STRIP_STATES] for t in tasks}
    ncol = max(len(r) for r in rows.values())
    meths = list(result.grasp_methods)
    width_in = max(0.4 + 2.3 * ncol, 1.1 * (2 + len(meths)) + 0.8)  # room for the one-row legend
    fig, axs = plt.subplots(len(tasks), ncol, figsize=(width_in, 0.9 + 2.3 * len(tasks)), dpi=100, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    markers = "oDs^vP"
    for i, t in enumerate(tasks):
        for j in range(ncol):
            ax = axs[i, j]
            if j >= len(rows[t]):
                ax.axis("off")
                continue
            s = rows[t][j]
            q = np.asarray(s["queries_obj_mm"], np.float64).reshape(-1, 3)
            truth = np.asarray(s["truth_obj_mm"], np.float64).reshape(-1, 3)
            centre, axes = pca_plane(q if len(q) >= 3 else np.concatenate([q, truth]))
            q2, t2 = project_to_plane(q, centre, axes), project_to_plane(truth, centre, axes)
            ax.scatter(q2[:, 0], q2[:, 1], s=4, c="0.7", lw=0, zorder=1)
            for k, m in enumerate(meths):
                pts = np.asarray(s.get("points_obj_mm", {}).get(m, []), np.float64).reshape(-1, 3)
                if len(pts):
                    p2 = project_to_plane(pts, centre, axes)
                    ax.scatter(p2[:, 0], p2[:, 1], s=36, marker=markers[k % len(markers)],
                               facecolors="none", edgecolors=colors[k % len(colors)], linewidths=1.4, zorder=3)
            ax.scatter(t2[:, 0], t2[:, 1], s=110, marker="*", c="k", zorder=2)
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=6)
            ax.set_title(f"seed {s['seed']}, {s['arm']}, frame {s['frame']}", fontsize=7)
            if j == 0:
                ax.set_ylabel(f"{t.replace('_', ' ')}\nPC2 (mm)", fontsize=8)
            if i == len(tasks) - 1:
                ax.set_xlabel("PC1 (mm)", fontsize=7)
    handles = [plt.Line2D([], [], ls="", marker="o", color="0.7", label="object queries"),
               plt.Line2D([], [], ls="", marker="*", color="k", markersize=10, label="true grasp point")]
    handles += [plt.Line2D([], [], ls="", marker=markers[k % len(markers)], markerfacecolor="none",
                           markeredgecolor=colors[k % len(colors)], label=get_method(m).label)
                for k, m in enumerate(meths)]
    height_in = fig.get_size_inches()[1]
    fig.suptitle(f"Selected grasp points against the truth, {result.config.robot} (object frame, PCA of the "
                 "queries)", fontsize=9, y=1 - 0.08 / height_in, va="top")
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 1 - 0.3 / height_in), ncol=len(handles),
               fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / height_in))
    fig.savefig(path)
    plt.close(fig)
    return path
