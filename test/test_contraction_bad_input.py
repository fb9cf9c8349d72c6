"""Bad input to the contraction penalty and Jacobian helpers: the cells of row **contraction** of
docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from torchrl_cdp import DBCLoss
from torchrl_cdp.contraction import (
    STEP_MAP_TYPES,
    ContractionConfig,
    batched_jacobian,
    contraction_penalty,
    penalty_times,
)

from _bad_input import ACT, NAN, SCHED, _actor


# === contraction losses and Jacobian helpers ======================================================

def _step(contraction_type, t):
    """A DDIM step's coefficients for the step-map penalties (which bound the sampler's own steps)."""
    if contraction_type not in STEP_MAP_TYPES:
        return {}
    from torchrl_cdp.diffusion import step_map_coefficients

    a, b = step_map_coefficients(SCHED, t, 0.7 * t)
    return {"step_a": a, "step_b": b}


def _eps_net():
    torch.manual_seed(2)
    return nn.Sequential(nn.Linear(ACT, 8), nn.Tanh(), nn.Linear(8, ACT))


@pytest.mark.parametrize("case", ["1-D action", "3-D action", "t length", "jacobian 1-D"])
def test_contraction_shape(case):
    net, t = _eps_net(), torch.rand(8) * 0.9 + 0.05
    if case == "1-D action":
        with pytest.raises(ValueError, match=r"noisy_action must be a \[B, d\] tensor .* got \(2,\)"):
            contraction_penalty(net, torch.randn(ACT), t, SCHED)
    elif case == "3-D action":
        with pytest.raises(ValueError, match=r"noisy_action must be a \[B, d\] tensor \(flatten action chunks"):
            contraction_penalty(net, torch.randn(8, 2, ACT), t, SCHED)
    elif case == "t length":
        with pytest.raises(ValueError, match=r"t must hold one time or one per sample \(8\), got shape \(3,\)"):
            contraction_penalty(net, torch.randn(8, ACT), torch.rand(3), SCHED, ContractionConfig(type="frobenius"))
    else:
        with pytest.raises(ValueError, match=r"x must be a batch of vectors \[B, d\], got shape \(2,\)"):
            batched_jacobian(net, torch.randn(ACT))


@pytest.mark.parametrize("case", ["contraction_type", "estimator", "jacobian mode", "DBCLoss"])
def test_contraction_key(case):
    x, t = torch.randn(4, ACT), torch.rand(4) * 0.9 + 0.05
    with pytest.raises(ValueError, match=r"unknown contraction type|unknown contraction estimator|mode must be"):
        if case == "contraction_type":
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(type="spectral"))
        elif case == "estimator":
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(estimator="approx"))
        elif case == "jacobian mode":
            batched_jacobian(_eps_net(), x, mode="central")
        else:
            DBCLoss(_actor(), contraction=dict(coef=1.0, type="spectral"))


@pytest.mark.parametrize("case", ["penalty", "jacobian"])
def test_contraction_dtype(case):
    x = torch.ones(4, ACT, dtype=torch.long)
    with pytest.raises(ValueError, match="must be a floating-point tensor, got dtype torch.int64"):
        if case == "penalty":
            contraction_penalty(_eps_net(), x, torch.full((4,), 0.5), SCHED)
        else:
            batched_jacobian(_eps_net(), x)


@pytest.mark.parametrize("case, contraction_type", [
    ("nan action", "step_map"), ("nan action", "frobenius"), ("nan action", "eigen"),
    # t enters through alpha, sigma and the step size (frobenius on J_eps sees t only inside eps_fn)
    ("nan t", "step_map"), ("nan t", "frobenius_x0"), ("nan t", "eigen"),
])
def test_contraction_nan(case, contraction_type):
    x, t = torch.randn(4, ACT), torch.full((4,), 0.5)
    if case == "nan action":
        x[0] = NAN
    else:
        t[0] = NAN
    loss, lam = contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(type=contraction_type),
                                    **_step(contraction_type, t))
    assert torch.isnan(loss[0]) and torch.isfinite(loss[1:]).all()  # propagated per sample, not checked


@pytest.mark.parametrize("case", ["threshold -1", "threshold nan", "num_power_iterations 0", "num_probes 0",
                                  "time_fraction 0", "contraction_coef -1", "t = 0"])
def test_contraction_range(case):
    x, t = torch.randn(4, ACT), torch.full((4,), 0.5)
    kwargs = {"threshold -1": dict(threshold=-1.0), "threshold nan": dict(threshold=NAN),
              "num_power_iterations 0": dict(num_power_iterations=0), "num_probes 0": dict(num_probes=0)}
    if case in kwargs:
        with pytest.raises(ValueError, match=r"contraction threshold must be >= 0|num_power_iterations must be >= 1|"
                                             r"num_probes must be >= 1"):
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(**kwargs[case]))
    elif case == "time_fraction 0":
        with pytest.raises(ValueError, match=r"contraction time_fraction must be in \(0, 1\], got 0.0"):
            penalty_times(t, 0.0, SCHED.t_eps)
    elif case == "contraction_coef -1":
        with pytest.raises(ValueError, match="contraction coef must be >= 0, got -1.0"):
            DBCLoss(_actor(), contraction=dict(coef=-1.0))
    else:  # not checked (it would synchronise): t = 0 is outside (0, 1] and gives NaN
        loss, _ = contraction_penalty(_eps_net(), x, torch.zeros(4), SCHED, ContractionConfig(type="step_map"),
                                      **_step("step_map", torch.zeros(4)))
        assert torch.isnan(loss).all()


@pytest.mark.parametrize("contraction_type", ["step_map", "frobenius", "eigen", "rayleigh_x0"])
def test_contraction_empty(contraction_type):
    loss, lam = contraction_penalty(_eps_net(), torch.zeros(0, ACT), torch.zeros(0), SCHED,
                                    ContractionConfig(type=contraction_type), **_step(contraction_type, torch.zeros(0)))
    assert loss.shape == (0,) and lam.shape == (0,)
