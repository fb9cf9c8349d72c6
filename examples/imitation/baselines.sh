#!/usr/bin/env bash
# The rows of the paper's Table 2 (BC-GMM, DP-DiT, DP-Unet, DBC-DiT, CDP-DiT, CDP-Unet) on scripted Lift and
# PickPlaceCan demos (50 demos, all of them), 3 seeds, through the `algo` config group of
# examples/imitation/dbc_cdp.py, with the quick CPU config and the evaluation of
# results.sh (one evaluation at the end, 20 episodes) and its gamma per task for the CDP rows (Lift 0.01, the
# paper's; PickPlaceCan 0.1, Table 5's), then the table in the paper's layout (examples/paper_tables.py).
# Per task two Hydra joblib multiruns: the rows without contraction, then the cdp* rows.
#
#   bash examples/imitation/baselines.sh [OUT_DIR] [extra Hydra overrides...]
#
# Knobs (environment):
#   ALGOS=bc_gmm,dp_dit,dp_unet,dbc_dit,cdp_dit,cdp_unet   the rows to run (comma list; dbc and cdp, the MLP pair,
#                                   too)
#   TASKS="lift can"                the scripted tasks (dataset=scripted/<task>)
#   GAMMA_LIFT=0.01 GAMMA_CAN=0.1   loss.contraction_coef of the cdp* rows (the others keep their algo's gamma 0)
#   EXTRA_DIRS="DIR ..."            more run folders for the table, e.g. the DBC / CDP (MLP) runs of results.sh:
#                                     EXTRA_DIRS="multirun/results_lift/full multirun/results_can/full" \
#                                       bash examples/imitation/baselines.sh
#   N_JOBS=2                        runs at a time (one thread each)
#   PYTHON=python                   the interpreter
#   DRY_RUN=1                       print the commands instead of running them
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python}
OUT=${1:-multirun/baselines_robomimic}
shift || true
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
N_JOBS=${N_JOBS:-2}
KNOWN=(bc_gmm dp_dit dp_unet dbc_dit cdp_dit cdp_unet dbc cdp)
declare -A GAMMA=([lift]=${GAMMA_LIFT:-0.01} [can]=${GAMMA_CAN:-0.1})
IFS=, read -r -a algos <<< "${ALGOS:-bc_gmm,dp_dit,dp_unet,dbc_dit,cdp_dit,cdp_unet}"
read -r -a tasks <<< "${TASKS:-lift can}"
for algo in "${algos[@]}"; do
  if [[ " ${KNOWN[*]} " != *" $algo "* ]]; then
    echo "error: unknown algo '$algo' in ALGOS=${ALGOS:-}; expected a comma list of: ${KNOWN[*]}" >&2
    exit 2
  fi
done
for task in "${tasks[@]}"; do
  if [ -z "${GAMMA[$task]:-}" ]; then
    echo "error: unknown task '$task' in TASKS=${TASKS:-}; expected: ${!GAMMA[*]}" >&2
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
# per task two multiruns, so that the joblib workers stay busy: the rows without contraction (their algo files'
# gamma 0), then the cdp* rows with the task's gamma; OUT_DIR/<task>/{baselines,cdp}/<job>
for task in "${tasks[@]}"; do
  plain=() contractive=()
  for algo in "${algos[@]}"; do
    if [[ $algo == cdp* ]]; then contractive+=("$algo"); else plain+=("$algo"); fi
  done
  for group in baselines cdp; do
    if [ "$group" = baselines ]; then members=("${plain[@]}") gamma=(); else
      members=("${contractive[@]}") gamma=(loss.contraction_coef="${GAMMA[$task]}"); fi
    [ ${#members[@]} -eq 0 ] && continue
    run "$PY" examples/imitation/dbc_cdp.py -m hydra/launcher=joblib hydra.launcher.n_jobs="$N_JOBS" \
      hydra.sweep.dir="$OUT/$task/$group" algo="$(IFS=,; echo "${members[*]}")" dataset=scripted/"$task" \
      seed=0,1,2 "${gamma[@]}" replay_buffer.data_fraction=1.0 replay_buffer.action_noise=0.0 \
      logger.eval_iter=2500 logger.eval_episodes=20 logger.progress_bar=false "$@"
  done
done
# shellcheck disable=SC2086  # EXTRA_DIRS is a list of folders
run "$PY" examples/paper_tables.py imitation "$OUT" ${EXTRA_DIRS:-} \
  --out "$OUT/paper_table.md" --plot "$OUT/paper_table.png"
