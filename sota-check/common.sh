# Sourced by sota-check/run_edp_cdp_<task>.sh. run_task NAME GAMMA OVERRIDES... runs EDP (gamma 0) and
# CDP (the paper's gamma for the task, Table 6, with the authors' loss: squared Frobenius norm of
# J_x0_sym + beta I on the late 10% of diffusion time) over SEEDS as one Hydra multirun of
# examples/offline_rl/edp_cdp.py with EDP's settings (256-wide networks, lr 3e-4, targets every 5 steps),
# checks the logs (sota-check/smoke.py --check), aggregates them
# (examples/offline_rl/aggregate.py) and appends "<task>=success|error" to $OUT/report.log.
# Environment knobs:
#   SEEDS=0,1,2        seeds (comma list)
#   STEPS=200000       gradient steps (the CDP code runs 200k-250k), EVAL_EVERY=20000
#   LAUNCHER=basic     Hydra launcher: basic (one run after the other), joblib (local processes,
#                      JOBS=2 at a time) or submitit_slurm (cluster, SLURM_ARGS="hydra.launcher.partition=...")
#   D4RL_DIR=~/.d4rl/datasets   folder with the original D4RL MuJoCo HDF5 files
#   OUT=multirun/sota-check     one sweep folder per task; rerunning a task resumes its unfinished runs
#   EXTRA="key=value ..."       more overrides for every run (e.g. logger.backend=wandb)
#   DRY_RUN=1                   print the training command instead of running it
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-python}"
SEEDS="${SEEDS:-0,1,2}"
STEPS="${STEPS:-200000}"
EVAL_EVERY="${EVAL_EVERY:-20000}"
LAUNCHER="${LAUNCHER:-basic}"
JOBS="${JOBS:-2}"
D4RL_DIR="${D4RL_DIR:-$HOME/.d4rl/datasets}"
OUT="${OUT:-$ROOT/multirun/sota-check}"

# LAUNCHER_ARGS: the Hydra overrides that select $LAUNCHER (shared by run_task and run_all.sh's run_dbc_task)
set_launcher_args() {
  case "$LAUNCHER" in
    joblib) LAUNCHER_ARGS=(hydra/launcher=joblib "hydra.launcher.n_jobs=$JOBS") ;;
    submitit_slurm) LAUNCHER_ARGS=(hydra/launcher=submitit_slurm "hydra.launcher.timeout_min=${TIMEOUT_MIN:-2880}"
                                   "hydra.launcher.max_num_timeout=${MAX_NUM_TIMEOUT:-5}") ;;
    *) LAUNCHER_ARGS=("hydra/launcher=$LAUNCHER") ;;
  esac
}

# finish_task NAME DIR STATUS [REQUIRED_METRIC]: check the logs and aggregate them (unless the runs were
# submitted to a cluster: then run the same two commands later), append "<name>=success|error" to
# $OUT/report.log, and return the status
finish_task() {
  local name=$1 dir=$2 status=$3 require=()
  [ -n "${4:-}" ] && require=(--require "$4")
  if [ "$status" -eq 0 ] && [ "$LAUNCHER" != submitit_slurm ]; then
    "$PYTHON" "$ROOT/sota-check/smoke.py" --check "$dir" "${require[@]}" || status=$?
    "$PYTHON" "$ROOT/examples/offline_rl/aggregate.py" "$dir" --last 3 || status=$?
  fi
  if [ "$status" -eq 0 ]; then echo "$name=success"; else echo "$name=error"; fi >> "$OUT/report.log"
  return "$status"
}

run_task() {
  local name=$1 gamma=$2
  shift 2
  local dir="$OUT/$name" status=0
  mkdir -p "$OUT"
  set_launcher_args
  # shellcheck disable=SC2206  # EXTRA and SLURM_ARGS are lists of overrides
  local cmd=("$PYTHON" "$ROOT/examples/offline_rl/edp_cdp.py" -m "${LAUNCHER_ARGS[@]}" ${SLURM_ARGS:-}
    "hydra.sweep.dir=$dir" "loss.contraction_coef=0,$gamma" "seed=$SEEDS" resume=true
    "optim.gradient_steps=$STEPS" "logger.eval_iter=$EVAL_EVERY" "logger.checkpoint_interval=$EVAL_EVERY"
    loss.contraction_type=frobenius_x0 loss.contraction_time_fraction=0.1 network.hidden_dim=256
    network.critic_hidden_dim=256 optim.actor_lr=3e-4 optim.critic_lr=3e-4 loss.ema_every=5 logger.log_interval=1000 logger.eval_episodes=50 logger.eval_envs=10 logger.progress_bar=false
    "$@" ${EXTRA:-})
  if [ -n "${DRY_RUN:-}" ]; then
    echo "${cmd[*]}"
    return 0
  fi
  "${cmd[@]}" || status=$?
  finish_task "$name" "$dir" "$status" eval/normalized_score
}

# D4RL MuJoCo (HDF5 file FILE in D4RL_DIR, evaluated in the gymnasium v5 env): eta 1, rewards scaled
# by 1000 / (max - min episode return) (reward_scaling=auto), weight temperature W (CleanDiffuser EDP)
run_mujoco() {
  local name=$1 gamma=$2 file=$3 env=$4 temperature=$5
  shift 5
  run_task "$name" "$gamma" "dataset=$D4RL_DIR/$file" "env.name=$env" loss.eta=1.0 \
    "network.weight_temperature=$temperature" "$@"
}

# Minari FrankaKitchen (D4RL/kitchen/*-v2, horizon 280): eta 0.005, raw rewards, weight temperature 5
run_kitchen() {
  local name=$1 gamma=$2 dataset=$3
  shift 3
  run_task "$name" "$gamma" "dataset=$dataset" loss.eta=0.005 network.weight_temperature=5 "$@"
}

# Minari AntMaze (D4RL/antmaze/*-v1): rewards r - 1, max-Q backup over 10 next actions, 200
# candidates at evaluation, DDIM sampling (CleanDiffuser EDP); eta per dataset
run_antmaze() {
  local name=$1 gamma=$2 dataset=$3 eta=$4
  shift 4
  run_task "$name" "$gamma" "dataset=$dataset" "loss.eta=$eta" loss.max_q_backup=true \
    network.num_candidates=200 network.solver=ddim "$@"
}
