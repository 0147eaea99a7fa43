"""Table of benchmarks/learn_per_task.sh's held-out evaluations: python3 benchmarks/learn_table.py OUT"""
import json, sys, os
OUT = sys.argv[1]
rows=[]
for task in ["needle_pickup","single_reveal","needle_handover","bimanual_reveal"]:
    for lab in ["true","ext"]:
        p=f"{OUT}/eval-{lab}-{task}.json"
        if not os.path.exists(p): continue
        d=json.load(open(p)); f=d["flow"]; g=d.get("grasp") or {}
        n=sum(d["rows_per_task"].values())
        ratio_min=f["moving_min_ade_mm"]/f["moving_cv_ade_mm"]; ratio_mean=f["moving_mean_sample_ade_mm"]/f["moving_cv_ade_mm"]
        med=g.get("median_iqr_mm",{})
        def m(k):
            v=med.get(k,{}).get(task)
            return "-" if not v else f"{v[0]:.1f} [{v[1]:.1f}-{v[2]:.1f}]"
        ng=g.get("n",{}).get(task,0)
        comp=g.get("comparisons",{}).get(task,{})
        ph="/".join(f"{comp[b]['p_holm']:.2f}" for b in ("random","max_flow") if b in comp) or "-"
        rows.append(f"| {task} | {'true' if lab=='true' else 'extracted'} | {n} | {100*f['moving_share']:.0f} % | {f['moving_min_ade_mm']:.2f} / {f['moving_mean_sample_ade_mm']:.2f} | {f['moving_zero_ade_mm']:.2f} / {f['moving_cv_ade_mm']:.2f} | **{ratio_min:.2f}** / {ratio_mean:.2f} | {f['static_min_ade_mm']:.2f} / {f['static_zero_ade_mm']:.2f} | {f['contact_f1']:.2f} ({f['all_contact_f1']:.2f}) | {m('surgflow')} | {m('random')} | {m('max_flow')} | {ng} | {ph} |")
print("| task | labels | val frames | moving share | moving: minADE@5 / mean of samples | zero / CV | minADE / CV (mean / CV) | static: minADE@5 / zero | contact F1 (everywhere) | grasp err SurgFlow, median [IQR] mm | Random | Max Flow | decision states | Holm p vs Random / Max Flow |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
print("\n".join(rows))
