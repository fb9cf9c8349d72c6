#!/usr/bin/env bash
# The sota-check: EDP and CDP on every offline-RL task of the paper's Table 1, DBC and CDP (or any rows of its
# Table 2: ALGOS=...) on every imitation entry of its Table 2, or the CI smoke mode.
#
#   bash sota-check/run_all.sh --smoke                       # CI: tiny runs on a local PointMaze dataset and on
#                                                            # scripted Lift demos (about 2 min on 2 CPU cores);
#                                                            # exits non-zero on missing or non-finite metrics
#   bash sota-check/run_all.sh --smoke --only imitation      # one of the two smoke multiruns
#   bash sota-check/run_all.sh                               # all 24 tasks at full length, one after the other
#   bash sota-check/run_all.sh offline                       # the 14 offline-RL tasks (run_edp_cdp_*.sh)
#   bash sota-check/run_all.sh imitation                     # the 10 imitation entries (run_dbc_cdp_*.sh)
#   bash sota-check/run_all.sh hopper_medium lift_lowdim_mlp # some tasks (names of run_{edp,dbc}_cdp_<task>.sh)
#   ALGOS=table2 bash sota-check/run_all.sh imitation        # every Table 2 column (BC-GMM, DP-DiT, DP-Unet,
#                                                            # DBC-DiT, CDP-DiT, CDP-Unet) on every imitation entry
#   ALGOS=bc,iql,dql,edp,idql,cdp bash sota-check/run_all.sh offline   # every Table 1 column on every offline task
#                                                            # (ALGOS names the rows of one family: set it for
#                                                            # `offline` or for `imitation`, not for both in one call)
#   LAUNCHER=submitit_slurm SLURM_ARGS="hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1" \
#       bash sota-check/run_all.sh                           # every run a SLURM job (see common.sh)
#
# Data: MuJoCo tasks read the original D4RL HDF5 files from $D4RL_DIR; Kitchen and AntMaze read Minari
# datasets (`minari download D4RL/kitchen/mixed-v2` ...); the imitation tasks read Robomimic's files from
# $ROBOMIMIC_DIR/<task>/ph/{low_dim_v15,image_v15}.hdf5 (README.md). Results: $OUT/<task>/results.md, $OUT/report.log.
#
# Sourced (by run_dbc_cdp_<task>.sh) this file only defines run_dbc_task and its helpers, below.
set -uo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

