# @package _global_
# CDP (the default): DBC's residual-MLP denoiser with the contraction term, gamma = contraction.coef (0.01);
# the base config.yaml is this row (an 8-step chunk, 4 executed, on CPU; DBC's MLP: 1 and 1).
# Paper Table 2: the MLP counterpart of CDP-DiT / CDP-Unet (the project's CPU default).
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec; every field, not inherited)
  name: cdp
  family: imitation
  title: CDP
  order: 8                # column of the paper's Table 2 (then the MLP pair)
  loss: dbc
  actor: diffusion
  uses_contraction: true
  baseline: dbc
contraction:
  coef: 0.01              # gamma. The paper's Table 5: low-dim lift/can/square/transport 0.01/0.1/1.0/0.1,
                          # image lift/can 0.01/0.001
optim:
  lr: 3.0e-3              # the CPU demo's recipe (docs/recipe.md, "Imitation"): scripted PickPlaceCan DBC 0.53 / CDP 0.52
                          # (3 seeds, 2500 steps) against 0.18 / 0.25 with DBC's 1e-3; sota-check runs 1e-3
