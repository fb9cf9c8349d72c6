"""Contraction of the diffusion sampler: Jacobians, penalties and diagnostics (paper section 3)."""
from .diagnostics import (
    SOLVER_SWAP_GRID,
    action_spread,
    actor_sensitivity,
    evaluate_solver_swap,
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
from .config import AMORTISE_MODES, DEFAULT_CONTRACTION_TYPE, ESTIMATORS, ContractionConfig
from .losses import (
    CONTRACTION_TYPES,
    PENALTIES,
    SAMPLER_PENALTIES,
    STEP_MAP_TYPES,
    PenaltyInputs,
    chain_hinge,
    contraction_penalty,
    eigen_hinge,
    mean_squared_frobenius,
    penalty_times,
    register_penalty,
    shifted_frobenius,
    spectral_norm,
    step_map_hinge,
)

__all__ = [
    "AMORTISE_MODES", "CONTRACTION_TYPES", "ContractionConfig", "DEFAULT_CONTRACTION_TYPE", "ESTIMATORS", "PENALTIES", "SAMPLER_PENALTIES", "PenaltyInputs",
    "SOLVER_SWAP_GRID", "STEP_MAP_TYPES", "action_spread", "evaluate_solver_swap", "actor_sensitivity", "chain_hinge", "register_penalty", "spectral_norm",
    "batched_jacobian", "contraction_penalty", "eigen_hinge",
    "finite_difference_sensitivity", "hutchinson_sq_frobenius", "jacobian_x0_from_eps", "jvp_batched",
    "lambda_max_exact", "lambda_profile", "mean_squared_frobenius", "mode_statistics", "penalty_times",
    "power_iteration", "rayleigh_quotient", "sampler_sensitivity", "shifted_frobenius",
    "step_map_hinge", "sym_matvec", "symmetrize", "vjp_batched",
]
