"""Training-time distributions and loss weightings (torchrl_cdp.diffusion.training_times) against closed forms."""
import math

import numpy as np
import pytest
import torch

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.diffusion import make_schedule
from torchrl_cdp.diffusion.training_times import (
    LogNormalTime,
    LogSNRTime,
    PowerTime,
    UniformTime,
    loss_weight,
    make_time_distribution,
    parse_weighting,
)
from torchrl_cdp.objectives import diffusion_loss

SPECS = ["uniform", "power:2", "power:0.5", "logsnr", "lognormal", "lognormal:-0.5,0.8"]
SCHEDULES = ["linear", "cosine"]


def _grid(sched, n=200001):
    return torch.linspace(sched.t_eps, sched.t_max, n, dtype=torch.float64)


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("spec", SPECS)
def test_support_and_dtype(spec, schedule):
    sched = make_schedule(schedule)
    t = make_time_distribution(spec).sample(20000, sched, generator=torch.Generator().manual_seed(0))
    assert t.dtype == torch.float32 and t.shape == (20000,)
    assert bool(((t >= sched.t_eps) & (t <= sched.t_max)).all())
    t64 = make_time_distribution(spec).sample(10, sched, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert t64.dtype == torch.float64


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("spec", SPECS)
def test_density_is_the_derivative_of_the_cdf(spec, schedule):
    """``density(Q(u)) * Q'(u) = 1`` (Q' by central differences in float64), and where the density is
    bounded its trapezoid integral is 1 and the integrated cdf inverts the quantile: F(Q(u)) = u."""
    sched = make_schedule(schedule)
    dist = make_time_distribution(spec)
    u = torch.linspace(0.02, 0.98, 49, dtype=torch.float64)
    h = 1e-6
    dq = (dist.quantile(u + h, sched) - dist.quantile(u - h, sched)) / (2 * h)
    assert torch.allclose(dist.density(dist.quantile(u, sched), sched) * dq, torch.ones_like(u), rtol=1e-4)
    if spec == "power:2":  # an integrable infinite peak at t_eps: the trapezoid rule cannot integrate it
        return
    t = _grid(sched)
    pdf = dist.density(t, sched)
    cdf = torch.cat([torch.zeros(1, dtype=t.dtype), torch.cumulative_trapezoid(pdf, t)])
    assert float(cdf[-1]) == pytest.approx(1.0, abs=2e-3)
    q = dist.quantile(u, sched)
    f_at_q = torch.from_numpy(np.interp(q.numpy(), t.numpy(), cdf.numpy()))
    assert torch.allclose(f_at_q, u, atol=3e-3)


@pytest.mark.parametrize("spec", SPECS)
def test_samples_follow_quantiles(spec):
    """Empirical quantiles of 40k seeded samples are within a Kolmogorov band of ``quantile(u)``."""
    sched = make_schedule("linear")
    dist = make_time_distribution(spec)
    t = dist.sample(40000, sched, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    u = torch.linspace(0.02, 0.98, 25, dtype=torch.float64)
    q = dist.quantile(u, sched)
    empirical = (t.unsqueeze(0) <= q.unsqueeze(1)).double().mean(1)
    assert float((empirical - u).abs().max()) < 0.01  # KS 99.9% band at n = 40000 is 0.0098


def test_closed_forms_linear_schedule():
    sched = make_schedule("linear")
    a, b = sched.t_eps, sched.t_max
    u = torch.tensor([0.0, 0.3, 0.7, 1.0], dtype=torch.float64)
    assert torch.allclose(UniformTime().quantile(u, sched), a + (b - a) * u)
    assert torch.allclose(PowerTime(3.0).quantile(u, sched), a + (b - a) * u ** 3)
    # power k: P(t <= a + (b - a) x) = x^(1/k); density (1/k) x^(1/k - 1) / (b - a)
    x = torch.tensor([0.01, 0.2, 0.9], dtype=torch.float64)
    assert torch.allclose(PowerTime(2.0).density(a + (b - a) * x, sched), 0.5 * x ** -0.5 / (b - a))
    # logsnr: lambda of the quantile is linear in u, from lambda(t_eps) to lambda(t_max)
    lam = sched.log_snr(LogSNRTime().quantile(u, sched))
    lo, hi = float(sched.log_snr(torch.tensor(b, dtype=torch.float64))), float(sched.log_snr(torch.tensor(a, dtype=torch.float64)))
    assert torch.allclose(lam, hi - (hi - lo) * u, atol=1e-6)
    # lognormal: sigma_edm = exp(-lambda) at the median is exp(p_mean) when the truncation is symmetric enough
    med = LogNormalTime(-1.2, 1.2).quantile(torch.tensor([0.5], dtype=torch.float64), sched)
    normal = torch.distributions.Normal(1.2, 1.2)
    c_lo, c_hi = normal.cdf(torch.tensor(lo)), normal.cdf(torch.tensor(hi))
    expected_lam = normal.icdf((c_lo + c_hi) / 2)
    assert float(sched.log_snr(med)) == pytest.approx(float(expected_lam), abs=1e-5)


def test_low_noise_mass_ordering():
    """What the recipe relies on: the alternatives put far more samples at t < 0.1 than uniform (9.9%)."""
    sched = make_schedule("linear")
    frac = {}
    for spec in ["uniform", "power:2", "logsnr", "lognormal"]:
        t = make_time_distribution(spec).sample(100000, sched, generator=torch.Generator().manual_seed(2))
        frac[spec] = float((t < 0.1).double().mean())
    assert frac["uniform"] == pytest.approx((0.1 - sched.t_eps) / (1 - sched.t_eps), abs=5e-3)
    assert frac["power:2"] == pytest.approx(math.sqrt((0.1 - sched.t_eps) / (1 - sched.t_eps)), abs=5e-3)
    assert min(frac["power:2"], frac["logsnr"], frac["lognormal"]) > 3 * frac["uniform"]


def test_seeded():
    sched = make_schedule("linear")
    for spec in SPECS:
        d = make_time_distribution(spec)
        a = d.sample(64, sched, generator=torch.Generator().manual_seed(3))
        b = d.sample(64, sched, generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b)


def test_uniform_keeps_the_old_draws():
    """``"uniform"`` draws exactly what the loss drew before the option existed (same stream, same values)."""
    sched = make_schedule("linear")
    torch.manual_seed(5)
    new = make_time_distribution("uniform").sample(32, sched)
    torch.manual_seed(5)
    old = sched.t_eps + (sched.t_max - sched.t_eps) * torch.rand(32)
    assert torch.equal(new, old)


@pytest.mark.parametrize("bad, match", [
    ("gaussian", "unknown time_distribution"), ("power:x", "comma-separated numbers"),
    ("power:0", "positive"), ("power:1,2", "too many parameters"), ("lognormal:0,-1", "positive"),
])
def test_bad_specs(bad, match):
    with pytest.raises(ValueError, match=match):
        make_time_distribution(bad)
    with pytest.raises(TypeError, match="must be a string"):
        make_time_distribution(2)


def test_weighting_min_snr():
    sched = make_schedule("linear")
    assert parse_weighting("none") == ("none", None)
    assert parse_weighting("min_snr") == ("min_snr", 5.0)
    assert parse_weighting("min_snr:2") == ("min_snr", 2.0)
    for bad in ["min_snr:0", "min_snr:1,2", "snr", "none:1"]:
        with pytest.raises(ValueError):
            parse_weighting(bad)
    t = torch.tensor([0.001, 0.05, 0.3, 0.9])
    snr = (sched.alpha(t) / sched.sigma(t)) ** 2
    w_eps = loss_weight(("min_snr", 5.0), t, sched, "epsilon")
    w_x0 = loss_weight(("min_snr", 5.0), t, sched, "sample")
    assert torch.allclose(w_eps, torch.minimum(snr, torch.tensor(5.0)) / snr, rtol=1e-4)
    assert torch.allclose(w_x0, torch.minimum(snr, torch.tensor(5.0)), rtol=1e-4)
    # the two weightings count the same clean-action error: eps-MSE * SNR = x0-MSE
    assert torch.allclose(w_eps * snr, w_x0, rtol=1e-4)
    assert loss_weight(("none", None), t, sched, "epsilon") is None


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_diffusion_loss_uses_distribution_and_weighting(prediction):
    actor = ContractiveDiffusionActor(2, 3, num_steps=3, prediction=prediction, denoiser_kwargs={"hidden_dim": 16})
    action, obs = torch.rand(512, 2) * 2 - 1, torch.randn(512, 3)
    torch.manual_seed(0)
    _, _, _, t_uniform, _ = diffusion_loss(actor, action, obs)
    torch.manual_seed(0)
    _, _, _, t_power, _ = diffusion_loss(actor, action, obs, time_distribution="power:3")
    torch.manual_seed(0)
    _, _, _, t_again, _ = diffusion_loss(actor, action, obs, time_distribution=PowerTime(3.0))
    assert torch.equal(t_power, t_again)
    assert float((t_power < 0.1).float().mean()) > 2 * float((t_uniform < 0.1).float().mean())
    # a weighting multiplies each sample's MSE by its weight at the same t
    torch.manual_seed(1)
    plain, _, _, t, _ = diffusion_loss(actor, action, obs, time_distribution="logsnr")
    torch.manual_seed(1)
    weighted, *_ = diffusion_loss(actor, action, obs, time_distribution="logsnr", loss_weighting="min_snr:5")
    w = loss_weight(("min_snr", 5.0), t, actor.schedule, prediction)
    assert torch.allclose(weighted, plain * w, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="unknown loss_weighting"):
        diffusion_loss(actor, action, obs, loss_weighting="snr")
