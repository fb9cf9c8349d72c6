# @package _global_
# DBC (Pearce et al. 2023): the cdp row without the contraction term (gamma 0).
defaults:
  - cdp
  - _self_
algo:
  name: dbc
loss:
  contraction_coef: 0.0