# run_dbc_task NAME GAMMA ALGOS OVERRIDES... runs the imitation rows ALGOS (a comma list of the names of
# examples/imitation/algo/, or "table2" for the six Table 2 columns) of one entry, each over SEEDS as one Hydra
# multirun of examples/imitation/dbc_cdp.py into $OUT/NAME/<algo>/<job> with the row's own settings at the
# paper's scale (_dbc_algo_args), the CDP rows with gamma GAMMA (Table 5) and the authors' loss (squared
# Frobenius norm of J_x0_sym + beta I at every diffusion time, the whole batch), 50 evaluation episodes; then
# checks the logs (sota-check/smoke.py --check), aggregates them (examples/offline_rl/aggregate.py) and appends
# "<task>=success|error" to $OUT/report.log. The knobs of common.sh apply (SEEDS, STEPS, EVAL_EVERY, LAUNCHER,
# JOBS, OUT, EXTRA, DRY_RUN), and ROBOMIMIC_DIR=~/robomimic/datasets, the folder of Robomimic's datasets.
run_dbc_task() {
  # shellcheck source=common.sh
  source "$HERE/common.sh"
  local name=$1 gamma=$2 algos=$3
  shift 3
  local dir="$OUT/$name" status=0 algo obs=lowdim arg
  [ "$algos" = table2 ] && algos=$TABLE2_ALGOS
  for arg in "$@"; do [ "$arg" = obs=image ] && obs=image; done
  for algo in ${algos//,/ }; do  # every name first: no row starts when another is misspelt
    _dbc_algo_args "$algo" "$gamma" "$obs" || return 1
  done
  mkdir -p "$OUT"
  set_launcher_args
  for algo in ${algos//,/ }; do
    _dbc_algo_args "$algo" "$gamma" "$obs"
    # shellcheck disable=SC2206  # EXTRA and SLURM_ARGS are lists of overrides
    local cmd=("$PYTHON" "$ROOT/examples/imitation/dbc_cdp.py" -m "${LAUNCHER_ARGS[@]}" ${SLURM_ARGS:-}
      "hydra.sweep.dir=$dir/$algo" "algo=$algo" "seed=$SEEDS" resume=true
      "optim.gradient_steps=$STEPS" "logger.eval_iter=$EVAL_EVERY" "logger.checkpoint_interval=$EVAL_EVERY"
      logger.eval_episodes=50 logger.eval_envs=10 logger.log_interval=1000 logger.progress_bar=false
      "${ALGO_ARGS[@]}" "$@" ${EXTRA:-})
    if [ -n "${DRY_RUN:-}" ]; then
      echo "${cmd[*]}"
      continue
    fi
    "${cmd[@]}" || status=$?
  done
  [ -n "${DRY_RUN:-}" ] && return 0
  finish_task "$name" "$dir" "$status"
}

# the six imitation columns of the paper's Table 2, in its order (ALGOS=table2)
TABLE2_ALGOS=bc_gmm,dp_dit,dp_unet,dbc_dit,cdp_dit,cdp_unet

# _dbc_algo_args ALGO GAMMA OBS sets ALGO_ARGS, the row's settings at the paper's scale (examples/imitation/README.md):
# DBC rows (dbc, cdp: residual MLP 512 wide, one action per call, lr 1e-3; dbc_dit, cdp_dit: DiT 384 x 6 x 12
# over 16-step chunks, 8 executed, lr 1e-4): batch 512, EMA 0.995, DPM-Solver++(2M) 15 steps + 8 Diffusion-X
# steps, obs history 2. Diffusion Policy rows (dp_unet, cdp_unet: the UNet 256/512/1024 with step embedding 256,
# images 512/1024/2048 and 128; dp_dit: the DiT above): 16-step chunks, 8 executed, obs history 2, 100 DDPM steps
# (cosine schedule, uniform grid), lr 1e-4 with 500 warm-up steps and cosine decay, batch 256 (images 64), EMA
# 0.999. BC-GMM (robomimic): 5 modes, MLP 1024 x 2, min std 1e-4, batch 100, lr 1e-4 constant, no EMA, one
# observation and one action per call. The CDP rows add the contraction term with gamma GAMMA.
_dbc_algo_args() {
  local algo=$1 gamma=$2 obs=$3
  local cdp=("contraction.coef=$gamma" contraction=frobenius_x0 contraction.time_fraction=1.0
             contraction.batch_size=null)
  local dbc=(replay_buffer.batch_size=512 loss.ema_decay=0.995 network.solver=dpmsolver++_2m network.num_steps=15
             network.num_extra_steps=8)
  local mlp=(network.denoiser=residual_mlp network.hidden_dim=512 network.num_layers=3 replay_buffer.obs_steps=2
             replay_buffer.horizon=1 replay_buffer.action_steps=1 optim.lr=1e-3)
  local chunks=(replay_buffer.obs_steps=2 replay_buffer.horizon=16 replay_buffer.action_steps=8)
  local dit=(network.denoiser=dit network.dit.d_model=384 network.dit.num_layers=6 network.dit.num_heads=12)
  local unet=(network.denoiser=unet "network.unet.down_dims=[256,512,1024]" network.unet.kernel_size=5
              network.unet.n_groups=8 network.unet.step_embed_dim=256)
  local dp_batch=256
  if [ "$obs" = image ]; then
    unet=(network.denoiser=unet "network.unet.down_dims=[512,1024,2048]" network.unet.kernel_size=5
          network.unet.n_groups=8 network.unet.step_embed_dim=128)
    dp_batch=64
  fi
  local dp=(network.solver=ddpm network.num_steps=100 network.num_extra_steps=0 optim.lr=1e-4 optim.warmup_steps=500
            optim.lr_schedule=cosine "replay_buffer.batch_size=$dp_batch" loss.ema_decay=0.999)
  case "$algo" in
    dbc) ALGO_ARGS=("${mlp[@]}" "${dbc[@]}") ;;
    cdp) ALGO_ARGS=("${mlp[@]}" "${dbc[@]}" "${cdp[@]}") ;;
    dbc_dit) ALGO_ARGS=("${dit[@]}" "${chunks[@]}" optim.lr=1e-4 "${dbc[@]}") ;;
    cdp_dit) ALGO_ARGS=("${dit[@]}" "${chunks[@]}" optim.lr=1e-4 "${dbc[@]}" "${cdp[@]}") ;;
    dp_dit) ALGO_ARGS=("${dit[@]}" "${chunks[@]}" "${dp[@]}") ;;
    dp_unet) ALGO_ARGS=("${unet[@]}" "${chunks[@]}" "${dp[@]}") ;;
    cdp_unet) ALGO_ARGS=("${unet[@]}" "${chunks[@]}" "${dp[@]}" "${cdp[@]}") ;;
    bc_gmm) ALGO_ARGS=(gmm.num_modes=5 gmm.hidden_dim=1024 gmm.num_layers=2 gmm.min_std=1e-4 gmm.low_noise_eval=true
                       replay_buffer.obs_steps=1 replay_buffer.horizon=1 replay_buffer.action_steps=1
                       replay_buffer.batch_size=100 optim.lr=1e-4 optim.lr_schedule=constant loss.ema_decay=0.0) ;;
    *) echo "unknown imitation algo $algo (expected table2 or names of examples/imitation/algo/*.yaml:" \
            "dbc cdp dbc_dit cdp_dit dp_dit dp_unet cdp_unet bc_gmm)" >&2; return 1 ;;
  esac
}

