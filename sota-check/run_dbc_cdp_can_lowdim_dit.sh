#!/usr/bin/env bash
# DBC and CDP on Robomimic Can, low-dim observations, DiT denoiser over 16-step chunks (paper Table 2). Knobs (SEEDS, STEPS, LAUNCHER, ROBOMIMIC_DIR, OUT, ...): run_all.sh, common.sh
# CDP uses the contraction_coef (gamma) of the paper's Table 5 for this task; DBC is the same run with gamma 0.
# ALGOS=table2 (or a comma list of examples/imitation/algo/ names) runs other Table 2 rows of this entry instead,
# each with its own settings (run_all.sh: _dbc_algo_args), into $OUT/<entry>/<algo>.
source "$(dirname "$0")/run_all.sh"
run_dbc_lowdim can_lowdim_dit 0.1 can dit "$@"
