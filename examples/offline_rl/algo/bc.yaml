# @package _global_
# BC: TorchRL's BCLoss (MSE) on a deterministic tanh MLP (section bc), evaluated as it is; no diffusion
# sampler, so no contraction term
algo:
  name: bc
loss:
  contraction_coef: 0.0
