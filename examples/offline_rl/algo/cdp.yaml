# @package _global_
# CDP (the default): EDP + the contraction term (gamma 0.1 here; sota-check: paper Table 6's gamma per task)
algo:
  name: cdp
loss:
  contraction_coef: 0.1
