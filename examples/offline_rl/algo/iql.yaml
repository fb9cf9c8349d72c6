# @package _global_
# IQL (Kostrikov et al. 2022): TorchRL's IQLLoss on a Tanh-Gaussian actor, twin Q and V (section iql), evaluated
# at the actor's deterministic sample; no diffusion sampler, so no contraction term
algo:
  name: iql
loss:
  contraction_coef: 0.0
