"""Contraction of the diffusion sampler: Jacobians, penalties and diagnostics (paper section 3)."""
from .diagnostics import (
    action_spread,
    actor_sensitivity,
    finite_difference_sensitivity,
    lambda_profile,
    mode_statistics,
    sampler_sensitivity,
)
from .jacobian import (
    batched_jacobian,
    hutchinson_sq_frobenius,
    jacobian_x0_from_eps,
    jvp_batched,
    lambda_max_exact,
    power_iteration,
    rayleigh_quotient,
    sym_matvec,
    symmetrize,
    vjp_batched,
)
from .losses import (
    CONTRACTION_TYPES,
    DEFAULT_CONTRACTION_TYPE,
    ESTIMATORS,
    check_contraction_args,
    contraction_penalty,
    eigen_hinge,
    mean_squared_frobenius,
    penalty_times,
    shifted_frobenius,
    solver_next_time,
    step_map_hinge,
)

__all__ = [
    "CONTRACTION_TYPES", "DEFAULT_CONTRACTION_TYPE", "ESTIMATORS", "action_spread", "actor_sensitivity",
    "batched_jacobian", "check_contraction_args", "contraction_penalty", "eigen_hinge",
    "finite_difference_sensitivity", "hutchinson_sq_frobenius", "jacobian_x0_from_eps", "jvp_batched",
    "lambda_max_exact", "lambda_profile", "mean_squared_frobenius", "mode_statistics", "penalty_times",
    "power_iteration", "rayleigh_quotient", "sampler_sensitivity", "shifted_frobenius", "solver_next_time",
    "step_map_hinge", "sym_matvec", "symmetrize", "vjp_batched",
]
