# @package _global_
# DBC-DiT (paper Table 2): DBC (epsilon prediction, DPM-Solver++(2M), Diffusion-X) with the DiT-1d denoiser over
# 16-step action chunks, 8 executed, observation history 2; gamma 0. Size: network.dit (paper: 384 x 6 x 12).
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: dbc_dit
  family: imitation
  title: DBC-DiT
  order: 4                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: false
  baseline: null
network:
  denoiser: dit
replay_buffer:
  obs_steps: 2
  horizon: 16
  action_steps: 8
contraction:
  coef: 0.0
