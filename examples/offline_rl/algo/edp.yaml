# @package _global_
# EDP (Kang et al. 2023): CDP's run without the contraction term
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: edp
  family: offline
  title: EDP
  order: 4                # column of the paper's Table 1
  loss: edp
  actor: diffusion
  uses_contraction: false
  baseline: null
contraction:
  coef: 0.0
optim:
  actor_lr: 3.0e-3        # the CPU demo's recipe (docs/recipe.md, "Offline"): UMaze 83 / 82 (CDP / EDP, 3 seeds) at 3000
                          # steps against 60 with 1e-3; EDP's own 3e-4 is what sota-check runs
