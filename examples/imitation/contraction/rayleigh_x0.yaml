# rayleigh_x0: the authors' code, eigenvalue variant: lambda_hat(J_x0_sym) after power iteration
# (the rest as default.yaml)
defaults:
  - default
  - _self_
type: rayleigh_x0
