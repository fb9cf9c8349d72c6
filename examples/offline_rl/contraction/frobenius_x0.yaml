# frobenius_x0: the authors' code, mean((J_x0_sym + beta I)^2) on the predicted clean action; the rest as default.yaml
defaults:
  - default
  - _self_
type: frobenius_x0
