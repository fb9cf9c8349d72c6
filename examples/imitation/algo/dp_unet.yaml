# @package _global_
# DP-Unet (paper Table 2): Diffusion Policy (Chi et al. 2023), CNN variant: the 1-D temporal UNet with FiLM
# conditioning (network.unet; paper: down_dims 256/512/1024, kernel 5, 8 groups) over 16-step chunks, 8 executed,
# observation history 2, epsilon prediction, no Diffusion-X; gamma 0.
# Chi et al. train a 100-step DDPM (squaredcos_cap_v2 betas, clipped samples) and sample it with 100 DDPM
# steps in simulation. Nearest here: the cosine VP schedule in continuous time, ancestral DDPM steps on a grid
# uniform in t (DDPM's uniform step grid), 100 of them, clipping the predicted clean action to [-1, 1].
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: dp_unet
  family: imitation
  title: DP-Unet
  order: 3                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: false
  baseline: null
network:
  denoiser: unet
  prediction: epsilon
  schedule: cosine
  solver: ddpm
  num_steps: 100
  time_spacing: uniform
  num_extra_steps: 0
replay_buffer:
  obs_steps: 2
  horizon: 16
  action_steps: 8
contraction:
  coef: 0.0
