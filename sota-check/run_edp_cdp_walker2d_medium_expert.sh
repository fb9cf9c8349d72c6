#!/usr/bin/env bash
# EDP and CDP on D4RL walker2d-medium-expert-v2 (HDF5 file) (paper Table 1). Knobs (SEEDS, STEPS, ALGOS, LAUNCHER, D4RL_DIR, OUT, ...): common.sh
# CDP uses the contraction_coef (gamma) of the paper's Table 6 for this task; EDP is the same run with gamma 0.
# ALGOS=bc,iql,dql,edp,idql,cdp adds the baselines, each with its own settings for the task's domain (common.sh).
source "$(dirname "$0")/common.sh"
run_mujoco walker2d_medium_expert 0.01 walker2d_medium_expert-v2.hdf5 Walker2d-v5 300 "$@"
