#!/usr/bin/env bash
# The closed-loop ladder for a trained generator (docs/benchmarks.md, "Closed loop", "Model policy"), on the same
# seeds as the oracle rungs of benchmarks/deploy_oracle.sh (the deploy default, disjoint from training seeds):
#   model trained on true labels + true perception, then model trained on extracted labels + true perception,
#   then + the online perception (the deployable system). Every run resumes: rerun it to add seeds.
# Usage: bash benchmarks/deploy_model.sh OUT TASK RUN_TRUE RUN_EXTRACTED [EPISODES] [RESOLUTION]
#   RUN_*: `flowkit train` run folders (or step folders); ROBOT=lapsurgie VIEWPOINT=... for zero-shot transfer.
set -euo pipefail
OUT="$1"; TASK="$2"; RUN_TRUE="$3"; RUN_EXT="$4"; N="${5:-30}"; RES="${6:-320x240}"
FK="${FLOWKIT:-.venv/bin/flowkit}"; ROBOT="${ROBOT:-dvrk}"; VIEW="${VIEWPOINT:-default}"; W="${WORKERS:-1}"
run() {  # name checkpoint perception
  local extra=(); [ "$3" = online ] && extra=(--resolution "$RES")
  "$FK" deploy --robot "$ROBOT" --task "$TASK" --policy model --checkpoint "$2" --perception "$3" \
    --viewpoint "$VIEW" --episodes "$N" --workers "$W" "${extra[@]}" --out "$OUT/$1-$3-$TASK-$ROBOT-$VIEW" > /dev/null || true
}
[ "$RUN_TRUE" != - ] && run model-truelabels "$RUN_TRUE" true
run model-extracted "$RUN_EXT" true
run model-extracted "$RUN_EXT" online
