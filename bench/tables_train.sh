#!/usr/bin/env bash
# Train every model the paper's tables need (eval.tables), then write their RUNS.json and the tables.
#
#   TABLES_STEPS=300 bash bench/tables_train.sh            # short CPU run (the default)
#   TABLES_STEPS=5000 TABLES_PRESET=small bash bench/tables_train.sh
#
# Environment (defaults in brackets):
#   TABLES_STEPS [300]          optimizer steps per model
#   TABLES_PRESET [tiny]        model preset of every sim model (tiny | small | paper)
#   TABLES_TRAIN_SCENES [256]   simulated training scenes;  TABLES_TEST_SCENES [64] test scenes
#   TABLES_AGENTS [50:250]      background agents per simulated rollout
#   TABLES_ETH_PRESET [eth_ucy] preset of the ETH/UCY leave-one-out models
#   TABLES_OUT [runs/tables]    where data, runs and RUNS.json go
#   TABLES_THREADS [2]          torch threads per training process
#   TABLES_SKIP_ETH [0]         1 skips the ETH/UCY folds
#   TABLES_RESULT [eval/results/tables.md]  the Markdown tables (JSON beside it)
# Each training is resumable (--resume): rerunning the script continues unfinished runs and skips
# finished ones (a run is finished when RUN_DIR/model.safetensors exists).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
STEPS=${TABLES_STEPS:-300}
PRESET=${TABLES_PRESET:-tiny}
OUT=${TABLES_OUT:-runs/tables}
AGENTS=${TABLES_AGENTS:-50:250}
THREADS=${TABLES_THREADS:-2}
ETH_PRESET=${TABLES_ETH_PRESET:-eth_ucy}
ETH_DIR=${TABLES_ETH_DIR:-${STOPNET_SHARED_DATA:-../shared/data}/eth_ucy}
mkdir -p "$OUT/configs"

# Data: simulated crowds at the preset's data config (train and a disjoint-seed test set).
DATA_CFG=$($PY -c "
from stopnet.config import DATA_PRESETS
from stopnet.model.config import model_preset
print(next(n for n, c in DATA_PRESETS.items() if c == model_preset('$PRESET').data))")
[ -f "$OUT/sim-train/manifest.json" ] || $PY -m envs.generate --agents "$AGENTS" --scenes "${TABLES_TRAIN_SCENES:-256}" --seed 1 --data-config "$DATA_CFG" --out "$OUT/sim-train"
[ -f "$OUT/sim-test/manifest.json" ] || $PY -m envs.generate --agents "$AGENTS" --scenes "${TABLES_TEST_SCENES:-64}" --seed 999 --data-config "$DATA_CFG" --out "$OUT/sim-test"

train() {  # train NAME DATA ARGS...
  local name=$1 data=$2; shift 2
  if [ -f "$OUT/$name/model.safetensors" ]; then echo "== $name: done"; return; fi
  echo "== $name"
  $PY -m stopnet.train --data "$data" --out "$OUT/$name" --steps "$STEPS" --threads "$THREADS" --resume --quiet "$@"
}

# Table II configs: the preset's occupancy variant with 20/40/80/160 pillars over the same FOV.
for P in 20 40 80 160; do
  $PY -c "
import dataclasses, json
from stopnet.model.config import model_preset
c = model_preset('$PRESET', variant='O')
print(json.dumps(c.replace(data=dataclasses.replace(c.data, num_pillars=$P)).to_dict()))" > "$OUT/configs/sparse$P.json"
done

SIM="sim:$OUT/sim-train"
# Table I: M_T, M_TO, the raster (MultiPath), VectorNet and PointNet encoders with the same decoder.
train m_t "$SIM" --preset "$PRESET" --variant T
train m_to "$SIM" --preset "$PRESET" --variant TO
train raster_t "$SIM" --preset "$PRESET" --variant T --model-type raster
train vectornet_t "$SIM" --preset "$PRESET" --variant T --model-type vectornet
train pointnet_t "$SIM" --preset "$PRESET" --variant T --model-type pointnet
# Table II: raster vs sparse occupancy models (M_O).
train raster_o "$SIM" --preset "$PRESET" --variant O --model-type raster
for P in 20 40 80 160; do train "sparse${P}_o" "$SIM" --config "$OUT/configs/sparse$P.json" --variant O; done
# ETH/UCY leave-one-out: one model per held-out scene, trained on the other scenes' train/val files.
ETH_FOLDS=""
if [ "${TABLES_SKIP_ETH:-0}" != 1 ]; then
  for S in eth hotel univ zara1 zara2; do
    [ -d "$ETH_DIR/$S" ] || continue
    train "eth_$S" "eth_ucy:$ETH_DIR:$S" --preset "$ETH_PRESET" --variant TO --augment-rotation
    ETH_FOLDS="$ETH_FOLDS$S "
  done
fi

# RUNS.json for eval.tables.
$PY - "$OUT" "$ETH_DIR" $ETH_FOLDS <<'PYEOF'
import json, sys
out, eth_dir, folds = sys.argv[1], sys.argv[2], sys.argv[3:]
ck = lambda name: f"{out}/{name}/model.safetensors"
runs = {
    "sim_test": {"data_dir": f"{out}/sim-test"},
    "table1": [
        {"label": "MultiPath (raster) + MultiPath", "checkpoint": ck("raster_t")},
        {"label": "VectorNet + MultiPath", "checkpoint": ck("vectornet_t")},
        {"label": "PointNet + MultiPath", "checkpoint": ck("pointnet_t")},
        {"label": "M_T (ours)", "checkpoint": ck("m_t")},
        {"label": "M_TO (ours)", "checkpoint": ck("m_to")},
        {"label": "Constant velocity", "predictor": "constant_velocity"},
    ],
    "table2": [{"label": "Raster", "pillars": None, "checkpoint": ck("raster_o")}]
    + [{"label": "Sparse", "pillars": p, "checkpoint": ck(f"sparse{p}_o")} for p in (20, 40, 80, 160)],
}
if folds:
    runs["eth_ucy"] = {"data_dir": eth_dir, "rows": [
        {"label": "StopNet M_TO (ours)", "folds": {s: ck(f"eth_{s}") for s in folds}},
        {"label": "Constant velocity", "predictor": "constant_velocity"},
    ]}
json.dump(runs, open(f"{out}/RUNS.json", "w"), indent=2)
print(f"wrote {out}/RUNS.json")
PYEOF
$PY -m eval.tables --runs "$OUT/RUNS.json" --out "${TABLES_RESULT:-eval/results/tables.md}"
