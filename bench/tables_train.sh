#!/usr/bin/env bash
# Train every model the paper's tables need (eval.tables), then write their RUNS.json and the tables.
#
#   TABLES_STEPS=300 bash bench/tables_train.sh            # short CPU run (the default)
#   TABLES_STEPS=5000 TABLES_PRESET=small bash bench/tables_train.sh
#
# Environment (defaults in brackets):
#   TABLES_STEPS [300]          optimizer steps per model
#   TABLES_AC_STEPS [TABLES_STEPS] steps of the agent-centric baselines (VectorNet is ~10x slower per step)
#   TABLES_PRESET [tiny]        model preset of every sim model (tiny | small | paper)
#   TABLES_TRAIN_SCENES [256]   simulated training scenes;  TABLES_TEST_SCENES [64] test scenes
#   TABLES_AGENTS [50:250]      background agents per simulated rollout
#   TABLES_ETH_PRESET [eth_ucy] preset of the ETH/UCY leave-one-out models
#   TABLES_OUT [runs/tables]    where data, runs and RUNS.json go
#   TABLES_THREADS [2]          torch threads per training process
#   TABLES_SKIP_ETH [0]         1 skips the ETH/UCY folds
#   TABLES_RESULT [eval/results/tables.md]  the Markdown tables (JSON beside it)
# Each training is resumable (--resume): rerunning the script continues unfinished runs and skips
# finished ones (a run is finished when RUN_DIR/model.json records at least the requested steps), so
# rerunning with a larger TABLES_STEPS continues every run from its last checkpoint.
# Models are trained in the order of the tables' goals (M_T, M_TO; raster vs sparse 160; ETH/UCY), then the rest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
STEPS=${TABLES_STEPS:-300}
AC_STEPS=${TABLES_AC_STEPS:-$STEPS}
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

trained_steps() {  # steps recorded in RUN_DIR/model.json (0 if none)
  $PY -c "import json, sys; print(json.load(open(sys.argv[1]))['meta']['steps'])" "$1/model.json" 2>/dev/null || echo 0
}

train() {  # train NAME STEPS DATA ARGS...
  local name=$1 steps=$2 data=$3; shift 3
  if [ "$(trained_steps "$OUT/$name")" -ge "$steps" ]; then echo "== $name: done ($steps steps)"; return; fi
  echo "== $name ($steps steps)"
  $PY -m stopnet.train --data "$data" --out "$OUT/$name" --steps "$steps" --threads "$THREADS" --resume --quiet "$@"
}

# Table II configs: the preset's occupancy variant with 20/40/80/160 pillars over the same FOV, its
# road polylines resampled every half occupancy cell like the raster baseline draws them
# (sparse$P_road.json), and, as an ablation, with the simulator's 2 m road points as given (sparse$P.json).
for P in 20 40 80 160; do
  for ROAD in given road; do
    $PY -c "
import dataclasses, json
from stopnet.model.config import model_preset
c = model_preset('$PRESET', variant='O')
c = c.replace(data=dataclasses.replace(c.data, num_pillars=$P))
if '$ROAD' == 'road':
    c = c.replace(road_point_spacing_m=c.data.occupancy_grid.cell_m / 2)
print(json.dumps(c.to_dict()))" > "$OUT/configs/sparse$P$([ $ROAD = road ] && echo _road).json"
  done
done

SIM="sim:$OUT/sim-train"
ETH_FOLDS=""
if [ "${TABLES_SKIP_ETH:-0}" != 1 ]; then
  for S in eth hotel univ zara1 zara2; do
    if [ -d "$ETH_DIR/$S" ]; then ETH_FOLDS="$ETH_FOLDS$S "; fi
  done
