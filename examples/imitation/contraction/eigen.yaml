# eigen: the paper's eigenvalue form, max(-beta, lambda_hat(J_eps_sym) + f(t)/h(t)) by power iteration
# (the rest as default.yaml)
defaults:
  - default
  - _self_
type: eigen
