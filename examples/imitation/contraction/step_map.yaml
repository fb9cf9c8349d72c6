# step_map (the default until the contraction study): a hinge on the largest eigenvalue of the symmetric part
# of the Jacobian of a step the actor's sampler takes, 0 while every step contracts by more than beta; the rest as
# default.yaml
defaults:
  - default
  - _self_
type: step_map
