#!/usr/bin/env bash
# Oracle closed-loop success (docs/benchmarks.md, "Closed loop"): oracle contact flow with true perception (the
# ladder's top rung) and with the online perception at 320x240. Every run resumes: rerun it to add seeds.
# Usage: bash benchmarks/deploy_oracle.sh OUT QUEUE   (QUEUE: needles | soft | bimanual128 | all)
#   bimanual128: bimanual_reveal on both robots with K = 128 queries (--num-queries; the default K is 64)
set -euo pipefail
OUT="${1:-deploy-bench}"; Q="${2:-all}"
FK="${FLOWKIT:-.venv/bin/flowkit}"
run() {  # robot task perception episodes [K]
  local extra=() tag=""; [ "$3" = online ] && extra=(--resolution 320x240)
  [ -n "${5:-}" ] && extra+=(--num-queries "$5") && tag="-k$5"
  "$FK" deploy --robot "$1" --task "$2" --policy oracle --perception "$3" --episodes "$4" "${extra[@]}" \
    --out "$OUT/oracle-$3$tag-$2-$1" > /dev/null || true
}
if [ "$Q" = needles ] || [ "$Q" = all ]; then
  for robot in dvrk lapsurgie; do for task in needle_pickup needle_handover; do run $robot $task true 30; done; done
  for task in needle_pickup needle_handover; do run dvrk $task online 10; done
fi
if [ "$Q" = soft ] || [ "$Q" = all ]; then
  run dvrk single_reveal true 30; run dvrk bimanual_reveal true 30
  run lapsurgie single_reveal true 30; run lapsurgie bimanual_reveal true 30
  for task in single_reveal bimanual_reveal; do run dvrk $task online 10; done
fi
if [ "$Q" = bimanual128 ] || [ "$Q" = all ]; then
  run dvrk bimanual_reveal true 30 128; run lapsurgie bimanual_reveal true 30 128
fi
