# none: no contraction term, whatever the algo's gamma (no Jacobian is computed); the rest as default.yaml
defaults:
  - default
  - _self_
coef: 0.0
