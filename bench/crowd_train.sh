#!/usr/bin/env bash
# Train the bundled `crowd` model: the `crowd` preset on the `crowd` mix (simulated crowds + DUT +
# ETH/UCY at 10 Hz), one long cosine run that spans sessions.
#
#   bash bench/crowd_train.sh              # generate the sim shards if missing, then train / resume
#   CROWD_STOP_AT=12000 bash bench/crowd_train.sh   # stop at step 12000 (resumable later)
#
# The run directory is runs/crowd-mix (ignored by git). Its resume checkpoint is committed as
# checkpoints/crowd-mix/last.safetensors (one file, replaced): on a fresh checkout this script
# copies it into the run directory first, so `--resume` continues exactly where the last session
# stopped (batches are a pure function of seed and step). The sim shards are regenerated from
# their seed (deterministic); their identity is the generator's recipe, not the zip bytes.
# Save the run's progress for the next session with:  bash bench/crowd_train.sh save
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
RUN=runs/crowd-mix
KEEP=checkpoints/crowd-mix
SIM=${STOPNET_SIM:-runs/crowd-data-20k}
SCENES=${CROWD_SIM_SCENES:-20000}
TOTAL=40000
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
  --steps "$STOP_AT" --schedule-steps "$TOTAL" --lr 1e-3 --lr-schedule cosine --warmup-steps 500 \
  --threads 1 --ckpt-every 200 --no-eval --resume --quiet
