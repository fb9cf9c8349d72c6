#!/usr/bin/env bash
# The sota-check: EDP and CDP on every offline-RL task of the paper's Table 1, DBC and CDP on every imitation
# entry of its Table 2, or the CI smoke mode.
#
#   bash sota-check/run_all.sh --smoke                       # CI: tiny runs on a local PointMaze dataset and on
#                                                            # scripted Lift demos (about 2 min on 2 CPU cores);
#                                                            # exits non-zero on missing or non-finite metrics
#   bash sota-check/run_all.sh --smoke --only imitation      # one of the two smoke multiruns
#   bash sota-check/run_all.sh                               # all 24 tasks at full length, one after the other
#   bash sota-check/run_all.sh offline                       # the 14 offline-RL tasks (run_edp_cdp_*.sh)
#   bash sota-check/run_all.sh imitation                     # the 10 imitation entries (run_dbc_cdp_*.sh)
#   bash sota-check/run_all.sh hopper_medium lift_lowdim_mlp # some tasks (names of run_{edp,dbc}_cdp_<task>.sh)
#   LAUNCHER=submitit_slurm SLURM_ARGS="hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1" \
#       bash sota-check/run_all.sh                           # every run a SLURM job (see common.sh)
#
# Data: MuJoCo tasks read the original D4RL HDF5 files from $D4RL_DIR; Kitchen and AntMaze read Minari
# datasets (`minari download D4RL/kitchen/mixed-v2` ...); the imitation tasks read Robomimic's files from
# $ROBOMIMIC_DIR/<task>/ph/{low_dim_v15,image_v15}.hdf5 (README.md). Results: $OUT/<task>/results.md, $OUT/report.log.
#
# Sourced (by run_dbc_cdp_<task>.sh) this file only defines run_dbc_task, below.
set -uo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

# run_dbc_task NAME GAMMA OVERRIDES... runs DBC (gamma 0) and CDP (the paper's gamma for the entry, Table 5, with
# the authors' loss: squared Frobenius norm of J_x0_sym + beta I at every diffusion time) over SEEDS as one Hydra
# multirun of examples/imitation/dbc_cdp.py with the DBC settings shared by every entry (batch 512, EMA 0.995,
# DPM-Solver++(2M) 15 steps + 8 Diffusion-X steps, obs history 2, 50 evaluation episodes), checks the logs
# (sota-check/smoke.py --check), aggregates them (examples/offline_rl/aggregate.py) and appends
# "<task>=success|error" to $OUT/report.log. The knobs of common.sh apply (SEEDS, STEPS, EVAL_EVERY, LAUNCHER,
# JOBS, OUT, EXTRA, DRY_RUN), and ROBOMIMIC_DIR=~/robomimic/datasets, the folder of Robomimic's datasets.
run_dbc_task() {
  # shellcheck source=common.sh
  source "$HERE/common.sh"
  local name=$1 gamma=$2
  shift 2
  local dir="$OUT/$name" status=0
  mkdir -p "$OUT"
  set_launcher_args
  # shellcheck disable=SC2206  # EXTRA and SLURM_ARGS are lists of overrides
  local cmd=("$PYTHON" "$ROOT/examples/imitation/dbc_cdp.py" -m "${LAUNCHER_ARGS[@]}" ${SLURM_ARGS:-}
    "hydra.sweep.dir=$dir" "loss.contraction_coef=0,$gamma" "seed=$SEEDS" resume=true
    "optim.gradient_steps=$STEPS" "logger.eval_iter=$EVAL_EVERY" "logger.checkpoint_interval=$EVAL_EVERY"
    loss.contraction_type=frobenius_x0 loss.contraction_time_fraction=1.0 loss.contraction_batch_size=null
    replay_buffer.batch_size=512 replay_buffer.obs_steps=2 loss.ema_decay=0.995 network.solver=dpmsolver++_2m
    network.num_steps=15 network.num_extra_steps=8 logger.eval_episodes=50 logger.eval_envs=10
    logger.log_interval=1000 logger.progress_bar=false
    "$@" ${EXTRA:-})
  if [ -n "${DRY_RUN:-}" ]; then
    echo "${cmd[*]}"
    return 0
  fi
  "${cmd[@]}" || status=$?
  finish_task "$name" "$dir" "$status"
}

