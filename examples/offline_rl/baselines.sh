#!/usr/bin/env bash
# The rows of the paper's Table 1 (BC, IQL, DQL, EDP, IDQL, CDP) on the local PointMaze UMaze and Medium
# datasets, full data, 3 seeds: one Hydra joblib multirun per algorithm (the `algo` config group of
# examples/offline_rl/edp_cdp.py), with the quick CPU config and the evaluation of results.sh (one evaluation
# at the end, 10 episodes), then the table in the paper's layout (examples/paper_tables.py).
#
#   bash examples/offline_rl/baselines.sh [OUT_DIR] [extra Hydra overrides...]
#
# Knobs (environment):
#   ALGOS=bc,iql,dql,edp,idql,cdp   the rows to run (comma list); one sweep folder OUT_DIR/<algo> each
#   EXTRA_DIRS="DIR ..."            more run folders for the table, e.g. the EDP / CDP runs of results.sh's "full"
#                                   setting, which are the same runs:
#                                     ALGOS=bc,iql,dql,idql EXTRA_DIRS=multirun/results_pointmaze/full \
#                                       bash examples/offline_rl/baselines.sh
#   N_JOBS=2                        runs at a time (one thread each)
#   PYTHON=python                   the interpreter
#   DRY_RUN=1                       print the commands instead of running them
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python}
OUT=${1:-multirun/baselines_pointmaze}
shift || true
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
N_JOBS=${N_JOBS:-2}
KNOWN=(bc iql dql edp idql cdp)
IFS=, read -r -a algos <<< "${ALGOS:-bc,iql,dql,edp,idql,cdp}"
for algo in "${algos[@]}"; do
  if [[ " ${KNOWN[*]} " != *" $algo "* ]]; then
    echo "error: unknown algo '$algo' in ALGOS=${ALGOS:-}; expected a comma list of: ${KNOWN[*]}" >&2
    exit 2
  fi
done
run() {  # DRY_RUN: print the command, shell-quoted where needed
  if [ -z "${DRY_RUN:-}" ]; then "$@"; return; fi
  local arg words=()
  for arg in "$@"; do
    if [[ $arg =~ ^[A-Za-z0-9_./=,:+@%-]+$ ]]; then words+=("$arg"); else words+=("$(printf '%q' "$arg")"); fi
  done
  echo "${words[*]}"
}
for algo in "${algos[@]}"; do
  run "$PY" examples/offline_rl/edp_cdp.py -m hydra/launcher=joblib hydra.launcher.n_jobs="$N_JOBS" \
    hydra.sweep.dir="$OUT/$algo" algo="$algo" dataset=pointmaze/umaze,pointmaze/medium seed=0,1,2 \
    replay_buffer.data_fraction=1.0 replay_buffer.action_noise=0.0 logger.eval_iter=3000 logger.progress_bar=false "$@"
done
# shellcheck disable=SC2086  # EXTRA_DIRS is a list of folders
run "$PY" examples/paper_tables.py offline "$OUT" ${EXTRA_DIRS:-} \
  --out "$OUT/paper_table.md" --plot "$OUT/paper_table.png"
