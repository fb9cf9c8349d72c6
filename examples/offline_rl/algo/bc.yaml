# @package _global_
# BC: TorchRL's BCLoss (MSE) on a deterministic tanh MLP (section bc), evaluated as it is; no diffusion
# sampler, so no contraction term
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: bc
  family: offline
  title: BC
  order: 1                # column of the paper's Table 1
  loss: bc
  actor: deterministic
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
