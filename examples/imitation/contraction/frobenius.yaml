# frobenius: the paper's Frobenius form, ||J_eps_sym + beta I||_F; the rest as default.yaml
defaults:
  - default
  - _self_
type: frobenius
