"""Table of benchmarks/learn_per_task.sh's held-out evaluations: python3 benchmarks/learn_table.py OUT
[--multi LABEL=EVAL.json ...]: each multi-task evaluation (``flowkit train MERGED --eval-only``) adds one row per task
from its per-task figures, beside the per-task models' rows."""
import json, sys, os
OUT = sys.argv[1]
MULTI = dict(a.split("=", 1) for a in sys.argv[3::2]) if len(sys.argv) > 2 and sys.argv[2] == "--multi" else {}
rows=[]


def _multi_source(task):
    """(label, flow dict, grasp dict, rows) of each multi-task evaluation for ``task``."""
    from flowkit.sim.tasks.base import get_task

    desc = get_task(task).description
    for label, path in MULTI.items():
        d = json.load(open(path))
        if desc in d.get("flow_per_task", {}):
            yield label, d["flow_per_task"][desc], d.get("grasp") or {}, d["rows_per_task"].get(desc, 0)


for task in ["needle_pickup","single_reveal","needle_handover","bimanual_reveal"]:
    sources = []
    for lab in ["true","ext"]:
        p=f"{OUT}/eval-{lab}-{task}.json"
        if os.path.exists(p):
            d = json.load(open(p))
            sources.append(("true" if lab == "true" else "extracted", d["flow"], d.get("grasp") or {},
                            sum(d["rows_per_task"].values())))
    sources += list(_multi_source(task))
    for label, f, g, n in sources:
        ratio_min=f["moving_min_ade_mm"]/f["moving_cv_ade_mm"]; ratio_mean=f["moving_mean_sample_ade_mm"]/f["moving_cv_ade_mm"]
        med=g.get("median_iqr_mm",{})
        def m(k):
            v=med.get(k,{}).get(task)
            return "-" if not v else f"{v[0]:.1f} [{v[1]:.1f}-{v[2]:.1f}]"
        ng=g.get("n",{}).get(task,0)
        comp=g.get("comparisons",{}).get(task,{})
        ph="/".join(f"{comp[b]['p_holm']:.2f}" for b in ("random","max_flow") if b in comp) or "-"
        rows.append(f"| {task} | {label} | {n} | {100*f['moving_share']:.0f} % | {f['moving_min_ade_mm']:.2f} / {f['moving_mean_sample_ade_mm']:.2f} | {f['moving_zero_ade_mm']:.2f} / {f['moving_cv_ade_mm']:.2f} | **{ratio_min:.2f}** / {ratio_mean:.2f} | {f['static_min_ade_mm']:.2f} / {f['static_zero_ade_mm']:.2f} | {f['contact_f1']:.2f} ({f['all_contact_f1']:.2f}) | {m('surgflow')} | {m('random')} | {m('max_flow')} | {ng} | {ph} |")
print("| task | labels | val frames | moving share | moving: minADE@5 / mean of samples | zero / CV | minADE / CV (mean / CV) | static: minADE@5 / zero | contact F1 (everywhere) | grasp err SurgFlow, median [IQR] mm | Random | Max Flow | decision states | Holm p vs Random / Max Flow |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
print("\n".join(rows))
