#!/usr/bin/env bash
# Train the bundled `crowd` model: the `crowd` presets on the `crowd` mix (simulated crowds + DUT +
# ETH/UCY at 10 Hz), in three runs that resume across sessions (docs/training.md):
#
#   1. runs/crowd-mix: 33,600 steps of a 40,000-step cosine from scratch, on the mix as it was
#      before pseudo-egos (its ego-less DUT / ETH/UCY windows taught the model to predict the
#      closed-loop ego's own path as occupied). Finished; its checkpoint is
#      checkpoints/crowd-mix/last.safetensors. The mix file has changed since, so a resume of it is
#      refused (its recorded data identity differs); it is the starting point of run 2.
#   2. `CROWD_STAGE=ego`, runs/crowd-ego: fine-tuning from run 1's weights on the current mix
#      (pseudo-egos in DUT and ETH/UCY), a 4,000-step cosine from 2e-4. Finished; its export (the
#      model bundled until run 3) is checkpoints/crowd-ego/crowd.safetensors.
#   3. `CROWD_STAGE=modes` (the default), runs/crowd-modes: run 2's model grown into the
#      `crowd_modes` preset (its occupancy head also reads the trajectory modes; the new weights start
#      at zero, stopnet.model.growth), a 5,000-step cosine from 3e-4. The model bundled today.
#
#   bash bench/crowd_train.sh              # generate the sim shards if missing, then train / resume
#   CROWD_STOP_AT=2000 bash bench/crowd_train.sh   # stop at step 2000 (resumable later)
#   bash bench/crowd_train.sh save         # keep the run's progress for the next session
#
# The run directory is ignored by git; a run that spans sessions commits its resume checkpoint as
# checkpoints/<run>/last.safetensors (one file, replaced: `save`): on a fresh checkout this script
# copies it into the run directory first, so `--resume` continues exactly where the last session
# stopped (batches are a pure function of seed and step). The sim part is the first 127 shards
# (4,064 scenes) of run 1's 20,000-scene set: the same seeds, so the same scenes, in a quarter of
# the generation time. Bundle the result with
#   python -m stopnet.checkpoint export runs/crowd-modes/last.safetensors crowd --overwrite
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
case "${CROWD_STAGE:-modes}" in
  ego) NAME=crowd-ego INIT=checkpoints/crowd-mix/last.safetensors PRESET=crowd TOTAL=4000 LR=2e-4 ;;
  modes) NAME=crowd-modes INIT=checkpoints/crowd-ego/crowd.safetensors PRESET=crowd_modes TOTAL=5000 LR=3e-4 ;;
  *) echo "bench/crowd_train.sh: CROWD_STAGE must be ego or modes, got '${CROWD_STAGE}'" >&2; exit 2 ;;
esac
RUN=runs/$NAME
KEEP=checkpoints/$NAME
SIM=${STOPNET_SIM:-runs/crowd-data-4k}
SCENES=${CROWD_SIM_SCENES:-4064}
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
STOPNET_SIM="$SIM" exec "$PY" -m stopnet.train --preset "$PRESET" --variant TO --data mix:crowd --out "$RUN" \
  --init-from "$INIT" --steps "$STOP_AT" --schedule-steps "$TOTAL" --lr "$LR" --lr-schedule cosine \
  --warmup-steps 100 --augment-ego-shift 1.0 --augment-ego-turn 6 --threads 1 --ckpt-every 200 --no-eval \
  --resume --quiet
