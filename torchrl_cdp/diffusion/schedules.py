"""Variance-preserving noise schedules in continuous time (docs/method.md, 'The diffusion core').

The forward process is ``a_t = alpha_t a_0 + sigma_t eps`` with ``sigma_t = sqrt(1 - alpha_t^2)``
for ``t`` in ``[t_eps, 1]``. Every quantity the samplers and the contraction losses need is a
small pure function of ``t`` here: ``alpha``, ``sigma``, the log-SNR ``lambda_t`` and its inverse,
the drift ``f(t) = d log alpha / dt``, ``g(t)^2`` and ``h(t) = g(t)^2 / (2 sigma_t)`` of the
probability-flow ODE ``da/dt = f(t) a + h(t) eps_theta(a, t)`` (paper eq. 4).

Example:
    >>> import torch
    >>> from torchrl_cdp.diffusion import make_schedule
    >>> sched = make_schedule("linear")
    >>> t = torch.tensor([0.5])
    >>> bool(torch.allclose(sched.alpha(t) ** 2 + sched.sigma(t) ** 2, torch.ones(1)))
    True
    >>> bool(torch.allclose(sched.inverse_log_snr(sched.log_snr(t)), t, atol=1e-5))
    True
"""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["VPSchedule", "LinearVPSchedule", "CosineVPSchedule", "make_schedule", "SCHEDULES"]


def _as_time(t) -> torch.Tensor:
    """``t`` as a floating tensor: Python numbers and integer tensors become float32."""
    if not isinstance(t, torch.Tensor):
        if isinstance(t, (str, bytes)):
            raise TypeError(f"times must be numbers or tensors, got {type(t).__name__}: {t!r}")
        t = torch.as_tensor(t)
    return t if t.is_floating_point() else t.to(torch.float32)


