# @package _global_
# CDP (the default): EDP + the contraction term (gamma 0.1 here; sota-check: paper Table 6's gamma per task)
algo:                     # what the row is (torchrl_cdp.runs.AlgoSpec)
  name: cdp
  family: offline
  title: CDP
  order: 6                # column of the paper's Table 1
  loss: edp
  actor: diffusion
  uses_contraction: true
  baseline: edp
contraction:
  coef: 0.1
optim:
  actor_lr: 3.0e-3        # the CPU demo's recipe (docs/recipe.md, "Offline"): UMaze 83 / 82 (CDP / EDP, 3 seeds) at 3000
                          # steps against 60 with 1e-3; EDP's own 3e-4 is what sota-check runs
