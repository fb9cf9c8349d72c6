"""Where the denoising loss spends its samples: training-time distributions and loss weightings.

The denoising loss draws one diffusion time ``t`` per sample. Drawing ``t`` uniformly on
``[t_eps, t_max]`` (DDPM's choice) puts about 9% of the samples in ``t < 0.1`` on the linear VP
schedule, where the fine structure of a narrow action mode is learnt; the 2-D toy and PointMaze
under-fit exactly there (docs/recipe.md). Each distribution here is a small object with a closed-form
``quantile`` (sampling is ``quantile(U)``) and ``density`` in ``t``, so tests check them against the
formulas:

- ``"uniform"``: ``t = t_eps + (t_max - t_eps) u``.
- ``"power:k"``: ``t = t_eps + (t_max - t_eps) u^k`` (``k > 1``: more mass at low noise; default 2).
- ``"logsnr"``: uniform in the log-SNR ``lambda_t = log(alpha_t / sigma_t)`` between ``lambda(t_max)``
  and ``lambda(t_eps)``, mapped back by the schedule's ``inverse_log_snr``.
- ``"lognormal:m,s"``: EDM's training distribution (Karras et al. 2022, ``ln sigma ~ N(P_mean, P_std^2)``,
  defaults -1.2, 1.2) with ``sigma = sigma_t / alpha_t = exp(-lambda_t)``, truncated to the schedule's
  range, so ``lambda ~ N(-m, s^2)`` restricted to ``[lambda(t_max), lambda(t_eps)]``.

A weighting rescales the per-sample loss instead of moving samples:

- ``"none"``: the prediction target's own MSE.
- ``"min_snr:g"``: min-SNR-gamma (Hang et al. 2023): the loss counted in clean-action units times
  ``min(SNR, g)``; for ``prediction="epsilon"`` that is ``min(SNR, g) / SNR`` on the noise MSE, for
  ``"sample"`` ``min(SNR, g)`` on the action MSE (default ``g = 5``).

Example:
    >>> import torch
    >>> from torchrl_cdp.diffusion import make_schedule
    >>> from torchrl_cdp.diffusion.training_times import make_time_distribution
    >>> sched = make_schedule("linear")
    >>> dist = make_time_distribution("logsnr")
    >>> t = dist.sample(1000, sched, generator=torch.Generator().manual_seed(0))
    >>> bool(((t >= sched.t_eps) & (t <= sched.t_max)).all())
    True
    >>> float((t < 0.1).float().mean()) > 0.3  # uniform in t: 0.099
    True
"""
from __future__ import annotations

import math

import torch

from .schedules import VPSchedule

__all__ = ["TimeDistribution", "UniformTime", "PowerTime", "LogSNRTime", "LogNormalTime", "TIME_DISTRIBUTIONS",
           "make_time_distribution", "LOSS_WEIGHTINGS", "parse_weighting", "loss_weight", "diffusion_options"]


def _parse(spec: str, kind: str) -> tuple[str, list[float]]:
    """``"name"`` or ``"name:p1,p2"`` -> ``(name, [p1, p2])``."""
    if not isinstance(spec, str):
        raise TypeError(f"{kind} must be a string such as 'logsnr' or 'power:2', got {type(spec).__name__}: {spec!r}")
    name, _, rest = spec.partition(":")
    try:
        params = [float(p) for p in rest.split(",")] if rest else []
    except ValueError:
        raise ValueError(f"{kind} {spec!r}: the parameters after ':' must be comma-separated numbers") from None
    return name.strip(), params


def _log_snr_range(schedule: VPSchedule) -> tuple[float, float]:
    """``(lambda(t_max), lambda(t_eps))``: the log-SNR interval the training times cover, low to high."""
    ends = schedule.log_snr(torch.tensor([schedule.t_max, schedule.t_eps], dtype=torch.float64))
    return float(ends[0]), float(ends[1])


def _dlog_snr_dt(schedule: VPSchedule, t: torch.Tensor) -> torch.Tensor:
    """``|d lambda / dt| = g(t)^2 / (2 sigma_t^2)`` (``lambda = log alpha - log sigma`` with ``sigma^2 = 1 - alpha^2``)."""
    return schedule.g2(t) / (2.0 * schedule.sigma(t) ** 2)


