#!/usr/bin/env bash
# Per-task generators, true and extracted labels, held-out evaluation (docs/benchmarks.md, "Does the generator learn each task?").
# bash benchmarks/learn_per_task.sh OUT VIDEOS [CACHE]; STEPS=1000 by default. Resumable: finished steps are skipped.
set -u
B=$(realpath -m "${1:?usage: learn_per_task.sh OUT VIDEOS [CACHE] (one folder per task under VIDEOS and CACHE)}")
V=$(realpath -m "${2:?videos folder with one folder per task}")
C=${3:+$(realpath -m "$3")}
mkdir -p "$B"
cd "$(dirname "$0")/.."
STEPS=${STEPS:-1000}
for task in needle_pickup single_reveal needle_handover bimanual_reveal; do
  [ -d $B/ds-ext-$task ] || /usr/bin/time -v .venv/bin/flowkit extract $V/$task --out $B/ds-ext-$task \
      ${C:+--cache $C/$task} --workers 1 > $B/extract-$task.log 2>&1
  [ -d $B/ds-true-$task ] || /usr/bin/time -v .venv/bin/flowkit sim dataset $V/$task --out $B/ds-true-$task > $B/simds-$task.log 2>&1
done
echo datasets-done > $B/datasets.done
for task in needle_pickup single_reveal needle_handover bimanual_reveal; do
  for lab in true ext; do
    run=$B/runs/$lab-$task
    [ -f $run/done ] || { /usr/bin/time -v .venv/bin/flowkit train $B/ds-$lab-$task --config cpu_real --steps $STEPS \
        --out $run > $B/train-$lab-$task.log 2>&1 && touch $run/done; }
    [ -f $B/eval-$lab-$task.json ] || .venv/bin/flowkit train $B/ds-$lab-$task --eval-only --checkpoint $run \
        --recordings $V/$task --val-samples 500 --k 5 --out $B/eval-$lab-$task.json > $B/evallog-$lab-$task.log 2>&1
  done
done
echo all-done > $B/all.done
