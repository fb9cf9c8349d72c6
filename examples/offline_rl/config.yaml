# Offline RL on TorchRL, every row of the paper's Table 1:
#   python examples/offline_rl/edp_cdp.py [algo=NAME] [key=value ...]
#
# algo= picks the algorithm (algo/<name>.yaml, which sets what the row needs over this file; command-line
# overrides beat both): cdp (default: EDP + the contraction term, gamma 0.1), edp (gamma 0), dql (Diffusion-QL),
# idql, iql, bc. Each algorithm's own knobs live in its section below (bc, iql, idql) whatever the algo, so a
# sweep can pass e.g. iql.expectile=0.9. The defaults are a quick demo sized for 2 CPU cores: a local PointMaze
# UMaze dataset (generated on first use, about 20 s), 3000 gradient steps with 128-wide diffusion networks,
# evaluated every 1000 steps: a few minutes, no network needed (measured: README.md beside this file). Keys
# marked "EDP:" differ from EDP's setting for that reason; the paper's tasks run EDP's settings from
# sota-check/run_edp_cdp_<task>.sh (200k steps, eval every 20k; ALGOS=... adds the baselines). A new row (e.g.
# TorchRL's FQL): an algo/<name>.yaml declaring algo.* (its algo.loss names a builder in edp_cdp.py's BUILDERS) and
# its own knobs in a section of this file, as bc, iql and idql have.

defaults:
  - _self_
  - algo: cdp             # the row: algo/<name>.yaml, which declares what it is (algo.*) and sets its gamma
  - contraction: default  # the term's form: contraction/<preset>.yaml (default, none, frobenius, eigen,
                          # frobenius_x0, rayleigh_x0), each key a torchrl_cdp.ContractionConfig field

dataset: pointmaze/umaze  # pointmaze/{umaze,medium,large}: local dataset made on first use (replay_buffer.pointmaze_*);
                          # a Minari id (D4RL/kitchen/complete-v2, D4RL/antmaze/medium-play-v1: `minari download <id>`);
                          # or the path of a D4RL .hdf5 file (set env.name too, e.g. env.name=Hopper-v5)
seed: 0
resume: false             # true: continue from the newest checkpoint of this run folder (keep hydra.run.dir the same);
                          # a checkpoint file or run folder: continue that run, in its folder

env:
  name: null              # gymnasium env id to evaluate in; null: the Minari dataset's own (eval) env; needed with a .hdf5 file
  max_episode_steps: null # evaluation horizon; null: the env's (PointMaze UMaze 300, Kitchen 280, MuJoCo and AntMaze 1000)
  serial: true            # run the evaluation envs in this process (SerialEnv); false: one worker process each (ParallelEnv)

replay_buffer:
  batch_size: 256
  data_fraction: 1.0      # keep this fraction of whole episodes, seeded (the paper's low-data settings: 0.4, 0.05)
  action_noise: 0.0       # std of N(0, std^2) noise added to the dataset actions, clipped to the action bounds (noisy-data setting)
  reward_scaling: auto    # auto: from the dataset name (MuJoCo r*1000/(max-min return), AntMaze r-1, Kitchen/PointMaze raw); null: raw
  root: null              # Minari datasets folder; null: $MINARI_DATASETS_PATH, else ~/.minari/datasets
  pointmaze_steps: 100000 # size of a generated pointmaze/* dataset (D4RL's maze2d has 1M)
  pointmaze_reference_episodes: 100  # episodes averaged for its reference scores (random / expert policy)

optim:
  gradient_steps: 3000
  actor_lr: 1.0e-3        # EDP: 3e-4; the actor of every algo, decaying with a cosine to 0 at gradient_steps;
                          # algo=cdp, algo=edp and algo=idql set 3e-3 (docs/recipe.md: the CPU demo converges faster)
  critic_lr: 1.0e-3       # EDP: 3e-4; Q (and V of iql, idql); decays as the actor's for EDP / DQL, constant for the
                          # IQL critics (iql, idql), as in IQL

network:
  device: null            # null: cuda:0 when available, else cpu
  num_threads: 1          # torch intra-op CPU threads; null: torch's default. These networks are small: on a shared
                          # 2-core machine 2 threads ran 15x slower than 1 (thread pools fighting over the cores)
  hidden_dim: 128         # EDP: 256; denoiser: Diffusion-QL MLP, num_layers x hidden_dim Mish layers
  num_layers: 3
  critic_hidden_dim: 128  # EDP: 256; twin Q: 3 x (Linear, LayerNorm, Mish)
  prediction: sample      # the denoiser predicts the clean action (EDP) or the noise ("epsilon")
  schedule: linear        # VP schedule: linear or cosine
  beta_max: 20.0          # the linear schedule's beta at t = 1 (Diffusion-QL's and IDQL's "vp" schedule: 10)
  solver: dpmsolver++_2m  # dpmsolver++_2m, ddim (EDP on AntMaze), ddpm (Diffusion-QL, IDQL) or euler
  num_steps: 15           # solver steps (Diffusion-QL, IDQL: 5)
  time_spacing: logsnr    # solver time grid: logsnr (uniform in log-SNR) or uniform in t (Diffusion-QL's T steps)
  num_candidates: 50      # evaluation policy: actions drawn per state (EDP: 50, AntMaze 200) ...
  weight_temperature: 300.0  # ... one kept with probability softmax(weight_temperature * min Q) (EDP: MuJoCo 300, Kitchen 5)
  selection_start: 10000  # ... but only once the critic has trained this many steps; before, the actor's own sample
                          # (docs/recipe.md: at <= 3000 steps Q-selection scored 8-24 points below it on UMaze)
  sampling_temperature: 0.5  # scale of the initial noise at evaluation (EDP: 0.5); training samples with 1

