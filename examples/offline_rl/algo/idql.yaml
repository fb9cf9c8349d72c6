# @package _global_
# IDQL (Hansen-Estruch et al. 2023): IQL critic and V (idql.expectile), diffusion actor by behaviour cloning
# (5 DDPM steps on the "vp" schedule, as Diffusion-QL), actions resampled among idql.num_candidates with
# idql.weighting weights from the critic, sampled from unscaled noise. The CPU demo's recipe, as EDP / CDP:
# clean-action prediction and actor lr 3e-3 (the paper's IDQL: epsilon prediction, 3e-4, as sota-check runs it);
# PointMaze at 3000 steps, 3 seeds: UMaze 82.4 / Medium 19.6 against 19.8 / 2.7 (docs/results.md, "Table 1 layout")
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: idql
  family: offline
  title: IDQL
  order: 5                # column of the paper's Table 1
  loss: idql
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
network:
  prediction: sample      # the paper: epsilon
  beta_max: 10.0
  solver: ddpm
  num_steps: 5
  time_spacing: uniform
  sampling_temperature: 1.0
optim:
  actor_lr: 3.0e-3        # the paper: 3e-4
