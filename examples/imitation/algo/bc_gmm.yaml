# @package _global_
# BC-GMM (paper Table 2): robomimic's BC baseline with a Gaussian-mixture head (gmm: 5 modes, min std 1e-4, low-noise
# evaluation; robomimic's MLP 1024 x 2), trained by TorchRL's BCLoss (negative log-likelihood of the demo action).
# robomimic's BC sees the current observation only and plays one action per call; Adam with a constant lr 1e-4 and
# no EMA of the weights (the evaluated copy follows the trained one). No diffusion sampler: gamma must be 0.
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: bc_gmm
  family: imitation
  title: BC-GMM
  order: 1                # column of the paper's Table 2 (then the MLP pair)
  loss: bc
  actor: gmm
  uses_contraction: false
  baseline: null
replay_buffer:
  obs_steps: 1
  horizon: 1
  action_steps: 1
optim:
  lr: 1.0e-4
  lr_schedule: constant
contraction:
  coef: 0.0
loss:
  ema_decay: 0.0
