# @package _global_
# IQL (Kostrikov et al. 2022): TorchRL's IQLLoss on a Tanh-Gaussian actor, twin Q and V (section iql), evaluated
# at the actor's deterministic sample; no diffusion sampler, so no contraction term
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: iql
  family: offline
  title: IQL
  order: 2                # column of the paper's Table 1
  loss: iql
  actor: gaussian
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
