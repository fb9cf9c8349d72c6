# @package _global_
# CDP-DiT (paper Table 2): dbc_dit with the contraction term at the cdp row's gamma (contraction.coef).
defaults:
  - dbc_dit
  - _self_
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: cdp_dit
  family: imitation
  title: CDP-DiT
  order: 5                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: true
  baseline: dbc_dit
contraction:
  coef: 0.01  # the cdp row's gamma (dbc_dit sets 0)
