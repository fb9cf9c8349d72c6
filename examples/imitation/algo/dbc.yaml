# @package _global_
# DBC (Pearce et al. 2023): the cdp row without the contraction term (gamma 0).
defaults:
  - cdp
  - _self_
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: dbc
  family: imitation
  title: DBC
  order: 7                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
