#!/usr/bin/env bash
# Train the `crowd` model's decoder to read each agent's own history (ModelConfig.agent_history_in_head):
# run 3 of the bundled `crowd` model (docs/training.md; runs 1 and 2 are bench/crowd_train.sh).
#
#   runs/crowd-history: fine-tuning from run 2's weights (checkpoints/crowd-ego/model.safetensors, the
#   `crowd` model bundled before this run) on the same mix, its patch-only decoder widened with the
#   history embedding (zero FC columns, so step 0 is run 2's model), a 4,000-step cosine from 3e-4.
#
#   bash bench/crowd_history_train.sh              # generate the sim shards if missing, then train / resume
#   CROWD_STOP_AT=2000 bash bench/crowd_history_train.sh   # stop at step 2000 (resumable later)
#   bash bench/crowd_history_train.sh save         # keep the run's progress for the next session
#
# The run directory is ignored by git; its resume checkpoint is kept as checkpoints/crowd-history/last.safetensors
# (one file, replaced) and copied back into the run directory on a fresh checkout. The sim part is
# bench/crowd_train.sh's 4,064 scenes. Bundle the result with
#   python -m stopnet.checkpoint export runs/crowd-history/last.safetensors crowd --overwrite
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
RUN=runs/crowd-history
KEEP=checkpoints/crowd-history
INIT=checkpoints/crowd-ego/model.safetensors
SIM=${STOPNET_SIM:-runs/crowd-data-4k}
TOTAL=4000
STOP_AT=${CROWD_STOP_AT:-$TOTAL}
if [[ "${1:-}" == "save" ]]; then
  mkdir -p "$KEEP"
  cp "$RUN/last.safetensors" "$KEEP/last.safetensors.tmp" && mv "$KEEP/last.safetensors.tmp" "$KEEP/last.safetensors"
  echo "saved $RUN/last.safetensors -> $KEEP/last.safetensors"
  exit 0
fi
"$PY" -m envs.generate --agents 50:400 --scenes 4064 --seed 2000 --out "$SIM" --quiet
mkdir -p "$RUN"
if [[ -f "$KEEP/last.safetensors" && ! -f "$RUN/last.safetensors" ]]; then
  cp "$KEEP/last.safetensors" "$RUN/last.safetensors"
fi
CONFIG="$RUN/config.json"  # the `crowd` preset with the history embedding
"$PY" -c "
import json, sys
from stopnet.model.config import model_preset
json.dump(model_preset('crowd', agent_history_in_head=True).to_dict(), open(sys.argv[1], 'w'), indent=1)" "$CONFIG"
STOPNET_SIM="$SIM" exec "$PY" -m stopnet.train --config "$CONFIG" --variant TO --data mix:crowd --out "$RUN" \
  --init-from "$INIT" --steps "$STOP_AT" --schedule-steps "$TOTAL" --lr 3e-4 --lr-schedule cosine \
  --warmup-steps 100 --augment-ego-shift 1.0 --augment-ego-turn 6 --threads 1 --ckpt-every 200 --no-eval \
  --resume --quiet