class TimeDistribution:
    """A distribution of training times on ``[schedule.t_eps, schedule.t_max]``.

    Subclasses define :meth:`quantile` (``u in [0, 1] -> t``, increasing) and :meth:`density` (the pdf
    in ``t``); :meth:`sample` is ``quantile(U(0, 1))``, computed in float64 and clamped to the support.
    """

    name: str = ""

    def quantile(self, u: torch.Tensor, schedule: VPSchedule) -> torch.Tensor:
        raise NotImplementedError

    def density(self, t: torch.Tensor, schedule: VPSchedule) -> torch.Tensor:
        raise NotImplementedError

    def sample(self, n: int, schedule: VPSchedule, *, device=None, dtype=torch.float32,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` training times ``[n]`` in ``[t_eps, t_max]``."""
        u = torch.rand(n, generator=generator, dtype=dtype, device=device)
        t = self.quantile(u.to(torch.float64), schedule).clamp(schedule.t_eps, schedule.t_max)
        return t.to(dtype)

    def __repr__(self):
        return f"{type(self).__name__}()"


class UniformTime(TimeDistribution):
    """``t ~ U(t_eps, t_max)``: the original DDPM / EDP choice."""

    name = "uniform"

    def sample(self, n, schedule, *, device=None, dtype=torch.float32, generator=None):
        # in the output dtype, as the loss always drew it (same random stream and values as before)
        u = torch.rand(n, generator=generator, dtype=dtype, device=device)
        return schedule.t_eps + (schedule.t_max - schedule.t_eps) * u

    def quantile(self, u, schedule):
        return schedule.t_eps + (schedule.t_max - schedule.t_eps) * u

    def density(self, t, schedule):
        return torch.full_like(t, 1.0 / (schedule.t_max - schedule.t_eps))


class PowerTime(TimeDistribution):
    """``t = t_eps + (t_max - t_eps) u^power``: ``power > 1`` moves mass to low noise."""

    name = "power"

    def __init__(self, power: float = 2.0):
        if not 0 < power < math.inf:
            raise ValueError(f"power must be a positive finite number, got {power}")
        self.power = float(power)

    def quantile(self, u, schedule):
        return schedule.t_eps + (schedule.t_max - schedule.t_eps) * u ** self.power

    def density(self, t, schedule):
        width = schedule.t_max - schedule.t_eps
        x = ((t - schedule.t_eps) / width).clamp_min(torch.finfo(t.dtype).tiny)
        return x ** (1.0 / self.power - 1.0) / (self.power * width)

    def __repr__(self):
        return f"PowerTime(power={self.power:g})"


class LogSNRTime(TimeDistribution):
    """``lambda_t ~ U(lambda(t_max), lambda(t_eps))``: every noise level (in log-SNR) equally often."""

    name = "logsnr"

    def quantile(self, u, schedule):
        lo, hi = _log_snr_range(schedule)
        return schedule.inverse_log_snr(hi - (hi - lo) * u)  # t increases as lambda decreases

    def density(self, t, schedule):
        lo, hi = _log_snr_range(schedule)
        return _dlog_snr_dt(schedule, t) / (hi - lo)


class LogNormalTime(TimeDistribution):
    """EDM's ``ln sigma ~ N(p_mean, p_std^2)`` with ``sigma = exp(-lambda_t)``, truncated to the schedule's range."""

    name = "lognormal"

    def __init__(self, p_mean: float = -1.2, p_std: float = 1.2):
        if not (math.isfinite(p_mean) and 0 < p_std < math.inf):
            raise ValueError(f"lognormal needs a finite p_mean and a positive finite p_std, got {p_mean}, {p_std}")
        self.p_mean, self.p_std = float(p_mean), float(p_std)

    def _cdf_bounds(self, schedule):
        lo, hi = _log_snr_range(schedule)
        normal = torch.distributions.Normal(torch.tensor(-self.p_mean, dtype=torch.float64),
                                            torch.tensor(self.p_std, dtype=torch.float64))
        return normal, normal.cdf(torch.tensor(lo, dtype=torch.float64)), normal.cdf(torch.tensor(hi, dtype=torch.float64))

    def quantile(self, u, schedule):
        normal, c_lo, c_hi = self._cdf_bounds(schedule)
        # u = 0 is lambda(t_eps) (highest SNR), u = 1 lambda(t_max): t increases with u
        lam = normal.icdf((c_hi - (c_hi - c_lo) * u.to(torch.float64)).clamp(1e-15, 1 - 1e-15))
        return schedule.inverse_log_snr(lam).to(u.dtype)

    def density(self, t, schedule):
        normal, c_lo, c_hi = self._cdf_bounds(schedule)
        lam = schedule.log_snr(t.to(torch.float64))
        return (normal.log_prob(lam).exp() / (c_hi - c_lo)).to(t.dtype) * _dlog_snr_dt(schedule, t)

    def __repr__(self):
        return f"LogNormalTime(p_mean={self.p_mean:g}, p_std={self.p_std:g})"


TIME_DISTRIBUTIONS = {"uniform": UniformTime, "power": PowerTime, "logsnr": LogSNRTime, "lognormal": LogNormalTime}


def make_time_distribution(spec: str | TimeDistribution = "uniform") -> TimeDistribution:
    """A distribution from ``"name"`` or ``"name:params"`` (``"power:3"``, ``"lognormal:-1.2,1.2"``), or an instance."""
    if isinstance(spec, TimeDistribution):
        return spec
    name, params = _parse(spec, "time_distribution")
    if name not in TIME_DISTRIBUTIONS:
        raise ValueError(f"unknown time_distribution {spec!r}; expected one of {sorted(TIME_DISTRIBUTIONS)}, "
                         f"optionally with parameters as in 'power:2' or 'lognormal:-1.2,1.2'")
    try:
        return TIME_DISTRIBUTIONS[name](*params)
    except TypeError:
        raise ValueError(f"time_distribution {spec!r}: too many parameters for {name!r}") from None


LOSS_WEIGHTINGS = ("none", "min_snr")


def parse_weighting(spec: str = "none") -> tuple[str, float | None]:
    """``"none"`` -> ``("none", None)``; ``"min_snr"`` / ``"min_snr:g"`` -> ``("min_snr", g)`` (default 5)."""
    name, params = _parse(spec, "loss_weighting")
    if name not in LOSS_WEIGHTINGS:
        raise ValueError(f"unknown loss_weighting {spec!r}; expected one of {list(LOSS_WEIGHTINGS)} "
                         f"('min_snr:5' sets gamma)")
    if name == "none":
        if params:
            raise ValueError(f"loss_weighting 'none' takes no parameters, got {spec!r}")
        return name, None
    if len(params) > 1 or (params and not params[0] > 0):
        raise ValueError(f"loss_weighting {spec!r}: min_snr takes one positive gamma, as in 'min_snr:5'")
    return name, params[0] if params else 5.0


def loss_weight(weighting: tuple[str, float | None], t: torch.Tensor, schedule: VPSchedule,
                prediction: str) -> torch.Tensor | None:
    """Per-sample weight ``[B]`` of the ``prediction``-target MSE at times ``t``, or ``None`` for no weighting."""
    name, gamma = weighting
    if name == "none":
        return None
    snr = torch.exp(2.0 * schedule.log_snr(t))
    clipped = snr.clamp(max=gamma)
    return clipped / snr if prediction == "epsilon" else clipped


def diffusion_options(time_distribution: str | TimeDistribution = "uniform", loss_weighting: str = "none",
                      check_values: bool = True) -> dict:
    """The losses' ``time_distribution`` / ``loss_weighting`` / ``check_values`` keywords checked once (at
    construction), as keywords of :func:`torchrl_cdp.objectives.diffusion_loss`."""
    parse_weighting(loss_weighting)
    return {"time_distribution": make_time_distribution(time_distribution), "loss_weighting": loss_weighting,
            "check_values": bool(check_values)}
