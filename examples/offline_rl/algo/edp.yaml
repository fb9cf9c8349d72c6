# @package _global_
# EDP (Kang et al. 2023): CDP's run without the contraction term
algo:
  name: edp
loss:
  contraction_coef: 0.0
