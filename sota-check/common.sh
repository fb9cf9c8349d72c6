# Sourced by sota-check/run_edp_cdp_<task>.sh. run_task NAME GAMMA OVERRIDES... runs the rows of the paper's
# Table 1 chosen by ALGOS on one task, each over SEEDS as one Hydra multirun of examples/offline_rl/edp_cdp.py
# into $OUT/NAME/<algo>/<job>: CDP with the paper's gamma for the task (Table 6) and the authors' loss (squared
# Frobenius norm of J_x0_sym + beta I on the late 10% of diffusion time) and EDP (the same run, gamma 0), with
# EDP's settings (256-wide networks, lr 3e-4, targets every 5 steps), and each baseline with its own settings for
# the task's domain (set by run_mujoco, run_kitchen, run_antmaze below). Then it checks the logs
# (sota-check/smoke.py --check), aggregates them (examples/offline_rl/aggregate.py) and appends
# "<task>=success|error" to $OUT/report.log.
# Environment knobs:
#   SEEDS=0,1,2        seeds (comma list)
#   STEPS=200000       gradient steps (the CDP code runs 200k-250k), EVAL_EVERY=20000
#   ALGOS=edp,cdp      offline-RL rows of Table 1 (comma list of bc, iql, dql, edp, idql, cdp; the imitation
#                      scripts read their own names, run_all.sh); ALGOS=bc,iql,dql,edp,idql,cdp runs the whole row
#   LAUNCHER=basic     Hydra launcher: basic (one run after the other), joblib (local processes,
#                      JOBS=2 at a time) or submitit_slurm (cluster, SLURM_ARGS="hydra.launcher.partition=...")
#   D4RL_DIR=~/.d4rl/datasets   folder with the original D4RL MuJoCo HDF5 files
#   OUT=multirun/sota-check     one sweep folder per task; rerunning a task resumes its unfinished runs
#   EXTRA="key=value ..."       more overrides for every run (e.g. logger.backend=wandb)
#   DRY_RUN=1                   print the training commands (one line each) instead of running them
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

# The per-domain settings of each baseline, set by run_mujoco / run_kitchen / run_antmaze before run_task:
#   TASK_EDP   EDP / CDP (CleanDiffuser's EDP task files): eta, weight temperature, AntMaze's max-Q backup, ...
#   TASK_DQL   Diffusion-QL (its per-task hyperparameters): eta, AntMaze's max-Q backup
#   TASK_IDQL  IDQL: expectile (and candidates on AntMaze)
#   TASK_IQL   IQL (its paper's appendix B): expectile, temperature
TASK_EDP=() TASK_DQL=() TASK_IDQL=() TASK_IQL=()

# algo_overrides ALGO GAMMA: ALGO_ARGS, the overrides of one row's multirun (besides the task's and the shared ones)
algo_overrides() {
  local edp=(contraction=frobenius_x0 contraction.time_fraction=0.1 network.hidden_dim=256
             network.critic_hidden_dim=256 loss.ema_every=5 "${TASK_EDP[@]}")
  case "$1" in
    cdp) ALGO_ARGS=(algo=cdp "contraction.coef=$2" "${edp[@]}") ;;
    edp) ALGO_ARGS=(algo=edp "${edp[@]}") ;;
    dql) ALGO_ARGS=(algo=dql network.hidden_dim=256 network.critic_hidden_dim=256 loss.ema_every=5 "${TASK_DQL[@]}") ;;
    idql) ALGO_ARGS=(algo=idql network.prediction=epsilon network.hidden_dim=256 network.critic_hidden_dim=256
                     idql.value_hidden_dim=256 "${TASK_IDQL[@]}") ;;  # the paper's epsilon (the CPU demo: sample)
    iql) ALGO_ARGS=(algo=iql iql.hidden_dim=256 iql.num_layers=2 "${TASK_IQL[@]}") ;;
    bc) ALGO_ARGS=(algo=bc bc.hidden_dim=256 bc.num_layers=2) ;;
    *) echo "unknown algo $1 in ALGOS=${ALGOS:-} (expected a comma list of bc, iql, dql, edp, idql, cdp)" >&2
       return 1 ;;
  esac
}

