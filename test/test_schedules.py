"""VP schedules against their closed forms (docs/method.md, 'The diffusion core') and finite differences, in float64."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_cdp.diffusion import CosineVPSchedule, LinearVPSchedule, make_schedule




SCHEDULE_NAMES = ["linear", "cosine"]
F64 = torch.float64


def _times(sched, n=201):
    # interior grid of the schedule's range, away from the ends so central differences stay inside it
    return torch.linspace(sched.t_eps + 1e-3, sched.t_max - 1e-3, n, dtype=F64)


def _closed_form_alpha(name, t):
    if name == "linear":
        b0, b1 = 0.1, 20.0
        return torch.exp(-(b1 - b0) * t ** 2 / 4 - b0 * t / 2)
    s = 0.008
    return torch.cos(math.pi / 2 * (t + s) / (1 + s)) / math.cos(math.pi / 2 * s / (1 + s))


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_alpha_matches_closed_form(name):
    sched = make_schedule(name)
    t = _times(sched)
    torch.testing.assert_close(sched.alpha(t), _closed_form_alpha(name, t), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_variance_preserving(name):
    sched = make_schedule(name)
    t = torch.linspace(sched.t_eps, sched.t_max, 501, dtype=F64)
    alpha, sigma = sched.alpha(t), sched.sigma(t)
    torch.testing.assert_close(alpha ** 2 + sigma ** 2, torch.ones_like(t), rtol=0, atol=1e-12)
    assert (alpha > 0).all() and (sigma > 0).all()
    # the forward process destroys the signal as t grows
    assert (alpha.diff() < 0).all() and (sigma.diff() > 0).all()
    assert alpha[0] > 0.99 and alpha[-1] < 0.1


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_log_snr_definition_and_monotone(name):
    sched = make_schedule(name)
    t = _times(sched)
    lam = sched.log_snr(t)
    torch.testing.assert_close(lam, torch.log(sched.alpha(t) / sched.sigma(t)), rtol=1e-10, atol=1e-10)
    assert (lam.diff() < 0).all()


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_inverse_log_snr_round_trip(name):
    sched = make_schedule(name)
    t = torch.linspace(sched.t_eps, sched.t_max, 301, dtype=F64)
    torch.testing.assert_close(sched.inverse_log_snr(sched.log_snr(t)), t, rtol=0, atol=1e-9)
    lam_lo, lam_hi = sched.log_snr(torch.tensor([sched.t_max, sched.t_eps], dtype=F64)).tolist()
    lam = torch.linspace(lam_lo, lam_hi, 101, dtype=F64)
    torch.testing.assert_close(sched.log_snr(sched.inverse_log_snr(lam)), lam, rtol=0, atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(name=st.sampled_from(SCHEDULE_NAMES), u=st.floats(0.0, 1.0))
def test_inverse_log_snr_round_trip_property(name, u):
    sched = make_schedule(name)
    t = torch.tensor([sched.t_eps + u * (sched.t_max - sched.t_eps)], dtype=F64)
    torch.testing.assert_close(sched.inverse_log_snr(sched.log_snr(t)), t, rtol=0, atol=1e-9)


def _central_difference(fn, t, step=1e-6):
    return (fn(t + step) - fn(t - step)) / (2 * step)


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_drift_is_derivative_of_log_alpha(name):
    sched = make_schedule(name)
    t = _times(sched)
    fd = _central_difference(lambda u: torch.log(sched.alpha(u)), t)
    torch.testing.assert_close(sched.f(t), fd, rtol=1e-6, atol=1e-7)
    assert (sched.f(t) < 0).all()


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_g2_matches_definition(name):
    # g^2 = d sigma^2/dt - 2 f sigma^2, with d sigma^2/dt by finite differences
    sched = make_schedule(name)
    t = _times(sched)
    dsigma2 = _central_difference(lambda u: sched.sigma(u) ** 2, t)
    expected = dsigma2 - 2 * sched.f(t) * sched.sigma(t) ** 2
    torch.testing.assert_close(sched.g2(t), expected, rtol=1e-6, atol=1e-7)
    assert (sched.g2(t) > 0).all()


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_h_is_g2_over_two_sigma(name):
    sched = make_schedule(name)
    t = _times(sched)
    torch.testing.assert_close(sched.h(t), sched.g2(t) / (2 * sched.sigma(t)), rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_probability_flow_ode_preserves_marginal_std(name):
    # for a point mass at 0, eps = a / sigma exactly, and the ODE da/dt = f a + h eps must keep a = sigma_t z
    sched = make_schedule(name)
    t = _times(sched)
    dsigma = _central_difference(sched.sigma, t)
    torch.testing.assert_close(dsigma, sched.f(t) * sched.sigma(t) + sched.h(t), rtol=1e-6, atol=1e-7)


def test_linear_schedule_parameters_and_validation():
    sched = LinearVPSchedule(beta_min=0.5, beta_max=10.0)
    t = torch.tensor([0.3, 0.7], dtype=F64)
    torch.testing.assert_close(sched.log_alpha(t), -(9.5) * t ** 2 / 4 - 0.25 * t)
    with pytest.raises(ValueError, match="beta_min"):
        LinearVPSchedule(beta_min=5.0, beta_max=1.0)


def test_cosine_schedule_clip():
    sched = CosineVPSchedule()
    assert sched.t_max == pytest.approx(0.9946)
    t = torch.tensor([0.9946, 0.999, 1.0], dtype=F64)
    alpha = sched.alpha(t)
    torch.testing.assert_close(alpha, alpha[:1].expand(3))
    assert float(alpha[0]) > 0


def test_make_schedule():
    assert isinstance(make_schedule("linear"), LinearVPSchedule)
    assert isinstance(make_schedule("cosine"), CosineVPSchedule)
    inst = CosineVPSchedule()
    assert make_schedule(inst) is inst
    with pytest.raises(ValueError, match="'cosine'.*'linear'|unknown schedule 'sigmoid'"):
        make_schedule("sigmoid")


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
@pytest.mark.parametrize("spacing", ["logsnr", "uniform"])
def test_time_grid_endpoints_and_monotone(name, spacing):
    sched = make_schedule(name)
    ts = sched.time_grid(15, spacing=spacing, dtype=F64)
    assert ts.shape == (16,)
    assert ts.dtype == F64
    assert float(ts[0]) == pytest.approx(sched.t_max, abs=1e-12)
    assert float(ts[-1]) == pytest.approx(sched.t_eps, abs=1e-12)
    assert (ts.diff() < 0).all()
    custom = sched.time_grid(4, t_start=0.8, t_end=0.1, spacing=spacing, dtype=F64)
    assert float(custom[0]) == pytest.approx(0.8) and float(custom[-1]) == pytest.approx(0.1)
    assert (custom.diff() < 0).all()
    assert sched.time_grid(3).dtype == torch.float32


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_time_grid_logsnr_spacing_is_uniform_in_log_snr(name):
    sched = make_schedule(name)
    ts = sched.time_grid(15, spacing="logsnr", dtype=F64)
    steps = sched.log_snr(ts).diff()
    torch.testing.assert_close(steps, steps.mean().expand(15), rtol=1e-7, atol=1e-9)
    assert (steps > 0).all()
    # and the uniform grid is uniform in t, hence not in log-SNR
    tu = sched.time_grid(15, spacing="uniform", dtype=F64)
    torch.testing.assert_close(tu.diff(), tu.diff().mean().expand(15))
    lam_steps = sched.log_snr(tu).diff()
    assert lam_steps.max() / lam_steps.min() > 3


def test_time_grid_validation():
    sched = make_schedule("linear")
    with pytest.raises(ValueError, match="num_steps"):
        sched.time_grid(0)
    with pytest.raises(ValueError, match="spacing"):
        sched.time_grid(5, spacing="quadratic")