fi
# Table I (M_T, M_TO) and Table II (raster vs sparse at 160 pillars) goal rows first.
train m_t "$STEPS" "$SIM" --preset "$PRESET" --variant T
train m_to "$STEPS" "$SIM" --preset "$PRESET" --variant TO
train raster_o "$STEPS" "$SIM" --preset "$PRESET" --variant O --model-type raster
train sparse160_road_o "$STEPS" "$SIM" --config "$OUT/configs/sparse160_road.json" --variant O
# ETH/UCY leave-one-out: one model per held-out scene, trained on the other scenes' train files; the
# model kept is the best by best-of-20 minADE on their val files, scored every 100 steps (best.safetensors).
for S in $ETH_FOLDS; do
  train "eth_$S" "$STEPS" "eth_ucy:$ETH_DIR:$S" --preset "$ETH_PRESET" --variant TO --augment-rotation \
    --eval-every 100 --eval-k 20
done
# The same with whole-scene scale augmentation (x1/1.5 .. x1.5): a second row of the ETH/UCY table.
for S in $ETH_FOLDS; do
  train "eth_scale_$S" "$STEPS" "eth_ucy:$ETH_DIR:$S" --preset "$ETH_PRESET" --variant TO --augment-rotation \
    --augment-scale 1.5 --eval-every 100 --eval-k 20
done
# The rest of Table II (sparse at 20/40/80 pillars; the road-as-given ablation) and Table I's baselines with the same decoder.
for P in 80 40 20; do train "sparse${P}_road_o" "$STEPS" "$SIM" --config "$OUT/configs/sparse${P}_road.json" --variant O; done
for P in 80 160; do train "sparse${P}_o" "$STEPS" "$SIM" --config "$OUT/configs/sparse$P.json" --variant O; done
# A second seed of raster and sparse 40x40: the run-to-run spread behind Table II's comparison.
train raster_o_seed1 "$STEPS" "$SIM" --preset "$PRESET" --variant O --model-type raster --seed 1
train sparse40_road_o_seed1 "$STEPS" "$SIM" --config "$OUT/configs/sparse40_road.json" --variant O --seed 1
train raster_t "$STEPS" "$SIM" --preset "$PRESET" --variant T --model-type raster
train pointnet_t "$AC_STEPS" "$SIM" --preset "$PRESET" --variant T --model-type pointnet
train vectornet_t "$AC_STEPS" "$SIM" --preset "$PRESET" --variant T --model-type vectornet

# RUNS.json for eval.tables.
$PY - "$OUT" "$ETH_DIR" $ETH_FOLDS <<'PYEOF'
import json, sys
from eval.tables import table1_rows
out, eth_dir, folds = sys.argv[1], sys.argv[2], sys.argv[3:]
ck = lambda name: f"{out}/{name}/model.safetensors"
runs = {
    "sim_test": {"data_dir": f"{out}/sim-test"},
    "table1": table1_rows(out),
    "table2": [{"label": "Raster", "pillars": None, "checkpoint": ck("raster_o")}]
    + [{"label": "Sparse", "pillars": p, "checkpoint": ck(f"sparse{p}_road_o")} for p in (20, 40, 80, 160)]
    + [
        {"label": "Sparse, road points as given (2 m)", "pillars": p, "checkpoint": ck(f"sparse{p}_o")}
        for p in (80, 160)
    ]
    + [
        {"label": "Raster, seed 1", "pillars": None, "checkpoint": ck("raster_o_seed1")},
        {"label": "Sparse, seed 1", "pillars": 40, "checkpoint": ck("sparse40_road_o_seed1")},
    ],
}
if folds:
    runs["eth_ucy"] = {"data_dir": eth_dir, "rows": [
        {"label": "StopNet M_TO (ours)", "folds": {s: f"{out}/eth_{s}/best.safetensors" for s in folds}},
        {
            "label": "StopNet M_TO (ours), scale augmentation x1.5",
            "folds": {s: f"{out}/eth_scale_{s}/best.safetensors" for s in folds},
        },
        {"label": "Constant velocity", "predictor": "constant_velocity"},
    ]}
json.dump(runs, open(f"{out}/RUNS.json", "w"), indent=2)
print(f"wrote {out}/RUNS.json")
PYEOF
$PY -m eval.tables --runs "$OUT/RUNS.json" --out "${TABLES_RESULT:-eval/results/tables.md}"
