# @package _global_
# FQL (flow Q-learning, Park, Li and Levine 2025), a row beyond the paper: TorchRL's FQLLoss (needs torchrl>=0.15)
# on a flow-matching behaviour policy, a one-step policy distilled from it while it maximises Q, and two critics
# (torchrl_cdp.modules.offline_baselines.make_fql_loss); evaluated with the one-step policy (make_fql_policy). No
# diffusion sampler, so no contraction term. What FQL shares with the other rows already matches its paper:
# replay_buffer.batch_size 256, loss.gamma 0.99, loss.ema_decay 0.995 (FQL's tau 0.005 for the target critics).
# Learning rates: optim.actor_lr (flow and one-step policy) and optim.critic_lr, held constant as in FQL (FQL: 3e-4).
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: fql
  family: offline
  title: FQL
  order: 7                # beyond the paper's Table 1, after its six columns
  loss: fql
  actor: flow
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
fql:
  hidden_dim: 256           # flow velocity and one-step networks: num_layers x hidden_dim GELU MLPs. FQL: 4 x 512;
                            # halved for the 2-core demo (as network.hidden_dim): 512 makes a step about 2.5x slower
  num_layers: 4
  critic_hidden_dim: 256    # each critic: make_qvalue_network, LayerNorm + Mish (FQL: 4 x 512, LayerNorm + GELU)
  critic_num_layers: 4
  num_qvalue_nets: 2
  flow_steps: 10            # Euler steps of the flow (FQL: 10)
  alpha: 10.0               # distillation weight, FQL's one per-domain knob: D4RL AntMaze umaze / medium 10, large 3;
                            # Adroit 3000-30000 (with q_aggregation=min); OGBench antmaze 10, humanoidmaze 30,
                            # cube / scene 300, puzzle 1000. PointMaze and Kitchen are not in the paper: AntMaze's 10
  q_aggregation: mean       # the critics' TD target over the ensemble: mean (FQL's default) or min (clipped double Q,
                            # FQL on Adroit and OGBench antmaze)
  normalize_q_loss: false   # true divides the Q term by the batch's mean |Q|, so alpha does not depend on the reward
                            # scale (FQL's authors advise it for new tasks; the paper ran without)
