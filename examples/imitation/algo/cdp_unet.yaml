# @package _global_
# CDP-Unet (paper Table 2): dp_unet with the contraction term at the cdp row's gamma (contraction.coef).
defaults:
  - dp_unet
  - _self_
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: cdp_unet
  family: imitation
  title: CDP-Unet
  order: 6                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: true
  baseline: dp_unet
contraction:
  coef: 0.01  # the cdp row's gamma (dp_unet sets 0)
