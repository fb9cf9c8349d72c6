# DBC / CDP and the imitation baselines of the paper's Table 2:
#   python examples/imitation/dbc_cdp.py [algo=NAME] [key=value ...]
#
# The defaults are a quick demo sized for 2 CPU cores: CDP (DBC + the contraction term at every diffusion
# time) on locally generated scripted Lift demos (made on first use), a residual-MLP denoiser over a short
# action chunk executed with a receding horizon, 2500 gradient steps, a few evaluation episodes in robosuite:
# a few minutes, no network needed (measured: README.md beside this file). Keys marked "DBC:" / "DiT:" differ
# from the paper's settings for that reason (DBC: docs/method.md, 'Baseline settings'; DP / DBC-DiT: horizon 16, obs 2,
# 8 executed); sota-check/run_dbc_cdp_<task>_<obs>_<denoiser>.sh runs the paper's settings on Robomimic's
# datasets. Under torchrun the same script trains data-parallel (README.md beside this file).
#
# algo=NAME picks the row (algo/NAME.yaml, applied over this file; command-line overrides beat both):
# cdp (default: DBC residual MLP + contraction), dbc (the same, gamma 0), dbc_dit / cdp_dit (DiT over 16-step
# chunks, gamma 0 / 0.01), dp_unet / dp_dit (Diffusion Policy, Chi et al. 2023: UNet or DiT, DDPM), cdp_unet
# (dp_unet + contraction), bc_gmm (robomimic's BC with a 5-mode Gaussian-mixture head); table: README.md.
defaults:
  - _self_
  - algo: cdp             # the row: algo/<name>.yaml, which declares what it is (algo.*) and sets its gamma
  - contraction: default  # the term's form: contraction/<preset>.yaml (default, none, frobenius, eigen,
                          # frobenius_x0, rayleigh_x0), each key a torchrl_cdp.ContractionConfig field

dataset: scripted/lift    # scripted/{lift,can,square}: scripted demos generated on first use (replay_buffer.scripted_*);
                          # or the path of a robomimic HDF5 file, e.g. $ROBOMIMIC_DIR/lift/ph/low_dim_v15.hdf5
                          # (image observations: image_v15.hdf5; download: README.md beside this file)
obs: lowdim               # lowdim: robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, object (robomimic low-dim);
                          # image: agentview + robot0_eye_in_hand cameras (ResNet-18 per camera) + the proprioceptive
                          # keys; needs offscreen rendering (EGL or OSMesa) to evaluate and to generate image demos
seed: 0
resume: false             # true: continue from the newest checkpoint of this run folder (keep hydra.run.dir the same);
                          # a checkpoint file or run folder: continue that run, in its folder

env:
  name: null              # robomimic task to evaluate in (lift, can, square, transport); null: the dataset's env_args
  max_episode_steps: null # evaluation limit; null: the paper's (lift/can 400, square 500, transport 700)
  serial: true            # evaluation envs in this process (SerialEnv); false: one worker process each (ParallelEnv)

replay_buffer:
  batch_size: 256         # DBC: 512. The global batch: under torchrun each of the N processes samples batch_size / N
  obs_steps: 2            # observation history (DBC, DP: 2)
  horizon: 8              # action chunk length predicted per call (DBC MLP: 1; DP / DiT: 16)
  action_steps: 4         # actions executed per call before re-planning (DBC MLP: 1; DP / DiT: 8)
  split: null             # robomimic filter key (mask/<split>, e.g. train); null: every demo
  data_fraction: 1.0      # keep this fraction of whole demos, seeded (the paper's low-data setting: 0.1)
  action_noise: 0.0       # std of Gaussian noise added to the demo actions, clipped to their range (noisy data: 0.1)
  root: null              # folder of generated scripted datasets; null: $TORCHRL_CDP_ROBOMIMIC_PATH, else
                          # ~/.cache/torchrl_cdp/robomimic
  scripted_demos: 50      # number of successful scripted demos in a generated dataset (robomimic's ph: 200)
  scripted_seed: 0        # seed of the scripted demos (the dataset, not the training run)
  scratch_dir: null       # folder of the memory-mapped uint8 images (obs=image; one copy per process); null: the
                          # system temp dir

optim:
  gradient_steps: 2500    # the paper: 200k-500k
  lr: 1.0e-3              # DBC: 1e-3 (DiT runs: 1e-4)
  lr_schedule: cosine     # cosine: decay to 0 at gradient_steps (closed form in the step); constant
  warmup_steps: 0         # linear warm-up from 0 over this many steps

