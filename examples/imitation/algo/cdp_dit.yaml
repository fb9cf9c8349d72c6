# @package _global_
# CDP-DiT (paper Table 2): dbc_dit with the contraction term at the default gamma (loss.contraction_coef).
defaults:
  - dbc_dit
  - _self_
algo:
  name: cdp_dit
loss:
  contraction_coef: 0.01  # config.yaml's default gamma (dbc_dit sets 0)