# the rows an entry script runs unless ALGOS is set: DBC and CDP with the entry's denoiser (mlp or dit)
_dbc_default_algos() {
  case "$1" in
    mlp) echo dbc,cdp ;;
    dit) echo dbc_dit,cdp_dit ;;
    *) echo "unknown denoiser $1 (mlp or dit)" >&2; return 1 ;;
  esac
}

# Robomimic low-dim entry: $ROBOMIMIC_DIR/<task>/ph/low_dim_v15.hdf5; DENOISER (mlp or dit) picks the default
# ALGOS (dbc,cdp or dbc_dit,cdp_dit)
run_dbc_lowdim() {
  local name=$1 gamma=$2 task=$3 algos
  algos=${ALGOS:-$(_dbc_default_algos "$4")} || return 1
  shift 4
  run_dbc_task "$name" "$gamma" "$algos" "dataset=${ROBOMIMIC_DIR:-$HOME/robomimic/datasets}/$task/ph/low_dim_v15.hdf5" \
    obs=lowdim "$@"
}

# Robomimic image entry: $ROBOMIMIC_DIR/<task>/ph/image_v15.hdf5 (84x84 agentview + eye-in-hand cameras), one
# full-width ResNet-18 per camera (GroupNorm, spatial softmax, 76-pixel random crops) + proprioception
run_dbc_image() {
  local name=$1 gamma=$2 task=$3 algos
  algos=${ALGOS:-$(_dbc_default_algos "$4")} || return 1
  shift 4
  run_dbc_task "$name" "$gamma" "$algos" "dataset=${ROBOMIMIC_DIR:-$HOME/robomimic/datasets}/$task/ph/image_v15.hdf5" \
    obs=image network.image_width=1.0 network.image_features=64 network.crop_size=76 "$@"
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
