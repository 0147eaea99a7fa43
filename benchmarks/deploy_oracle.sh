#!/usr/bin/env bash
# Oracle closed-loop success (docs/benchmarks.md, "Closed loop"): the top rung of the ladder (true perception)
# on every task and robot, then the oracle with the online perception at 320x240 on the dVRK.
# Usage: bash benchmarks/deploy_oracle.sh OUT [EPISODES] [ONLINE_EPISODES]
set -euo pipefail
OUT="${1:-deploy-bench}"; N="${2:-30}"; NO="${3:-10}"
FK="${FLOWKIT:-.venv/bin/flowkit}"
for robot in dvrk lapsurgie; do
  for task in needle_pickup needle_handover single_reveal bimanual_reveal; do
    "$FK" deploy --robot "$robot" --task "$task" --policy oracle --perception true --episodes "$N" \
      --out "$OUT/oracle-true-$task-$robot" || true
  done
done
for task in needle_pickup needle_handover single_reveal bimanual_reveal; do
  "$FK" deploy --robot dvrk --task "$task" --policy oracle --perception online --resolution 320x240 \
    --episodes "$NO" --out "$OUT/oracle-online-$task-dvrk" || true
done
