"""``ContractionConfig``: every knob of the contraction term, in one object built once.

The same object travels from a Hydra node (``contraction/*.yaml`` in the examples) or a dict to every
loss (:class:`~torchrl_cdp.DBCLoss`, :class:`~torchrl_cdp.objectives.EDPLoss`,
:class:`~torchrl_cdp.objectives.IDQLLoss`) and down to the penalty functions of
:data:`~torchrl_cdp.contraction.PENALTIES`; field names are the YAML keys. Paper names (Table 5) in
brackets.

Example:
    >>> from torchrl_cdp.contraction import ContractionConfig
    >>> cfg = ContractionConfig.from_dict({"coef": 0.1, "type": "frobenius_x0", "time_fraction": 0.1})
    >>> cfg.enabled, cfg.type, cfg.threshold
    (True, 'frobenius_x0', 0.1)
    >>> ContractionConfig.coerce(None).enabled        # no term, no Jacobian
    False
    >>> ContractionConfig.from_dict({"gamma": 1.0})
    Traceback (most recent call last):
    ...
    ValueError: unknown contraction setting(s) ['gamma']; expected keys among ['amortise', 'batch_size', 'coef', 'estimator', 'every', 'num_power_iterations', 'num_probes', 'threshold', 'time_fraction', 'type']
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["AMORTISE_MODES", "ContractionConfig", "DEFAULT_CONTRACTION_TYPE", "ESTIMATORS"]

#: chosen by the contraction study on converged toy models (docs/results.md, "The contraction study"): the one
#: form that lowered end-to-end sensitivity and within-mode spread on both tasks without losing a mode (gamma 10)
DEFAULT_CONTRACTION_TYPE = "frobenius_x0"
ESTIMATORS = ("auto", "exact", "matrix_free")
#: how ``every > 1`` spreads the term over the calls that skip it (``ContractionConfig.amortise``)
AMORTISE_MODES = ("weight", "reuse")


def _number(name: str, value, kind=float):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not float(value).is_integer()):
        raise ValueError(f"contraction {name} must be {'an integer' if kind is int else 'a number'}, got {value!r}")
    return kind(value)


@dataclass(frozen=True)
class ContractionConfig:
    """The contraction term's settings.

    Attributes:
        coef: ``gamma``, the weight of the term; ``0`` computes no Jacobian at all.
        type: penalty name, a key of :data:`~torchrl_cdp.contraction.PENALTIES`.
        threshold: ``beta`` (``contr_thr``).
        num_power_iterations: ``K`` (``num_pi``) of the power-iteration estimates.
        time_fraction: penalise the late ``fraction`` of diffusion time (``contr_steps``; 1 = all).
        batch_size: penalise only the first ``batch_size`` samples of a batch (``None`` = all).
        estimator: ``"auto"`` (exact Jacobians up to action size 16), ``"exact"`` or ``"matrix_free"``.
        num_probes: Hutchinson probes of the matrix-free Frobenius estimators.
        every: amortise the term (lazy regularisation): a loss computes it on one training call in ``every``,
            weighted by ``every * coef`` so that its mean over calls is unchanged, and adds 0 on the others
            (logging the last computed ``lambda_max`` and violation). Calls without grad (evaluation)
            always compute it, weighted by ``coef``. ``1``: every call (the paper).
        amortise: how ``every > 1`` amortises: ``"weight"`` as above (lazy regularisation, the penalty's
            gradient once in ``every`` calls, ``every`` times larger); ``"reuse"`` computes the penalty's
            gradient once in ``every`` calls at weight ``coef`` and adds that same gradient on each of the
            ``every`` calls (the others reuse it, stale by at most ``every - 1`` updates), so the optimizer
            sees a steady term instead of spikes. No effect with ``every = 1``.
    """

    coef: float = 0.0
    type: str = DEFAULT_CONTRACTION_TYPE
    threshold: float = 0.1
    num_power_iterations: int = 3
    time_fraction: float = 1.0
    batch_size: int | None = None
    estimator: str = "auto"
    num_probes: int = 1
    every: int = 1
    amortise: str = "weight"

    def __post_init__(self):
        from .losses import PENALTIES, SAMPLER_PENALTIES  # the registry lives with the penalties

        set_ = object.__setattr__  # frozen: normalise the types once, here
        set_(self, "coef", _number("coef", self.coef))
        if not (self.coef >= 0 and math.isfinite(self.coef)):
            raise ValueError(f"contraction coef must be >= 0, got {self.coef} (gamma; a finite number)")
        if self.type not in PENALTIES and self.type not in SAMPLER_PENALTIES:
            raise ValueError(f"unknown contraction type {self.type!r}; expected one of "
                             f"{sorted(PENALTIES) + sorted(SAMPLER_PENALTIES)}")
        set_(self, "threshold", _number("threshold", self.threshold))
        if not (self.threshold >= 0 and math.isfinite(self.threshold)):
            raise ValueError(f"contraction threshold must be >= 0, got {self.threshold} (beta; a finite number)")
        if self.type in ("chain", "end_to_end") and self.threshold >= 1:
            raise ValueError(f"the {self.type} penalty bounds the sampler by (1 - threshold)^steps and needs "
                             f"threshold < 1, got {self.threshold}")
        set_(self, "num_power_iterations", _number("num_power_iterations", self.num_power_iterations, int))
        if self.num_power_iterations < 1:
            raise ValueError(f"contraction num_power_iterations must be >= 1, got {self.num_power_iterations}")
        set_(self, "time_fraction", _number("time_fraction", self.time_fraction))
        if not 0.0 < self.time_fraction <= 1.0:
            raise ValueError(f"contraction time_fraction must be in (0, 1], got {self.time_fraction}")
        if self.batch_size is not None:
            set_(self, "batch_size", _number("batch_size", self.batch_size, int))
            if self.batch_size < 1:
                raise ValueError(f"contraction batch_size must be >= 1 or None, got {self.batch_size}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"unknown contraction estimator {self.estimator!r}; expected one of {list(ESTIMATORS)}")
        set_(self, "num_probes", _number("num_probes", self.num_probes, int))
        if self.num_probes < 1:
            raise ValueError(f"contraction num_probes must be >= 1, got {self.num_probes}")
        set_(self, "every", _number("every", self.every, int))
        if self.every < 1:
            raise ValueError(f"contraction every must be >= 1, got {self.every} (1: the term on every training call)")
        if self.amortise not in AMORTISE_MODES:
            raise ValueError(f"unknown contraction amortise {self.amortise!r}; expected one of {list(AMORTISE_MODES)}")

    @property
    def enabled(self) -> bool:
        """Whether the term is computed at all (``coef > 0``)."""
        return self.coef > 0

    @classmethod
    def from_dict(cls, mapping: Mapping) -> "ContractionConfig":
        """From a dict or a Hydra/OmegaConf node whose keys are the field names; unknown keys are an error."""
        if not isinstance(mapping, Mapping):
            try:  # an OmegaConf DictConfig is a Mapping; anything else with items() is accepted too
                mapping = dict(mapping.items())
            except AttributeError:
                raise TypeError(f"contraction settings must be a mapping, got {type(mapping).__name__}") from None
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in mapping if k not in names)
        if unknown:
            raise ValueError(f"unknown contraction setting(s) {unknown}; expected keys among {sorted(names)}")
        return cls(**{str(k): v for k, v in mapping.items()})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def coerce(cls, value) -> "ContractionConfig":
        """``None`` (no term), a mapping (:meth:`from_dict`) or a config (returned as is)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        return cls.from_dict(value)

    def replace(self, **changes) -> "ContractionConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
