#!/usr/bin/env bash
# Evaluate a checkpoint of the crowd run the way eval/results/crowd_model/ reports it:
# held-out simulated crowds, the Waymo samples (with and without the trajectory-mode patch) and
# the hard suite in the closed loop (patch on and off), 27 episodes each.
#
#   bash bench/crowd_eval.sh runs/crowd-mix/last.safetensors step40000
#   CROWD_EVAL_SKIP_CLOSED_LOOP=1 bash bench/crowd_eval.sh CKPT NAME   # open loop only (~10 min)
#   bash bench/crowd_eval.sh crowd bundled     # the bundled model, the same way (the baseline)
#
# Writes eval/results/crowd_model/mix_run_NAME_{sim,womd,womd_trajectory_classes}.json and
# eval/results/crowd_model/closed_loop_NAME_{patch,head}/. Existing outputs are refused by the
# harness (no silent overwrite); remove them first to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
CKPT=${1:?usage: bash bench/crowd_eval.sh CHECKPOINT NAME}
NAME=${2:?usage: bash bench/crowd_eval.sh CHECKPOINT NAME}
OUT=eval/results/crowd_model
WOMD=${STOPNET_SHARED_DATA:-../shared/data}/womd_sample
[[ -f "$CKPT" || "$CKPT" != */* ]] || { echo "bench/crowd_eval.sh: checkpoint $CKPT does not exist" >&2; exit 2; }
for f in "$OUT/mix_run_${NAME}_sim.json" "$OUT/mix_run_${NAME}_womd.json"; do
  [[ ! -e "$f" ]] || { echo "bench/crowd_eval.sh: $f exists; remove it to re-run" >&2; exit 2; }
done
"$PY" -m eval.open_loop --dataset sim --seed 7 --scenes 40 --agents 150 --predictor stopnet --model "$CKPT" \
  --json "$OUT/mix_run_${NAME}_sim.json"
"$PY" -m eval.open_loop --dataset womd --data-dir "$WOMD" --predictor stopnet --model "$CKPT" \
  --json "$OUT/mix_run_${NAME}_womd.json"
"$PY" -m eval.open_loop --dataset womd --data-dir "$WOMD" --predictor stopnet --model "$CKPT" \
  --trajectory-classes pedestrian,cyclist --json "$OUT/mix_run_${NAME}_womd_trajectory_classes.json"
if [[ -z "${CROWD_EVAL_SKIP_CLOSED_LOOP:-}" ]]; then
  "$PY" -m eval.closed_loop --suite hard --agents 200 --episodes 3 --configs occupancy+stopnet --model "$CKPT" \
    --trajectory-classes pedestrian,cyclist --no-benchmark --workers 2 --out "$OUT/closed_loop_${NAME}_patch"
  "$PY" -m eval.closed_loop --suite hard --agents 200 --episodes 3 --configs occupancy+stopnet --model "$CKPT" \
    --trajectory-classes '' --no-benchmark --workers 2 --out "$OUT/closed_loop_${NAME}_head"
fi
