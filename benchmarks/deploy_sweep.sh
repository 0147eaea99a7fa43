#!/usr/bin/env bash
# Controller parameters by measurement (docs/benchmarks.md, "Closed loop"): oracle + true perception on
# needle_handover (the task that uses gating, both arms and release), 10 seeds per setting.
# Usage: bash benchmarks/deploy_sweep.sh OUT
set -euo pipefail
OUT="${1:-deploy-sweep}"; FK="${FLOWKIT:-.venv/bin/flowkit}"; N="${N:-10}"
run() { "$FK" deploy --robot dvrk --task needle_handover --policy oracle --perception true --episodes "$N" \
          --seed 910000 --out "$OUT/$1" "${@:2}" > /dev/null || true; }
run tau0.3 --controller tau_on=0.3
run tau0.5 --controller tau_on=0.5
run tau0.7 --controller tau_on=0.7
run replan2 --controller replan_steps=2
run replan8 --controller replan_steps=8
run rc3mm --controller cluster_radius_m=0.003
run rc10mm --controller cluster_radius_m=0.010
run standoff5mm --controller approach_standoff_m=0.005
run standoff20mm --controller approach_standoff_m=0.02
