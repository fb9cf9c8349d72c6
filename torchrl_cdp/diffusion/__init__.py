"""Diffusion engine: VP schedules in continuous time and reverse-process samplers."""
from .samplers import (
    SAMPLERS,
    STEP_COEFFICIENTS,
    SamplerTrajectory,
    clipped,
    diffusion_x_steps,
    eps_from_x0,
    get_sampler,
    sample_ddim,
    sample_ddpm,
    sample_dpmsolver_2m,
    sample_euler,
    solver_step_coefficients,
    step_map_coefficients,
    x0_from_eps,
)
from .schedules import SCHEDULES, CosineVPSchedule, LinearVPSchedule, VPSchedule, make_schedule

__all__ = [
    "SAMPLERS", "SCHEDULES", "STEP_COEFFICIENTS", "CosineVPSchedule", "LinearVPSchedule", "SamplerTrajectory", "VPSchedule",
    "clipped", "diffusion_x_steps", "eps_from_x0", "get_sampler", "make_schedule", "sample_ddim",
    "sample_ddpm", "sample_dpmsolver_2m", "sample_euler", "solver_step_coefficients", "step_map_coefficients", "x0_from_eps",
]
