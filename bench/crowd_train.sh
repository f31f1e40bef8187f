#!/usr/bin/env bash
# Train the bundled `crowd` model: the `crowd` preset on the `crowd` mix (simulated crowds + DUT +
# ETH/UCY at 10 Hz), in two runs that resume across sessions (docs/training.md):
#
#   1. runs/crowd-mix: 33,600 steps of a 40,000-step cosine from scratch, on the mix as it was
#      before pseudo-egos (its ego-less DUT / ETH/UCY windows taught the model to predict the
#      closed-loop ego's own path as occupied). Finished; its checkpoint is
#      checkpoints/crowd-mix/last.safetensors. The mix file has changed since, so a resume of it is
#      refused (its recorded data identity differs); it is the starting point of run 2.
#   2. runs/crowd-ego: fine-tuning from run 1's weights on the current mix (pseudo-egos in DUT and
#      ETH/UCY), a 4,000-step cosine from 2e-4. This script trains / resumes it.
#
#   bash bench/crowd_train.sh              # generate the sim shards if missing, then train / resume
#   CROWD_STOP_AT=2000 bash bench/crowd_train.sh   # stop at step 2000 (resumable later)
#   bash bench/crowd_train.sh save         # keep the run's progress for the next session
#
# The run directory is ignored by git; its resume checkpoint is committed as
# checkpoints/crowd-ego/last.safetensors (one file, replaced): on a fresh checkout this script
# copies it into the run directory first, so `--resume` continues exactly where the last session
# stopped (batches are a pure function of seed and step). The sim part is the first 127 shards
# (4,064 scenes) of run 1's 20,000-scene set: the same seeds, so the same scenes, in a quarter of
# the generation time. Bundle the result with
#   python -m stopnet.checkpoint export runs/crowd-ego/last.safetensors crowd --overwrite
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
RUN=runs/crowd-ego
KEEP=checkpoints/crowd-ego
INIT=checkpoints/crowd-mix/last.safetensors
SIM=${STOPNET_SIM:-runs/crowd-data-4k}
SCENES=${CROWD_SIM_SCENES:-4064}
TOTAL=4000
STOP_AT=${CROWD_STOP_AT:-$TOTAL}
if [[ "${1:-}" == "save" ]]; then
  mkdir -p "$KEEP"
  cp "$RUN/last.safetensors" "$KEEP/last.safetensors.tmp" && mv "$KEEP/last.safetensors.tmp" "$KEEP/last.safetensors"
  echo "saved $RUN/last.safetensors -> $KEEP/last.safetensors"
  exit 0
fi
"$PY" -m envs.generate --agents 50:400 --scenes "$SCENES" --seed 2000 --out "$SIM" --quiet
mkdir -p "$RUN"
if [[ -f "$KEEP/last.safetensors" && ! -f "$RUN/last.safetensors" ]]; then
  cp "$KEEP/last.safetensors" "$RUN/last.safetensors"
fi
STOPNET_SIM="$SIM" exec "$PY" -m stopnet.train --preset crowd --variant TO --data mix:crowd --out "$RUN" \
  --init-from "$INIT" --steps "$STOP_AT" --schedule-steps "$TOTAL" --lr 2e-4 --lr-schedule cosine \
  --warmup-steps 100 --augment-ego-shift 1.0 --augment-ego-turn 6 --threads 1 --ckpt-every 200 --no-eval \
  --resume --quiet
