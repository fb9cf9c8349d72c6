# @package _global_
# DP-DiT (paper Table 2): Diffusion Policy's settings (dp_unet: 16-step chunks, 8 executed, observation history 2,
# epsilon prediction, cosine schedule, 100 DDPM steps, no Diffusion-X) with the DiT-1d denoiser (network.dit;
# paper: 384 x 6 x 12) in place of the UNet; gamma 0.
defaults:
  - dp_unet
  - _self_
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: dp_dit
  family: imitation
  title: DP-DiT
  order: 2                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: false
  baseline: null
network:
  denoiser: dit