# Robomimic low-dim entry: $ROBOMIMIC_DIR/<task>/ph/low_dim_v15.hdf5, denoiser mlp (DBC: residual MLP 512 wide,
# one action per call, lr 1e-3) or dit (DiT 384 x 6 layers x 12 heads over a 16-step chunk, 8 executed, lr 1e-4)
run_dbc_lowdim() {
  local name=$1 gamma=$2 task=$3 settings
  settings=$(_dbc_denoiser "$4") || return 1
  shift 4
  # shellcheck disable=SC2086  # settings is a list of overrides
  run_dbc_task "$name" "$gamma" "dataset=${ROBOMIMIC_DIR:-$HOME/robomimic/datasets}/$task/ph/low_dim_v15.hdf5" \
    obs=lowdim $settings "$@"
}

# Robomimic image entry: $ROBOMIMIC_DIR/<task>/ph/image_v15.hdf5 (84x84 agentview + eye-in-hand cameras), one
# full-width ResNet-18 per camera (GroupNorm, spatial softmax, 76-pixel random crops) + proprioception
run_dbc_image() {
  local name=$1 gamma=$2 task=$3 settings
  settings=$(_dbc_denoiser "$4") || return 1
  shift 4
  # shellcheck disable=SC2086  # settings is a list of overrides
  run_dbc_task "$name" "$gamma" "dataset=${ROBOMIMIC_DIR:-$HOME/robomimic/datasets}/$task/ph/image_v15.hdf5" \
    obs=image network.image_width=1.0 network.image_features=64 network.crop_size=76 $settings "$@"
}

_dbc_denoiser() {
  case "$1" in
    mlp) echo network.denoiser=residual_mlp network.hidden_dim=512 network.num_layers=3 replay_buffer.horizon=1 \
              replay_buffer.action_steps=1 optim.lr=1e-3 ;;
    dit) echo network.denoiser=dit network.dit.d_model=384 network.dit.num_layers=6 network.dit.num_heads=12 \
              replay_buffer.horizon=16 replay_buffer.action_steps=8 optim.lr=1e-4 ;;
    *) echo "unknown denoiser $1 (mlp or dit)" >&2; return 1 ;;
  esac
}

if [ "${BASH_SOURCE[0]}" != "$0" ]; then
  return 0  # sourced: the functions above only
fi

if [ "${1:-}" = --smoke ]; then
  exec "${PYTHON:-python}" "$HERE/smoke.py" "${@:2}"
fi
tasks=()
for arg in "$@"; do
  case "$arg" in
    offline) family=edp ;;
    imitation) family=dbc ;;
    *) tasks+=("$arg"); continue ;;
  esac
  for script in "$HERE"/run_"$family"_cdp_*.sh; do
    name="$(basename "$script" .sh)"
    tasks+=("${name#run_"$family"_cdp_}")
  done
done
if [ $# -eq 0 ]; then
  for script in "$HERE"/run_edp_cdp_*.sh "$HERE"/run_dbc_cdp_*.sh; do
    name="$(basename "$script" .sh)"
    tasks+=("${name#run_*_cdp_}")
  done
fi
failed=()
for task in "${tasks[@]}"; do
  script="$HERE/run_edp_cdp_$task.sh"
  [ -f "$script" ] || script="$HERE/run_dbc_cdp_$task.sh"
  if [ ! -f "$script" ]; then
    echo "unknown task $task (no run_edp_cdp_$task.sh or run_dbc_cdp_$task.sh in $HERE)" >&2
    failed+=("$task")
    continue
  fi
  echo "=== $task ==="
  bash "$script" || failed+=("$task")
done
echo "${#tasks[@]} task(s), ${#failed[@]} failed${failed[*]:+: ${failed[*]}}"
[ ${#failed[@]} -eq 0 ]