network:
  device: null            # null: cuda:<local rank> when available, else cpu
  num_threads: 1          # torch intra-op CPU threads per process; null: torch's default (2 threads on the shared
                          # 2-core machine were much slower than 1 for the offline example's small networks)
  denoiser: residual_mlp  # residual_mlp (DBC's "PearceMlp"), dit (DiT-1d over the chunk, adaLN-Zero), unet (Diffusion
                          # Policy's 1-D temporal UNet with FiLM) or dql_mlp
  hidden_dim: 256         # DBC: 512; width of residual_mlp / dql_mlp
  num_layers: 3           # layers of residual_mlp / dql_mlp
  dit:                    # DiT: d_model 384, num_layers 6, num_heads 12 (torchrl_cdp.nn.DIT_PRESETS["paper"])
    d_model: 64
    num_layers: 2
    num_heads: 4
  unet:                   # Diffusion Policy: down_dims 256/512/1024, step_embed_dim 256 (torchrl_cdp.nn.UNET_PRESETS["paper"]);
    down_dims: [32, 64, 128]  # the horizon must be a multiple of 2 ** (levels - 1)
    kernel_size: 5
    n_groups: 8
    step_embed_dim: 32
  image_width: 0.25       # obs=image: channel multiplier of each camera's ResNet-18 (the paper: 1.0, 11M parameters)
  image_features: 64      # obs=image: features per camera (spatial-softmax keypoints -> linear)
  crop_size: 76           # obs=image: random crop in training, centre crop at evaluation (84-pixel images)
  prediction: epsilon     # the denoiser predicts the noise (DBC) or the clean action ("sample")
  schedule: linear        # VP schedule: linear or cosine
  solver: dpmsolver++_2m  # dpmsolver++_2m (the paper), ddim, ddpm or euler; continuous time, so the 50 training
                          # diffusion steps of DBC / CleanDiffuser have no counterpart here (DP rows: ddpm)
  num_steps: 15           # solver steps (the paper: 15; DP rows: 100)
  time_spacing: logsnr    # solver time grid: logsnr (uniform in log-SNR, DPM-Solver's) or uniform in t (DP rows: DDPM's)
  num_extra_steps: 8      # DBC's Diffusion-X: extra denoising steps at the smallest noise level (DBC: 8; 0: off)
  sampling_temperature: 1.0  # scale of the initial noise at evaluation

gmm:                      # algo=bc_gmm: robomimic's BC-GMM head (torchrl_cdp.modules.gmm.make_gmm_actor)
  num_modes: 5            # mixture components (robomimic: 5)
  hidden_dim: 256         # MLP width (robomimic: 1024)
  num_layers: 2           # MLP layers (robomimic: 2)
  min_std: 1.0e-4         # floor of the softplus standard deviations (robomimic: 1e-4)
  low_noise_eval: true    # acting: each mode's std shrunk to a tiny value, so a mode's mean is played (robomimic)

loss:
  time_distribution: uniform  # diffusion times of the loss (torchrl_cdp.diffusion.training_times): uniform, power:k,
                          # logsnr, lognormal:m,s (the toy's recipe, docs/recipe.md; not measured on these tasks)
  loss_weighting: none    # none or min_snr:g
  ema_decay: 0.995        # the evaluated policy is an EMA of the actor (DBC: 0.995)
  ema_every: 1            # update the EMA every this many steps ...
  ema_start: 500          # ... and before this step it follows the actor

compile:
  networks: false         # torch.compile the diffusion actor's backbone (training and the EMA actor's sampler; the
                          # contraction term's double backward stays eager): 1.19x on the UNet's step without the
                          # term, 1.03-1.10x on the residual-MLP step at lift (docs/benchmarks.md, "Compiled
                          # networks"), nothing measurable end to end on cdp_unet (docs/examples.md); each new
                          # batch shape compiles once (seconds to a minute); DDPM rows sample eagerly

logger:
  backend: csv            # csv (run folder/logs), tensorboard, wandb, or "" for none
  project_name: torchrl_cdp
  group_name: null
  exp_name: null          # null: <algo>_<dataset>_<obs>_seed<seed>
  mode: online            # wandb mode: online, offline or disabled
  log_interval: 100       # training metrics: means over this many steps (and over the processes)
  eval_iter: 1250         # evaluate every this many steps, and at the end; the paper: every 20k
  eval_episodes: 10       # episodes per evaluation, split over the processes (the paper: 50); 0: no evaluation
  eval_envs: 5            # episodes run side by side per process (one batch through the policy)
  diagnostic_states: 16   # dataset windows whose sampler sensitivity |d a0 / d a1| is measured per evaluation
                          # (diffusion algos; bc_gmm has no sampler); 0: off
  checkpoint_interval: 1250  # also at the end
  keep_checkpoints: 2
  progress_bar: true

hydra:
  job:
    chdir: false
  run:
    dir: outputs/dbc_cdp/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/dbc_cdp/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