class VPSchedule:
    """Base class of VP schedules; subclasses define :meth:`log_alpha` and :meth:`inverse_log_snr`.

    All methods take a float tensor ``t`` (any shape; numbers and integer tensors are converted to
    float32) and return a tensor of the same shape. Values are not checked: a ``t`` outside
    ``[t_eps, t_max]`` is computed as given (``t = 0`` has an infinite log-SNR), NaN gives NaN.
    """

    #: smallest diffusion time used for training and as the end of sampling
    t_eps: float = 1e-3
    #: largest diffusion time (the start of sampling)
    t_max: float = 1.0

    def log_alpha(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        return self.log_alpha(_as_time(t)).exp()

    def sigma(self, t: torch.Tensor) -> torch.Tensor:
        # sqrt(1 - alpha^2) written with expm1 for accuracy near t = 0
        return torch.sqrt(-torch.expm1(2.0 * self.log_alpha(_as_time(t))))

    def alpha_sigma(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(alpha(t), sigma(t))`` from one ``log_alpha`` evaluation (called at every solver step)."""
        if type(self).alpha is not VPSchedule.alpha or type(self).sigma is not VPSchedule.sigma:
            return self.alpha(t), self.sigma(t)  # a subclass that overrides them keeps its own
        log_alpha = self.log_alpha(_as_time(t))
        return log_alpha.exp(), torch.sqrt(-torch.expm1(2.0 * log_alpha))

    def log_snr(self, t: torch.Tensor) -> torch.Tensor:
        """``lambda_t = log(alpha_t / sigma_t)``."""
        log_alpha = self.log_alpha(_as_time(t))
        return log_alpha - 0.5 * torch.log(-torch.expm1(2.0 * log_alpha))

    def inverse_log_snr(self, lam: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def f(self, t: torch.Tensor) -> torch.Tensor:
        """Drift ``f(t) = d log alpha_t / dt`` (negative: the forward process shrinks ``a``)."""
        return self._dlog_alpha(_as_time(t))

    def g2(self, t: torch.Tensor) -> torch.Tensor:
        """``g(t)^2 = d sigma_t^2 / dt - 2 f(t) sigma_t^2`` (for VP equal to ``-2 f(t)``)."""
        return -2.0 * self._dlog_alpha(_as_time(t))

    def h(self, t: torch.Tensor) -> torch.Tensor:
        """``h(t) = g(t)^2 / (2 sigma_t)``, the coefficient of ``eps_theta`` in the ODE (paper eq. 4)."""
        t = _as_time(t)
        return self.g2(t) / (2.0 * self.sigma(t))

    def _dlog_alpha(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def time_grid(self, num_steps: int, *, t_start: float | None = None, t_end: float | None = None,
                  spacing: str = "logsnr", dtype=torch.float32, device=None) -> torch.Tensor:
        """Decreasing times ``t_0 = t_start > ... > t_N = t_end`` for ``num_steps`` solver steps.

        ``spacing="logsnr"`` (default) is uniform in log-SNR as DPM-Solver recommends; with 15
        steps it is an order of magnitude more accurate than ``"uniform"`` in ``t`` (docs/method.md,
        'Time grid', checked in ``test/test_samplers.py``).
        """
        if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
            raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
        t_start = self.t_max if t_start is None else float(t_start)
        t_end = self.t_eps if t_end is None else float(t_end)
        if not 0.0 < t_end < t_start <= self.t_max:
            raise ValueError(f"the time grid runs from t_start down to t_end and needs 0 < t_end < t_start <= "
                             f"t_max = {self.t_max}; got t_start={t_start}, t_end={t_end}")
        if spacing == "uniform":
            return torch.linspace(t_start, t_end, num_steps + 1, dtype=torch.float64, device=device).to(dtype)
        if spacing == "logsnr":
            ends = torch.tensor([t_start, t_end], dtype=torch.float64, device=device)
            lam = self.log_snr(ends)
            grid = torch.linspace(float(lam[0]), float(lam[1]), num_steps + 1, dtype=torch.float64, device=device)
            ts = self.inverse_log_snr(grid)
            ts[0], ts[-1] = t_start, t_end
            return ts.to(dtype)
        raise ValueError(f"spacing must be 'logsnr' or 'uniform', got {spacing!r}")


class LinearVPSchedule(VPSchedule):
    """``log alpha_t = -(b1 - b0) t^2 / 4 - b0 t / 2`` (VP-SDE with linear beta, b0 = 0.1, b1 = 20)."""

    def __init__(self, beta_min: float = 0.1, beta_max: float = 20.0):
        if not 0 <= beta_min < beta_max < math.inf:
            raise ValueError(f"need 0 <= beta_min < beta_max, got beta_min={beta_min}, beta_max={beta_max}")
        self.beta_min = beta_min
        self.beta_max = beta_max

    def log_alpha(self, t):
        return -0.25 * (self.beta_max - self.beta_min) * t ** 2 - 0.5 * self.beta_min * t

    def _dlog_alpha(self, t):
        return -0.5 * (self.beta_max - self.beta_min) * t - 0.5 * self.beta_min

    def inverse_log_snr(self, lam):
        # log alpha = -0.5 softplus(-2 lam); solve the quadratic in t (DPM-Solver's closed form)
        lam = _as_time(lam)
        b0, b1 = self.beta_min, self.beta_max
        tmp = 2.0 * (b1 - b0) * torch.logaddexp(-2.0 * lam, torch.zeros_like(lam))
        delta = b0 ** 2 + tmp
        return tmp / (torch.sqrt(delta) + b0) / (b1 - b0)

    def __repr__(self):
        return f"LinearVPSchedule(beta_min={self.beta_min}, beta_max={self.beta_max})"


class CosineVPSchedule(VPSchedule):
    """``alpha_t = cos(pi/2 (t+s)/(1+s)) / cos(pi/2 s/(1+s))``, ``s = 0.008``, ``t`` clipped to 0.9946."""

    def __init__(self, s: float = 0.008, t_clip: float = 0.9946):
        # alpha_t = cos(pi/2 (t + s)/(1 + s)) must stay > 0 on [0, t_clip]
        if not (0 <= s < math.inf and 0 < t_clip < 1):
            raise ValueError(f"need 0 <= s (finite) and 0 < t_clip < 1, got s={s}, t_clip={t_clip}")
        self.s = s
        self.t_clip = t_clip
        self.t_max = t_clip
        self._log_alpha0 = math.log(math.cos(math.pi / 2 * s / (1 + s)))

    def _clip(self, t):
        return t.clamp(max=self.t_clip)

    def log_alpha(self, t):
        t = self._clip(t)
        return torch.log(torch.cos(math.pi / 2 * (t + self.s) / (1 + self.s))) - self._log_alpha0

    def _dlog_alpha(self, t):
        t = self._clip(t)
        return -math.pi / (2 * (1 + self.s)) * torch.tan(math.pi / 2 * (t + self.s) / (1 + self.s))

    def inverse_log_snr(self, lam):
        lam = _as_time(lam)
        log_alpha = -0.5 * torch.logaddexp(torch.zeros_like(lam), -2.0 * lam)
        return 2.0 * (1.0 + self.s) / math.pi * torch.arccos(torch.exp(log_alpha + self._log_alpha0)) - self.s

    def __repr__(self):
        return f"CosineVPSchedule(s={self.s})"


SCHEDULES = {"linear": LinearVPSchedule, "cosine": CosineVPSchedule}


def make_schedule(schedule: str | VPSchedule = "linear", **kwargs) -> VPSchedule:
    """Return a schedule by name (``"linear"`` or ``"cosine"``) or pass an instance through."""
    if isinstance(schedule, VPSchedule):
        return schedule
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {schedule!r}; expected one of {sorted(SCHEDULES)}")
    return SCHEDULES[schedule](**kwargs)
