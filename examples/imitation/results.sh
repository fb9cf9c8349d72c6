#!/usr/bin/env bash
# The imitation results table of README.md: DBC (gamma 0) against CDP (gamma 0.01, the paper's Lift value) on
# scripted Lift demos (50 demos), with all demos, 10% of them (5) and noisy actions (N(0, 0.1^2) added to every
# demo action), 3 seeds each: 18 runs of the quick CPU config, evaluated once at the end (20 episodes).
# Two processes at a time, one thread each.
#
#   bash examples/imitation/results.sh [OUT_DIR] [extra Hydra overrides...]
#   GAMMA=0.1 bash examples/imitation/results.sh multirun/results_can dataset=scripted/can   # PickPlaceCan (Table 5's gamma)
#
# Then: python examples/offline_rl/aggregate.py OUT_DIR   (done at the end of this script)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python}
OUT=${1:-multirun/results_lift}
shift || true
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
N_JOBS=${N_JOBS:-2}
declare -A SETTINGS=(
  [full]="replay_buffer.data_fraction=1.0 replay_buffer.action_noise=0.0"
  [data10]="replay_buffer.data_fraction=0.1 replay_buffer.action_noise=0.0"
  [noisy]="replay_buffer.data_fraction=1.0 replay_buffer.action_noise=0.1"
)
for setting in ${RUN_SETTINGS:-full data10 noisy}; do  # RUN_SETTINGS="data10 noisy" runs a part
  # shellcheck disable=SC2086
  "$PY" examples/imitation/dbc_cdp.py -m hydra/launcher=joblib hydra.launcher.n_jobs="$N_JOBS" \
    hydra.sweep.dir="$OUT/$setting" \
    loss.contraction_coef=0,"${GAMMA:-0.01}" seed=0,1,2 \
    ${SETTINGS[$setting]} logger.eval_iter=2500 logger.eval_episodes=20 logger.progress_bar=false "$@"
done
"$PY" examples/offline_rl/aggregate.py "$OUT" --plot "$OUT/results.png"