# run_or_print CMD...: run a training command, or print it (one line) with DRY_RUN
run_or_print() {
  if [ -n "${DRY_RUN:-}" ]; then
    echo "$*"
  else
    "$@"
  fi
}

run_task() {
  local name=$1 gamma=$2
  shift 2
  local dir="$OUT/$name" status=0 algo algos
  IFS=, read -r -a algos <<< "${ALGOS:-edp,cdp}"
  for algo in "${algos[@]}"; do  # every name first: no row starts when another is misspelt
    algo_overrides "$algo" "$gamma" || return 1
  done
  mkdir -p "$OUT"
  set_launcher_args
  # shellcheck disable=SC2206  # EXTRA and SLURM_ARGS are lists of overrides
  local head=("$PYTHON" "$ROOT/examples/offline_rl/edp_cdp.py" -m "${LAUNCHER_ARGS[@]}" ${SLURM_ARGS:-})
  local shared=("seed=$SEEDS" resume=true "optim.gradient_steps=$STEPS" "logger.eval_iter=$EVAL_EVERY"
    "logger.checkpoint_interval=$EVAL_EVERY" optim.actor_lr=3e-4 optim.critic_lr=3e-4 logger.log_interval=1000
    logger.eval_episodes=50 logger.eval_envs=10 logger.progress_bar=false)
  for algo in "${algos[@]}"; do
    algo_overrides "$algo" "$gamma"
    # shellcheck disable=SC2086  # EXTRA is a list of overrides
    run_or_print "${head[@]}" "hydra.sweep.dir=$dir/$algo" "${ALGO_ARGS[@]}" "${shared[@]}" "$@" ${EXTRA:-} \
      || status=$?
  done
  [ -n "${DRY_RUN:-}" ] && return 0
  finish_task "$name" "$dir" "$status" eval/normalized_score
}

# D4RL MuJoCo (HDF5 file FILE in D4RL_DIR, evaluated in the gymnasium v5 env): rewards scaled by
# 1000 / (max - min episode return) (reward_scaling=auto, as EDP and IQL); EDP eta 1 and weight temperature W
# (CleanDiffuser EDP); Diffusion-QL eta 1; IQL expectile 0.7, temperature 3; IDQL expectile 0.7
run_mujoco() {
  local name=$1 gamma=$2 file=$3 env=$4 temperature=$5
  shift 5
  TASK_EDP=(loss.eta=1.0 "network.weight_temperature=$temperature") TASK_DQL=(loss.eta=1.0)
  TASK_IQL=(iql.expectile=0.7 iql.temperature=3.0) TASK_IDQL=(idql.expectile=0.7)
  run_task "$name" "$gamma" "dataset=$D4RL_DIR/$file" "env.name=$env" "$@"
}

# Minari FrankaKitchen (D4RL/kitchen/*-v2, horizon 280), raw rewards: EDP eta 0.005 and weight temperature 5;
# Diffusion-QL eta 0.005; IQL expectile 0.7, temperature 0.5; IDQL expectile 0.7
run_kitchen() {
  local name=$1 gamma=$2 dataset=$3
  shift 3
  TASK_EDP=(loss.eta=0.005 network.weight_temperature=5) TASK_DQL=(loss.eta=0.005)
  TASK_IQL=(iql.expectile=0.7 iql.temperature=0.5) TASK_IDQL=(idql.expectile=0.7)
  run_task "$name" "$gamma" "dataset=$dataset" "$@"
}

# Minari AntMaze (D4RL/antmaze/*-v1), rewards r - 1: EDP eta per dataset, max-Q backup over 10 next actions, 200
# candidates at evaluation, DDIM sampling (CleanDiffuser EDP); Diffusion-QL the same eta and max-Q backup; IQL
# expectile 0.9, temperature 10; IDQL expectile 0.9, 128 candidates
run_antmaze() {
  local name=$1 gamma=$2 dataset=$3 eta=$4
  shift 4
  TASK_EDP=("loss.eta=$eta" loss.max_q_backup=true network.num_candidates=200 network.solver=ddim)
  TASK_DQL=("loss.eta=$eta" loss.max_q_backup=true)
  TASK_IQL=(iql.expectile=0.9 iql.temperature=10.0) TASK_IDQL=(idql.expectile=0.9 idql.num_candidates=128)
  run_task "$name" "$gamma" "dataset=$dataset" "$@"
}
