#!/usr/bin/env bash
# Table I at equal training wall-clock: every trajectory model of the paper's Table I trained for the
# same optimizer-step seconds (stopnet.train --time-budget) on the same simulated crowds, then scored
# on the same held-out scenes (eval.tables). One more row, "M_TO, patch-only decoder", is M_TO with the
# paper's decoder (no embedding of the agent's own history: ModelConfig.agent_history_in_head off).
# Train every model under the same load: a second busy core slows a run's steps by ~25% (AMD EPYC, 2 cores).
#
#   T1_SECONDS=600 bash bench/table1_wallclock.sh     # 10 minutes of training per model, one at a time
#
# Environment (defaults in brackets):
#   T1_SECONDS [600]     training seconds per model (a rerun with a larger value continues every run)
#   T1_OUT [runs/table1_wallclock]   data, runs and RUNS.json
#   T1_PRESET [tiny]     model preset of every model
#   T1_THREADS [1]       torch threads per training (the models train one after another)
#   T1_RESULT [eval/results/table1_wallclock/tables.md]
#   T1_TRAIN_SCENES [256] simulated training scenes (seed 1; 4096 so that no model sees a scene many times)
#   T1_MODELS [all]      the runs to train, e.g. "m_to m_t raster_t" (two processes may train disjoint
#                        sets side by side; the table is written once every run has T1_SECONDS)
# The data are bench/tables_train.sh's (256 training scenes of seed 1, 64 test scenes of seed 999, 50-250
# agents), generated here if absent; T1_TRAIN_SCENES makes more of the same seed (the first 256 are
# the same). A model whose model.json records T1_SECONDS of training is skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
SECONDS_PER_MODEL=${T1_SECONDS:-600}
OUT=${T1_OUT:-runs/table1_wallclock}
PRESET=${T1_PRESET:-tiny}
THREADS=${T1_THREADS:-1}
RESULT=${T1_RESULT:-eval/results/table1_wallclock/tables.md}
TRAIN_SCENES=${T1_TRAIN_SCENES:-256}
mkdir -p "$OUT" "$(dirname "$RESULT")"

DATA_CFG=$($PY -c "
from stopnet.config import DATA_PRESETS
from stopnet.model.config import model_preset
print(next(n for n, c in DATA_PRESETS.items() if c == model_preset('$PRESET').data))")
[ -f "$OUT/sim-train/manifest.json" ] || $PY -m envs.generate --agents 50:250 --scenes "$TRAIN_SCENES" --seed 1 --data-config "$DATA_CFG" --out "$OUT/sim-train"
have=$($PY -c "import json, sys; print(json.load(open(sys.argv[1]))['config']['scenes'])" "$OUT/sim-train/manifest.json")
if [ "$have" != "$TRAIN_SCENES" ]; then
  echo "error: $OUT/sim-train holds $have scenes, T1_TRAIN_SCENES asks for $TRAIN_SCENES: use another T1_OUT" >&2; exit 2
fi
[ -f "$OUT/sim-test/manifest.json" ] || $PY -m envs.generate --agents 50:250 --scenes 64 --seed 999 --data-config "$DATA_CFG" --out "$OUT/sim-test"

trained_seconds() {  # training seconds recorded in RUN_DIR/model.json (0 if none)
  $PY -c "import json, sys; print(int(json.load(open(sys.argv[1]))['meta'].get('train_seconds_total', 0)))" "$1/model.json" 2>/dev/null || echo 0
}

train() {  # train NAME ARGS...
  local name=$1; shift
  if [ -n "${T1_MODELS:-}" ] && [[ " $T1_MODELS " != *" $name "* ]]; then return; fi
  if [ "$(trained_seconds "$OUT/$name")" -ge "$SECONDS_PER_MODEL" ]; then echo "== $name: done (${SECONDS_PER_MODEL} s)"; return; fi
  echo "== $name (${SECONDS_PER_MODEL} s of training)"
  $PY -m stopnet.train --data "sim:$OUT/sim-train" --out "$OUT/$name" --steps 10000000 --time-budget "$SECONDS_PER_MODEL" \
    --preset "$PRESET" --threads "$THREADS" --resume --quiet "$@"
}

PATCH_ONLY_CFG="$OUT/${PRESET}_patch_only.json"  # the preset without the history embedding
$PY -c "
import json, sys
from stopnet.model.config import model_preset
json.dump(model_preset('$PRESET', agent_history_in_head=False).to_dict(), open(sys.argv[1], 'w'), indent=1)" "$PATCH_ONLY_CFG"

train m_to --variant TO
train m_t --variant T
train raster_t --variant T --model-type raster
train pointnet_t --variant T --model-type pointnet
train vectornet_t --variant T --model-type vectornet
train m_to_patch --variant TO --config "$PATCH_ONLY_CFG"  # --config replaces --preset

for name in m_to m_t raster_t pointnet_t vectornet_t m_to_patch; do
  if [ "$(trained_seconds "$OUT/$name")" -lt "$SECONDS_PER_MODEL" ]; then echo "== $name not trained yet: no table"; exit 0; fi
done
$PY - "$OUT" <<'PYEOF'
import json, sys
from eval.tables import table1_rows
out = sys.argv[1]
runs = {
    "sim_test": {"data_dir": f"{out}/sim-test"},
    "table1": table1_rows(out)[:-1]
    + [{"label": "M_TO, patch-only decoder", "checkpoint": f"{out}/m_to_patch/model.safetensors"}]
    + table1_rows(out)[-1:],
}
json.dump(runs, open(f"{out}/RUNS.json", "w"), indent=2)
print(f"wrote {out}/RUNS.json")
PYEOF
$PY -m eval.tables --runs "$OUT/RUNS.json" --out "$RESULT"
