#!/usr/bin/env bash
# The sota-check: EDP and CDP on every offline-RL task of the paper's Table 1, or the CI smoke mode.
#
#   bash sota-check/run_all.sh --smoke                       # CI: tiny runs on a local PointMaze dataset
#                                                            # (about 1 min on 2 CPU cores); exits non-zero
#                                                            # on missing or non-finite metrics
#   bash sota-check/run_all.sh                               # all 14 tasks at full length, one after the other
#   bash sota-check/run_all.sh hopper_medium kitchen_mixed   # some tasks (names of run_edp_cdp_<task>.sh)
#   LAUNCHER=submitit_slurm SLURM_ARGS="hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1" \
#       bash sota-check/run_all.sh                           # every run a SLURM job (see common.sh)
#
# Data: MuJoCo tasks read the original D4RL HDF5 files from $D4RL_DIR; Kitchen and AntMaze read Minari
# datasets (`minari download D4RL/kitchen/mixed-v2` ...). Results: $OUT/<task>/results.md, $OUT/report.log.
set -uo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
if [ "${1:-}" = --smoke ]; then
  exec "${PYTHON:-python}" "$HERE/smoke.py" "${@:2}"
fi
tasks=("$@")
if [ ${#tasks[@]} -eq 0 ]; then
  for script in "$HERE"/run_edp_cdp_*.sh; do
    name="$(basename "$script" .sh)"
    tasks+=("${name#run_edp_cdp_}")
  done
fi
failed=()
for task in "${tasks[@]}"; do
  script="$HERE/run_edp_cdp_$task.sh"
  if [ ! -f "$script" ]; then
    echo "unknown task $task (no $script)" >&2
    failed+=("$task")
    continue
  fi
  echo "=== $task ==="
  bash "$script" || failed+=("$task")
done
echo "${#tasks[@]} task(s), ${#failed[@]} failed${failed[*]:+: ${failed[*]}}"
[ ${#failed[@]} -eq 0 ]
