# @package _global_
# IDQL (Hansen-Estruch et al. 2023): IQL critic and V (idql.expectile), diffusion actor by behaviour cloning
# (epsilon prediction, 5 DDPM steps on the "vp" schedule, as Diffusion-QL), actions resampled among
# idql.num_candidates with idql.weighting weights from the critic, sampled from unscaled noise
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
  prediction: epsilon
  beta_max: 10.0
  solver: ddpm
  num_steps: 5
  time_spacing: uniform
  sampling_temperature: 1.0
