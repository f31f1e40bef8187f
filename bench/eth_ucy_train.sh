#!/usr/bin/env bash
# ETH/UCY leave-one-out: one M_TO per held-out scene, trained on the other scenes' train files, the
# checkpoint kept by best-of-20 minADE on their val files (best.safetensors), then the table. Scenes are
# rotated and scaled by up to 1.5x (ETH's test walkers are ~2x faster than its training files'; the
# scaling helped every fold: average best-of-20 0.38 / 0.61 -> 0.33 / 0.57, eval/README.md).
#
#   bash bench/eth_ucy_train.sh                       # 4,000 steps a fold, cosine schedule
#   ETH_STEPS=8000 bash bench/eth_ucy_train.sh        # continues every fold (resumable)
#
# Environment (defaults in brackets):
#   ETH_STEPS [4000]         optimizer steps per fold (the cosine schedule spans ETH_SCHEDULE_STEPS)
#   ETH_SCHEDULE_STEPS [4000] length of the cosine schedule; keep it when continuing a run
#   ETH_OUT [runs/eth_ucy_scale] run folders and RUNS.json
#   ETH_ARGS [--augment-scale 1.5]  extra stopnet.train options for every fold (ETH_ARGS="" trains
#                            without scaling); a resume must repeat them
#   ETH_RESULT [eval/results/eth_ucy_loo/table.md]  the Markdown table (JSON beside it)
#   ETH_FOLDS [every scene in the data]  held-out scenes to train, e.g. "eth hotel" (two processes
#                            may train disjoint folds side by side; the table lists the folds trained)
# A fold whose model.json records ETH_STEPS steps is skipped, so a rerun continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
STEPS=${ETH_STEPS:-4000}
SCHEDULE=${ETH_SCHEDULE_STEPS:-4000}
OUT=${ETH_OUT:-runs/eth_ucy_scale}
ETH_DIR=${STOPNET_SHARED_DATA:-../shared/data}/eth_ucy
RESULT=${ETH_RESULT:-eval/results/eth_ucy_loo/table.md}
# shellcheck disable=SC2206
EXTRA=(${ETH_ARGS---augment-scale 1.5})
mkdir -p "$OUT" "$(dirname "$RESULT")"

FOLDS=""
for S in eth hotel univ zara1 zara2; do [ -d "$ETH_DIR/$S" ] && FOLDS="$FOLDS$S "; done
for S in ${ETH_FOLDS:-$FOLDS}; do
  done_steps=$($PY -c "import json, sys; print(json.load(open(sys.argv[1]))['meta']['steps'])" "$OUT/$S/model.json" 2>/dev/null || echo 0)
  if [ "$done_steps" -ge "$STEPS" ]; then echo "== $S: done ($STEPS steps)"; continue; fi
  echo "== $S ($STEPS steps)"
  $PY -m stopnet.train --preset eth_ucy --variant TO --data "eth_ucy:$ETH_DIR:$S" --out "$OUT/$S" \
    --steps "$STEPS" --lr 1e-3 --lr-schedule cosine --schedule-steps "$SCHEDULE" --warmup-steps 100 \
    --augment-rotation --eval-every 200 --eval-k 20 --threads 1 --resume --quiet "${EXTRA[@]}"
done

$PY - "$OUT" "$ETH_DIR" $FOLDS <<'PYEOF'
import json, sys
from pathlib import Path
out, eth_dir = sys.argv[1], sys.argv[2]
folds = [s for s in sys.argv[3:] if Path(f"{out}/{s}/best.safetensors").exists()]  # the folds trained so far
runs = {"eth_ucy": {"data_dir": eth_dir, "rows": [
    {"label": "StopNet M_TO (ours)", "folds": {s: f"{out}/{s}/best.safetensors" for s in folds}},
    {"label": "Constant velocity", "predictor": "constant_velocity"},
]}}
json.dump(runs, open(f"{out}/RUNS.json", "w"), indent=2)
print(f"wrote {out}/RUNS.json")
PYEOF
$PY -m eval.tables --runs "$OUT/RUNS.json" --out "$RESULT"
