# @package _global_
# CDP (the default): DBC's residual-MLP denoiser with the contraction term, gamma = loss.contraction_coef (0.01);
# the base config.yaml is this row (an 8-step chunk, 4 executed, on CPU; DBC's MLP: 1 and 1).
# Paper Table 2: the MLP counterpart of CDP-DiT / CDP-Unet (the project's CPU default).
algo:
  name: cdp
