# The contraction term's form: torchrl_cdp.ContractionConfig's fields (docs/examples.md, "The contraction
# group"); gamma (coef) is the algo's (algo/*.yaml), or contraction.coef=... on the command line.
# default: the package's default penalty, frobenius_x0 (the authors' form): mean((J_x0_sym + beta I)^2) on the
# predicted clean action (docs/method.md, "The default loss"; step_map.yaml: the previous default).
type: frobenius_x0
threshold: 0.1            # beta
num_power_iterations: 3
time_fraction: 0.1        # the late 10% of diffusion time, as offline (the authors' imitation code: 1.0, every
                          # time; on scripted PickPlaceCan that cost fit and success: docs/results.md)
batch_size: 64            # penalise this many samples per batch (cost control on CPU); null: all (the paper)
estimator: auto           # auto (exact Jacobians up to 16 action dims, else matrix-free), exact or matrix_free
num_probes: 1             # Hutchinson probes of the matrix-free Frobenius estimators
every: 1                  # amortise: the term on one training step in this many, weighted by it (lazy
                          # regularisation; docs/benchmarks.md: its cost); 1: every step (the paper)
amortise: weight          # every > 1: weight (the term once in `every` steps, `every` times larger) or reuse
                          # (its gradient computed once in `every` steps and added on each of them)
