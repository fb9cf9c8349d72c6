# @package _global_
# CDP-Unet (paper Table 2): dp_unet with the contraction term at the default gamma (loss.contraction_coef).
defaults:
  - dp_unet
  - _self_
algo:
  name: cdp_unet
loss:
  contraction_coef: 0.01  # config.yaml's default gamma (dp_unet sets 0)
