#!/usr/bin/env bash
# EDP and CDP on Minari D4RL/kitchen/complete-v2 (paper Table 1). Knobs (SEEDS, STEPS, ALGOS, LAUNCHER, D4RL_DIR, OUT, ...): common.sh
# CDP uses the contraction_coef (gamma) of the paper's Table 6 for this task; EDP is the same run with gamma 0.
# ALGOS=bc,iql,dql,edp,idql,cdp adds the baselines, each with its own settings for the task's domain (common.sh).
source "$(dirname "$0")/common.sh"
run_kitchen kitchen_complete 10.0 D4RL/kitchen/complete-v2 "$@"
