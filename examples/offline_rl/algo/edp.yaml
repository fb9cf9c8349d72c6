# @package _global_
# EDP (Kang et al. 2023): CDP's run without the contraction term
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: edp
  family: offline
  title: EDP
  order: 4                # column of the paper's Table 1
  loss: edp
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
