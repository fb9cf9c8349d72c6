"""Bad input to the samplers: the cells of row **samplers** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import re

import pytest
import torch

from torchrl_cdp.diffusion import SAMPLERS, get_sampler

from _bad_input import ACT, NAN, SCHED


# === samplers =====================================================================================

def _x0_fn(x, t):
    return torch.zeros_like(x) + 0.5  # a point mass at 0.5


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
@pytest.mark.parametrize("case", ["2-D grid", "1-entry grid"])
def test_samplers_shape(case, solver):
    ts = SCHED.time_grid(5)
    ts, shape = (ts.reshape(2, 3), "(2, 3)") if case == "2-D grid" else (ts[:1], "(1,)")
    with pytest.raises(ValueError, match=re.escape(f"ts must be a 1-D time grid of at least 2 times (one solver step), "
                                                   f"got shape {shape}")):
        get_sampler(solver)(_x0_fn, torch.randn(4, ACT), ts, SCHED)


def test_samplers_key():
    with pytest.raises(ValueError, match=r"unknown solver 'rk4'; expected one of \['ddim', 'ddpm', 'dpmsolver\+\+_2m', "
                                         r"'euler'\]"):
        get_sampler("rk4")


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_dtype(solver):
    # the latent's dtype wins: a float64 latent on a float32 grid is sampled in float64
    z = torch.randn(4, ACT, dtype=torch.float64)
    kwargs = {"noise": False} if solver == "ddpm" else {}
    out = get_sampler(solver)(_x0_fn, z, SCHED.time_grid(5), SCHED, **kwargs)
    ref = get_sampler(solver)(_x0_fn, z.float(), SCHED.time_grid(5), SCHED, **kwargs)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.float(), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_nan(solver):
    z = torch.randn(4, ACT)
    z[0, 0] = NAN
    out = get_sampler(solver)(lambda x, t: 0.5 * x, z, SCHED.time_grid(5), SCHED)
    assert torch.isnan(out[0]).any() and torch.isfinite(out[1:]).all()  # propagated, not checked


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
@pytest.mark.parametrize("case", ["increasing grid", "grid ends at t = 0"])
def test_samplers_range(case, solver):
    ts = SCHED.time_grid(5).flip(0) if case == "increasing grid" else torch.linspace(1.0, 0.0, 6)
    with pytest.raises(ValueError, match=re.escape("ts must decrease strictly from t_max to a t_end > 0")):
        get_sampler(solver)(_x0_fn, torch.randn(4, ACT), ts, SCHED)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_empty(solver):
    assert get_sampler(solver)(_x0_fn, torch.zeros(0, ACT), SCHED.time_grid(5), SCHED).shape == (0, ACT)
