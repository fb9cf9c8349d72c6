dataset: pointmaze/umaze
seed: 0
resume: false
env:
  name: null
  max_episode_steps: null
  serial: true
replay_buffer:
  batch_size: 256
  data_fraction: 1.0
  action_noise: 0.1
  reward_scaling: auto
  root: null
  pointmaze_steps: 100000
  pointmaze_reference_episodes: 100
optim:
  gradient_steps: 20000
  actor_lr: 0.003
  critic_lr: 0.001
network:
  device: null
  num_threads: 1
  hidden_dim: 128
  num_layers: 3
  critic_hidden_dim: 128
  prediction: sample
  schedule: linear
  beta_max: 20.0
  solver: dpmsolver++_2m
  num_steps: 15
  time_spacing: logsnr
  num_candidates: 50
  weight_temperature: 300.0
  selection_start: 10000
  sampling_temperature: 0.5
loss:
  action_approximation: true
  time_distribution: uniform
  loss_weighting: none
  eta: 0.1
  gamma: 0.99
  max_q_backup: false
  ema_decay: 0.995
  ema_every: 1
  ema_start: 1000
logger:
  backend: csv
  project_name: torchrl_cdp
  group_name: null
  exp_name: null
  mode: online
  log_interval: 100
  eval_iter: 1000
  eval_episodes: 10
  eval_envs: 10
  diagnostic_states: 16
  checkpoint_interval: 1000
  keep_checkpoints: 2
  progress_bar: false
bc:
  hidden_dim: 256
  num_layers: 2
iql:
  hidden_dim: 256
  num_layers: 2
  expectile: 0.7
  temperature: 3.0
  loss_function: l2
idql:
  expectile: 0.7
  temperature: 3.0
  num_candidates: 32
  weighting: expectile
  value_hidden_dim: 128
  value_num_layers: 2
compile:
  compile: false
  compile_mode: null
  cudagraphs: false
  networks: true
algo:
  name: edp
  family: offline
  title: EDP
  order: 4
  loss: edp
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
  type: frobenius_x0
  threshold: 0.1
  num_power_iterations: 3
  time_fraction: 0.1
  batch_size: null
  estimator: auto
  num_probes: 1
  every: 1
  amortise: weight