loss:
  action_approximation: true  # the actor's Q term on a one-step a0 from a noised dataset action (EDP); false: on
                              # the whole sampling chain, differentiated through every step (Diffusion-QL)
  time_distribution: uniform  # diffusion times of the actor's loss (torchrl_cdp.diffusion.training_times): uniform,
                          # power:k, logsnr, lognormal:m,s; docs/recipe.md: lognormal cost 15-20 points with "sample"
  loss_weighting: none    # none or min_snr:g
  eta: 0.1                # weight of the Q term (EDP: MuJoCo 1, AntMaze medium play/diverse 2/3, Kitchen 0.005);
                          # small here: in 3000 steps the sparse-reward critic is still far from trained
  gamma: 0.99             # discount
  max_q_backup: false     # AntMaze: V' = max over 10 sampled next actions
  ema_decay: 0.995        # target critic of every algo that has one, and the EMA actor (the policy) of the diffusion ones
  ema_every: 1            # EDP: 5; update the targets every this many steps ...
  ema_start: 1000         # ... and before this step the target actor follows the actor (Diffusion-QL)

logger:
  backend: csv            # csv (run folder/logs), tensorboard, wandb, or "" for none
  project_name: torchrl_cdp
  group_name: null
  exp_name: null          # null: <algo.name>_<dataset>_seed<seed>
  mode: online            # wandb mode: online, offline or disabled
  log_interval: 100       # training metrics: means over this many steps
  eval_iter: 1000         # evaluate every this many steps, and at the end
  eval_episodes: 10       # EDP: 50 (150 in CleanDiffuser)
  eval_envs: 10           # episodes run side by side (one batch through the policy)
  diagnostic_states: 16   # dataset states whose sampler sensitivity |d a0 / d a1| is measured at each evaluation; 0: off
                          # (diffusion algos only: bc and iql have no sampler)
  checkpoint_interval: 1000  # also at the end
  keep_checkpoints: 2
  progress_bar: true

# --- the baselines' own knobs (read only by their algo) ---
bc:                       # BC: deterministic MLP, tanh to the action bounds, MSE to the dataset actions
  hidden_dim: 256         # 2 x 256 ReLU (the D4RL BC baseline); lr: optim.actor_lr
  num_layers: 2
iql:                      # IQL (Kostrikov et al. 2022, appendix B): expectile V, TD Q, advantage-weighted
                          # Tanh-Gaussian actor
  hidden_dim: 256         # actor (ReLU), twin Q (make_qvalue_network: LayerNorm + Mish) and V (ReLU): num_layers x 256
  num_layers: 2
  expectile: 0.7          # tau: MuJoCo 0.7, AntMaze 0.9, Kitchen 0.7
  temperature: 3.0        # beta, inverse temperature of exp(beta * (Q - V)): MuJoCo 3, AntMaze 10, Kitchen 0.5
  loss_function: l2       # distance of Q to its TD target: l2 (IQL), l1 or smooth_l1
idql:                     # IDQL (Hansen-Estruch et al. 2023): IQL's critic and V, a diffusion actor (network.*) by
                          # behaviour cloning, actions resampled among candidates with weights from the critic
  expectile: 0.7          # tau of V (MuJoCo 0.7, AntMaze 0.9), and of the expectile weights at evaluation
  temperature: 3.0        # weighting=softmax: probabilities softmax(temperature * (Q - V))
  num_candidates: 32      # actions drawn per state at evaluation (IDQL: 32 locomotion, 128 AntMaze)
  weighting: expectile    # expectile (IDQL's |tau - 1(Q < V)| weights), softmax, or greedy (argmax Q)
  value_hidden_dim: 128   # EDP demo's width (IDQL / IQL: 256); Q is network.critic_hidden_dim wide, as EDP's
  value_num_layers: 2

compile:
  compile: false          # torch.compile the update step; only with contraction.coef=0: the contraction term
                          # needs double backward, which torch.compile does not support
  compile_mode: null      # null: "reduce-overhead", or "default" with cudagraphs (as TorchRL's sota-implementations)
  cudagraphs: false       # CUDA graphs (tensordict.nn.CudaGraphModule), CUDA only
  networks: false         # torch.compile the networks only (the actor's backbone, the Q ensemble), not the update:
                          # works with the contraction term, which runs the eager backbone; measured in
                          # docs/benchmarks.md ("Compiled networks"); each new batch shape compiles once (seconds)

hydra:
  job:
    chdir: false
  run:
    dir: outputs/edp_cdp/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/edp_cdp/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
