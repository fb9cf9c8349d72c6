# @package _global_
# IDQL (Hansen-Estruch et al. 2023): IQL critic and V (idql.expectile), diffusion actor by behaviour cloning
# (epsilon prediction, 5 DDPM steps on the "vp" schedule, as Diffusion-QL), actions resampled among
# idql.num_candidates with idql.weighting weights from the critic, sampled from unscaled noise
algo:
  name: idql
loss:
  contraction_coef: 0.0
network:
  prediction: epsilon
  beta_max: 10.0
  solver: ddpm
  num_steps: 5
  time_spacing: uniform
  sampling_temperature: 1.0
