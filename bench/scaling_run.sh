#!/usr/bin/env bash
# The scaling benchmark as reported (eval/results/scaling*.json|md|png). Run it when the machine is
# quiet: it records the load average before and after, and every ratio is measured side by side.
set -euo pipefail
cd "$(dirname "$0")/.."
exec nice -n "${SCALING_NICE:-5}" "${PYTHON:-.venv/bin/python}" -m eval.scaling \
  --agents "${SCALING_AGENTS:-10,50,100,200,500,1000}" --repeats "${SCALING_REPEATS:-20}" \
  --json "${SCALING_JSON:-eval/results/scaling.json}" "$@"
