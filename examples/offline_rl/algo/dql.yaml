# @package _global_
# Diffusion-QL (Wang et al. 2023): EDPLoss with the Q term on the whole sampling chain (gradient through every
# step), epsilon prediction, 5 DDPM steps on Diffusion-QL's "vp" schedule (beta from 0.1 to 10, uniform in t),
# 50 candidates at evaluation, one drawn by softmax(min Q) (temperature 1), sampled from unscaled noise
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: dql
  family: offline
  title: DQL
  order: 3                # column of the paper's Table 1
  loss: edp
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
loss:
  action_approximation: false
network:
  prediction: epsilon
  beta_max: 10.0
  solver: ddpm
  num_steps: 5
  time_spacing: uniform
  weight_temperature: 1.0
  sampling_temperature: 1.0
