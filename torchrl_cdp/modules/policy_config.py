"""Policy descriptions: what a trained policy is, as one JSON-able dataclass per kind.

A :class:`DiffusionPolicyConfig` (the :class:`~torchrl_cdp.ContractiveDiffusionActor` of CDP, DBC,
Diffusion Policy, EDP ...) or a :class:`GMMPolicyConfig` (robomimic's BC-GMM,
:func:`~torchrl_cdp.modules.gmm.make_gmm_actor`) holds everything needed to rebuild the policy: the
backbone and its sizes, the observation encoder and its cameras, the observation history and the
action chunk, the sampler settings, the clipping bounds and the normalisation statistics. It is the
source of truth: :func:`build_actor` builds the actor from it, ``actor.config`` gives it back, and
training checkpoints (:mod:`torchrl_cdp.checkpoint`) and exported policies (:mod:`torchrl_cdp.export`)
carry it as JSON. :meth:`~DiffusionPolicyConfig.from_dict` validates a dict before anything is built:
unknown keys are named, sizes and step counts are bounded by :class:`PolicyLimits`, numbers must
be finite.

Example:
    >>> import torch
    >>> from torchrl_cdp.modules.policy_config import DiffusionPolicyConfig, Normalization, build_actor
    >>> config = DiffusionPolicyConfig(action_shape=[8, 2], obs_shape=[2, 5], denoiser="residual_mlp",
    ...                                denoiser_kwargs={"hidden_dim": 32}, num_steps=4, action_low=-1.0,
    ...                                action_high=1.0, action_steps=4)
    >>> actor = build_actor(config)
    >>> actor.sample(torch.zeros(3, 2, 5)).shape
    torch.Size([3, 8, 2])
    >>> actor.config.denoiser_kwargs["num_layers"]          # the backbone's defaults are filled in
    3
    >>> DiffusionPolicyConfig.from_dict(config.to_dict()) == actor.config
    True
    >>> DiffusionPolicyConfig.from_dict({**config.to_dict(), "num_steps": 10**6})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    torchrl_cdp.modules.policy_config.PolicyConfigError: diffusion policy config: num_steps must be an int in ...
"""
from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import torch
from torch import nn

__all__ = ["DEFAULT_LIMITS", "ActionStats", "DiffusionPolicyConfig", "GMMPolicyConfig", "MLPEncoderConfig",
           "Normalization", "ObservationEncoderConfig", "ObservationStats", "PolicyConfigError", "PolicyLimits",
           "build_actor", "build_encoder", "policy_config_from_dict", "policy_config_of", "with_normalization"]


class PolicyConfigError(ValueError):
    """A policy description is malformed, out of bounds, or does not describe a buildable policy."""


@dataclass(frozen=True)
class PolicyLimits:
    """Upper bounds a policy description must respect before anything is built (hostile files).

    The defaults admit the paper's largest settings (Diffusion Policy's UNet: widths up to 1024;
    DiT: 384; robomimic's MLPs: 1024; 100 DDPM steps) with room to spare; pass larger ones to
    :func:`~torchrl_cdp.export.load_policy` (``limits=``) for bigger policies.
    """

    max_width: int = 4096              # hidden_dim, d_model, down_dims, embedding sizes, image features, keypoints
    max_layers: int = 64               # num_layers, len(down_dims), len(hidden_dims)
    max_parameters: int = 500_000_000  # the whole actor, counted before its tensors are allocated
    max_num_steps: int = 1000          # solver steps per action
    max_extra_steps: int = 100         # Diffusion-X steps
    max_action_numel: int = 65_536     # numbers in one action (chunk)
    max_observation_numel: int = 1 << 24  # numbers in one observation entry (an image history)
    max_image_side: int = 2048
    max_modes: int = 256               # mixture components
    max_temperature: float = 100.0
    max_keys: int = 64                 # observation keys / cameras


DEFAULT_LIMITS = PolicyLimits()


# --- validation helpers --------------------------------------------------------------------------

def _fail(where: str, message: str):
    raise PolicyConfigError(f"{where}: {message}" if where else message)


def _int(value, name, low, high, where="") -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        _fail(where, f"{name} must be an int in [{low}, {high}], got {value!r}")
    return int(value)


def _float(value, name, low=-math.inf, high=math.inf, where="", *, low_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(where, f"{name} must be a finite number, got {value!r}")
    value = float(value)
    if value < low or value > high or (low_open and value == low):
        bracket = "(" if low_open else "["
        _fail(where, f"{name} must be in {bracket}{low}, {high}], got {value!r}")
    return value


def _bool(value, name, where="") -> bool:
    if not isinstance(value, bool):
        _fail(where, f"{name} must be true or false, got {value!r}")
    return value


def _choice(value, name, choices, where="") -> str:
    if value not in choices:
        _fail(where, f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def _shape(value, name, limit, where="", *, max_dims=8) -> list[int]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= max_dims:
        _fail(where, f"{name} must be a list of 1 to {max_dims} positive ints, got {value!r}")
    shape = [_int(d, f"{name} entries", 1, limit, where) for d in value]
    if math.prod(shape) > limit:
        _fail(where, f"{name} {shape} holds {math.prod(shape)} numbers, more than the limit {limit}")
    return shape


def _floats(value, name, count, where="") -> list[float]:
    """A scalar (broadcast) or a flat list of ``count`` finite floats."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * count
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().reshape(-1).tolist()
    if not isinstance(value, (list, tuple)) or len(value) != count:
        got = len(value) if isinstance(value, (list, tuple)) else repr(value)
        _fail(where, f"{name} must be a number or a flat list of {count} numbers, got {got}")
    return [_float(v, f"{name} entries", where=where) for v in value]


def _key(value, name, where="") -> str | tuple[str, ...]:
    if isinstance(value, str) and value:
        return value
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) and v for v in value):
        return tuple(value)
    _fail(where, f"{name} must hold TensorDict keys (non-empty strings or lists of them), got {value!r}")


def _keys(value, name, limits, where="") -> list:
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= limits.max_keys:
        _fail(where, f"{name} must be a list of 1 to {limits.max_keys} keys, got {value!r}")
    keys = [_key(v, name, where) for v in value]
    if len(set(keys)) != len(keys):
        _fail(where, f"{name} must be distinct, got {value!r}")
    return keys


def _key_json(key):
    return key if isinstance(key, str) else list(key)


def _check_fields(data, cls, where) -> dict:
    if not isinstance(data, Mapping):
        _fail(where, f"expected a JSON object, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(map(str, data)) - set(names) - {"kind"})
    if unknown:
        _fail(where, f"unknown key(s) {unknown}; expected keys among {names}")
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [name for name in required if name not in data]
    if missing:
        _fail(where, f"missing key(s) {missing}")
    return {k: v for k, v in data.items() if k != "kind"}


# --- normalisation -------------------------------------------------------------------------------

@dataclass
class ObservationStats:
    """``(x - mean) / (std + eps)`` for one observation key; ``shape`` is a trailing part of the
    key's shape (e.g. ``[obs_dim]`` for a history ``[obs_steps, obs_dim]``); values flattened."""

    shape: list[int]
    mean: list[float]
    std: list[float]
    eps: float = 1e-3


@dataclass
class ActionStats:
    """Raw actions from the actor's ``[-1, 1]``: ``low + (a + 1) / 2 * (high - low)``; with
    ``min_range`` (:class:`~torchrl_cdp.data.ActionNormalizer`) a dimension whose range is below it
    is only shifted, ``a + low``. ``shape`` is a trailing part of the action shape (``[action_dim]``
    for a chunk)."""

    shape: list[int]
    low: list[float]
    high: list[float]
    min_range: float | None = None


@dataclass
class Normalization:
    """The statistics a policy was trained with: per observation key, and for the action."""

    observation: dict[str, ObservationStats] = field(default_factory=dict)
    action: ActionStats | None = None

    @classmethod
    def from_stats(cls, obs_stats=None, action=None, *, obs_key: str = "observation") -> Normalization:
        """From an :class:`~torchrl_cdp.data.ObservationNormStats` (or ``{key: stats}``) and an
        :class:`~torchrl_cdp.data.ActionNormalizer`, a ``(low, high)`` pair, a ``{"low", "high"}``
        dict or a bounded spec of the raw action space."""
        observation = {}
        if obs_stats is not None:
            items = obs_stats.items() if isinstance(obs_stats, Mapping) and not {"mean", "std"} <= set(obs_stats) \
                else [(obs_key, obs_stats)]
            for key, stats in items:
                # an ObservationNormStats (duck-typed: modules sits below data) or its state_dict
                fields = ({k: stats.get(k) for k in ("mean", "std", "eps")} if isinstance(stats, Mapping)
                          else {k: getattr(stats, k, None) for k in ("mean", "std", "eps")})
                if any(not isinstance(fields[k], torch.Tensor) for k in ("mean", "std")) or fields["eps"] is None:
                    raise PolicyConfigError(f"obs_stats must be an ObservationNormStats or its state_dict (tensors "
                                            f"mean and std, a number eps), got {type(stats).__name__}")
                mean = fields["mean"].detach().to(torch.float32).cpu()
                observation[key] = ObservationStats(shape=list(mean.shape) or [1], mean=mean.reshape(-1).tolist(),
                                                    std=fields["std"].detach().to(torch.float32).reshape(-1).tolist(),
                                                    eps=float(fields["eps"]))
        return cls(observation=observation, action=None if action is None else _action_stats(action))

    def to_dict(self) -> dict:
        return {"observation": {k: dataclasses.asdict(v) for k, v in self.observation.items()},
                "action": None if self.action is None else dataclasses.asdict(self.action)}

    @classmethod
    def from_dict(cls, data, limits: PolicyLimits = DEFAULT_LIMITS) -> Normalization:
        where = "normalization"
        data = _check_fields(data, cls, where)
        observation = {}
        obs = data.get("observation") or {}
        if not isinstance(obs, Mapping) or len(obs) > limits.max_keys:
            _fail(where, f"observation must map at most {limits.max_keys} keys to statistics, got {obs!r:.200}")
        for key, stats in obs.items():
            w = f"normalization.observation[{key!r}]"
            stats = _check_fields(stats, ObservationStats, w)
            shape = _shape(stats["shape"], "shape", limits.max_observation_numel, w)
            n = math.prod(shape)
            std = _floats(stats["std"], "std", n, w)
            if min(std) < 0:
                _fail(w, "std must be >= 0")
            observation[str(key)] = ObservationStats(shape, _floats(stats["mean"], "mean", n, w), std,
                                                     _float(stats.get("eps", 1e-3), "eps", 0.0, 1e6, w, low_open=True))
        action = data.get("action")
        if action is not None:
            w = "normalization.action"
            action = _check_fields(action, ActionStats, w)
            shape = _shape(action["shape"], "shape", limits.max_action_numel, w)
            n = math.prod(shape)
            low, high = _floats(action["low"], "low", n, w), _floats(action["high"], "high", n, w)
            min_range = action.get("min_range")
            if min_range is None:
                if not all(lo < hi for lo, hi in zip(low, high)):
                    _fail(w, "min-max scaling needs low < high everywhere (or a min_range for constant dimensions)")
            else:
                min_range = _float(min_range, "min_range", 0.0, 1e6, w, low_open=True)
                if not all(lo <= hi for lo, hi in zip(low, high)):
                    _fail(w, "needs low <= high everywhere")
            action = ActionStats(shape, low, high, min_range)
        return cls(observation=observation, action=action)


def _action_stats(action) -> ActionStats:
    from torchrl.data import Bounded

    min_range = None
    if isinstance(action, ActionStats):
        return action
    if all(hasattr(action, k) for k in ("low", "high", "min_range", "normalize")):  # data.ActionNormalizer
        low, high, min_range = action.low, action.high, float(action.min_range)
    elif isinstance(action, Bounded):
        low, high = action.space.low, action.space.high
    elif isinstance(action, Mapping):
        missing = [key for key in ("low", "high") if key not in action]
        if missing:
            raise PolicyConfigError(f"action_scale dict lacks {missing}; expected keys 'low' and 'high', "
                                    f"got {sorted(map(str, action))}")
        low, high = action["low"], action["high"]
    else:
        try:
            low, high = action
        except (TypeError, ValueError):
            raise PolicyConfigError(
                "action_scale must be (low, high) of the raw action space, a {'low', 'high'} dict, a Bounded spec or "
                f"an ActionNormalizer, got {type(action).__name__}") from None
    try:
        low = torch.as_tensor(low, dtype=torch.float32).detach().cpu()
        high = torch.as_tensor(high, dtype=torch.float32).detach().cpu()
        low, high = torch.broadcast_tensors(low, high)
    except (RuntimeError, ValueError, TypeError) as err:
        raise PolicyConfigError(f"action_scale low/high must be numbers or arrays of one shape: {err}") from None
    finite = bool(torch.isfinite(low).all() and torch.isfinite(high).all())
    ordered = bool((low < high).all()) if min_range is None else bool((low <= high).all())
    if not (finite and ordered):
        raise PolicyConfigError(f"action_scale needs finite bounds with low < high everywhere, got low={low} "
                                f"high={high}")
    shape = list(low.shape) or [1]
    return ActionStats(shape, low.reshape(-1).tolist(), high.reshape(-1).tolist(), min_range)


def _trailing(stats_shape, shape) -> bool:
    n = len(stats_shape)
    return (n <= len(shape) and list(shape[len(shape) - n:]) == list(stats_shape)) or list(stats_shape) == [1]


# --- observation encoders ------------------------------------------------------------------------

@dataclass
class ObservationEncoderConfig:
    """:class:`~torchrl_cdp.nn.ObservationEncoder`: a ResNet-18 per camera + the low-dim history."""

    lowdim_dim: int
    image_keys: list[str] = field(default_factory=lambda: ["agentview_image", "robot0_eye_in_hand_image"])
    obs_steps: int = 2
    lowdim_key: str = "observation"
    image_size: list[int] = field(default_factory=lambda: [84, 84])
    crop_size: list[int] | None = field(default_factory=lambda: [76, 76])
    width: float = 1.0
    num_keypoints: int = 32
    image_features: int = 64
    kind: ClassVar[str] = "observation"

    def validate(self, limits: PolicyLimits = DEFAULT_LIMITS) -> ObservationEncoderConfig:
        w = "encoder"
        keys = [] if not self.image_keys else _keys(self.image_keys, "image_keys", limits, w)
        if any(not isinstance(k, str) for k in keys) or self.lowdim_key in keys:
            _fail(w, f"image_keys must be strings other than lowdim_key, got {self.image_keys!r}")
        lowdim = _int(self.lowdim_dim, "lowdim_dim", 0, limits.max_observation_numel, w)
        if not lowdim and not keys:
            _fail(w, "needs lowdim_dim > 0 or image_keys")
        size = _shape(self.image_size, "image_size", limits.max_image_side ** 2, w, max_dims=2)
        size = size * 2 if len(size) == 1 else size
        crop = None if self.crop_size is None else _shape(self.crop_size, "crop_size", limits.max_image_side ** 2, w,
                                                          max_dims=2)
        crop = crop * 2 if crop is not None and len(crop) == 1 else crop
        if crop is not None and any(c > s for c, s in zip(crop, size)):
            _fail(w, f"crop_size {crop} is larger than image_size {size}")
        if max(size) > limits.max_image_side:
            _fail(w, f"image_size {size} exceeds the limit {limits.max_image_side}")
        steps = _int(self.obs_steps, "obs_steps", 1, limits.max_layers, w)
        width = _float(self.width, "width", 0.0, limits.max_width / 64, w, low_open=True)
        if not isinstance(self.lowdim_key, str) or not self.lowdim_key:
            _fail(w, f"lowdim_key must be a non-empty string, got {self.lowdim_key!r}")
        if keys and steps * 3 * size[0] * size[1] > limits.max_observation_numel:
            _fail(w, f"an image history of {steps} x {size} x 3 exceeds max_observation_numel")
        return ObservationEncoderConfig(lowdim, keys, steps, self.lowdim_key, size, crop, width,
                                        _int(self.num_keypoints, "num_keypoints", 1, limits.max_width, w),
                                        _int(self.image_features, "image_features", 1, limits.max_width, w))

    def build(self) -> nn.Module:
        from ..nn.encoders import ObservationEncoder

        return ObservationEncoder(self.lowdim_dim, self.image_keys, obs_steps=self.obs_steps,
                                  lowdim_key=self.lowdim_key, image_size=self.image_size, crop_size=self.crop_size,
                                  width=self.width, num_keypoints=self.num_keypoints,
                                  image_features=self.image_features)

    def observation_spec(self) -> dict[str, tuple[tuple[int, ...], str]]:
        spec = {self.lowdim_key: ((self.obs_steps, self.lowdim_dim), "float32")} if self.lowdim_dim else {}
        for key in self.image_keys:
            spec[key] = ((self.obs_steps, *self.image_size, 3), "uint8")
        return spec


@dataclass
class MLPEncoderConfig:
    """:class:`~torchrl_cdp.nn.MLPEncoder` (Mish MLP) on a flat or history low-dim observation."""

    in_shape: list[int]
    out_features: int
    hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    kind: ClassVar[str] = "mlp"

    def validate(self, limits: PolicyLimits = DEFAULT_LIMITS) -> MLPEncoderConfig:
        w = "encoder"
        hidden = self.hidden_dims
        if not isinstance(hidden, (list, tuple)) or len(hidden) > limits.max_layers:
            _fail(w, f"hidden_dims must be a list of at most {limits.max_layers} widths, got {hidden!r}")
        return MLPEncoderConfig(_shape(self.in_shape, "in_shape", limits.max_observation_numel, w),
                                _int(self.out_features, "out_features", 1, limits.max_width, w),
                                [_int(h, "hidden_dims entries", 1, limits.max_width, w) for h in hidden])

    def build(self) -> nn.Module:
        from ..nn.encoders import MLPEncoder

        return MLPEncoder(self.in_shape, self.out_features, self.hidden_dims)

    def observation_spec(self) -> dict:
        return {None: (tuple(self.in_shape), "float32")}


ENCODERS = {"observation": ObservationEncoderConfig, "mlp": MLPEncoderConfig}


def _encoder_from_dict(data, limits):
    if data is None:
        return None
    if isinstance(data, (ObservationEncoderConfig, MLPEncoderConfig)):
        return data.validate(limits)
    if not isinstance(data, Mapping):
        _fail("encoder", f"expected a JSON object or null, got {type(data).__name__}")
    kind = data.get("kind")
    if kind not in ENCODERS:
        _fail("encoder", f"kind must be one of {sorted(ENCODERS)}, got {kind!r}")
    cls = ENCODERS[kind]
    return cls(**_check_fields(data, cls, "encoder")).validate(limits)


def _encoder_to_dict(encoder) -> dict | None:
    return None if encoder is None else {"kind": encoder.kind, **dataclasses.asdict(encoder)}


def build_encoder(config: ObservationEncoderConfig | MLPEncoderConfig | Mapping) -> nn.Module:
    """The encoder module of ``config``, carrying it as ``encoder.config`` (so an actor built on it
    can describe itself)."""
    config = _encoder_from_dict(config, DEFAULT_LIMITS)
    encoder = config.build()
    encoder.config = config
    return encoder


# --- the policies ----------------------------------------------------------------------------------

_WIDTH_KWARGS = ("hidden_dim", "time_dim", "d_model", "step_embed_dim")
_INT_KWARGS = {"hidden_dim", "time_dim", "d_model", "step_embed_dim", "num_layers", "num_heads", "kernel_size",
               "n_groups"}


def _denoiser_kwargs(name: str, kwargs, limits, where="") -> dict:
    """The backbone's complete keyword arguments (its defaults filled in), each checked and bounded."""
    from ..nn.denoisers import DENOISERS, SEQUENCE_DENOISERS

    classes = {**DENOISERS, **SEQUENCE_DENOISERS}
    _choice(name, "denoiser", classes, where)
    if not isinstance(kwargs, Mapping):
        _fail(where, f"denoiser_kwargs must be a JSON object, got {type(kwargs).__name__}")
    params = {p.name: p.default for p in inspect.signature(classes[name]).parameters.values()
              if p.name not in ("action_dim", "cond_dim", "horizon")}
    unknown = sorted(set(map(str, kwargs)) - set(params))
    if unknown:
        _fail(where, f"denoiser_kwargs has unknown key(s) {unknown}; the {name!r} backbone takes {sorted(params)}")
    out = {}
    for key, default in params.items():
        value = kwargs.get(key, default)
        if key in _WIDTH_KWARGS:
            value = _int(value, f"denoiser_kwargs.{key}", 1, limits.max_width, where)
        elif key == "num_layers":
            value = _int(value, f"denoiser_kwargs.{key}", 0 if name == "dql_mlp" else 1, limits.max_layers, where)
        elif key in _INT_KWARGS:
            value = _int(value, f"denoiser_kwargs.{key}", 1, limits.max_width, where)
        elif key == "down_dims":
            if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= limits.max_layers:
                _fail(where, f"denoiser_kwargs.down_dims must be a list of 1 to {limits.max_layers} widths, "
                             f"got {value!r}")
            value = [_int(v, "denoiser_kwargs.down_dims entries", 1, limits.max_width, where) for v in value]
        elif key == "mlp_ratio":
            value = _float(value, "denoiser_kwargs.mlp_ratio", 0.0, 64.0, where, low_open=True)
        else:  # a new option of a backbone: JSON scalars only
            if not isinstance(value, (bool, int, float, str, type(None))):
                _fail(where, f"denoiser_kwargs.{key} must be a JSON scalar, got {value!r}")
        out[key] = value
    return out


def _schedule(value, where="") -> dict:
    from ..diffusion.schedules import SCHEDULES

    if isinstance(value, str):
        value = {"name": value}
    if not isinstance(value, Mapping):
        _fail(where, f"schedule must be a name or a JSON object, got {value!r}")
    name = _choice(value.get("name"), "schedule.name", SCHEDULES, where)
    params = {"linear": {"beta_min": 0.1, "beta_max": 20.0}, "cosine": {"s": 0.008, "t_clip": 0.9946}}[name]
    unknown = sorted(set(map(str, value)) - {"name", "t_eps", "t_max", *params})
    if unknown:
        _fail(where, f"schedule has unknown key(s) {unknown}; the {name!r} schedule takes "
                     f"{['name', *params, 't_eps', 't_max']}")
    out = {"name": name}
    for key, default in params.items():
        out[key] = _float(value.get(key, default), f"schedule.{key}", 0.0, 1e4, where)
    if name == "linear" and not out["beta_min"] < out["beta_max"]:
        _fail(where, f"schedule needs beta_min < beta_max, got {out['beta_min']} and {out['beta_max']}")
    if name == "cosine" and not 0 < out["t_clip"] < 1:
        _fail(where, f"schedule.t_clip must be in (0, 1), got {out['t_clip']}")
    out["t_eps"] = _float(value.get("t_eps", 1e-3), "schedule.t_eps", 0.0, 1.0, where, low_open=True)
    t_max = value.get("t_max", out.get("t_clip", 1.0))
    out["t_max"] = _float(t_max, "schedule.t_max", out["t_eps"], 1.0, where, low_open=True)
    return out


def _make_schedule(config: Mapping):
    from ..diffusion.schedules import make_schedule

    kwargs = {k: v for k, v in config.items() if k not in ("name", "t_eps", "t_max")}
    schedule = make_schedule(config["name"], **kwargs)
    schedule.t_eps, schedule.t_max = float(config["t_eps"]), float(config["t_max"])
    return schedule


def _schedule_of(schedule) -> dict:
    from ..diffusion.schedules import CosineVPSchedule, LinearVPSchedule

    if type(schedule) is LinearVPSchedule:
        out = {"name": "linear", "beta_min": float(schedule.beta_min), "beta_max": float(schedule.beta_max)}
    elif type(schedule) is CosineVPSchedule:
        out = {"name": "cosine", "s": float(schedule.s), "t_clip": float(schedule.t_clip)}
    else:
        raise PolicyConfigError(f"a {type(schedule).__module__}.{type(schedule).__qualname__} schedule has no "
                                "description: a policy config supports the built-in 'linear' and 'cosine' schedules")
    return {**out, "t_eps": float(schedule.t_eps), "t_max": float(schedule.t_max)}


def _dtype(value, where="") -> str:
    dtype = getattr(torch, str(value), None) if isinstance(value, str) else None
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        _fail(where, f"dtype must name a floating-point torch dtype (float32, float64, ...), got {value!r}")
    return value


class _Config:
    """What both policy kinds share: dict round trip, validation, observation layout."""

    kind: ClassVar[str]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (``kind`` first); :meth:`from_dict` reads it back."""
        out = {"kind": self.kind}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("in_keys", "out_keys"):
                value = [_key_json(k) for k in value]
            elif f.name == "encoder":
                value = _encoder_to_dict(value)
            elif f.name == "normalization":
                value = None if value is None else value.to_dict()
            elif dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], limits: PolicyLimits = DEFAULT_LIMITS):
        """A validated config from ``data`` (e.g. parsed JSON): unknown or missing keys, out-of-bound
        sizes and step counts, non-finite numbers and inconsistent shapes raise
        :class:`PolicyConfigError` naming the key; nothing is built."""
        if isinstance(data, Mapping) and data.get("kind", cls.kind) != cls.kind:
            _fail("", f"expected a {cls.kind!r} policy config, got kind={data.get('kind')!r}")
        return cls(**_check_fields(data, cls, f"{cls.kind} policy config")).validate(limits)

    @property
    def action_numel(self) -> int:
        return math.prod(self.action_shape)

    @property
    def obs_steps(self) -> int:
        """Observation history length (1 without a history axis)."""
        if self.encoder is not None:
            return getattr(self.encoder, "obs_steps", None) or (self.encoder.in_shape[0]
                                                                if len(self.encoder.in_shape) > 1 else 1)
        return self.obs_shape[0] if self.obs_shape is not None and len(self.obs_shape) > 1 else 1

    @property
    def horizon(self) -> int:
        """Action chunk length (1 for a single action)."""
        return math.prod(self.action_shape[:-1]) if len(self.action_shape) > 1 else 1

    def observation_spec(self) -> dict:
        """``{key: (shape, dtype)}`` of one raw observation (no batch dims): what the policy reads."""
        if self.encoder is None:
            return {self.in_keys[0]: (tuple(self.obs_shape), "float32")}
        spec = self.encoder.observation_spec()
        if None in spec:
            spec = {self.in_keys[0]: spec[None]}
        return spec

    def _validate_common(self, limits, where) -> dict:
        out = {}
        out["action_shape"] = _shape(self.action_shape, "action_shape", limits.max_action_numel, where)
        out["encoder"] = _encoder_from_dict(self.encoder, limits)
        if self.obs_shape is not None:
            out["obs_shape"] = _shape(self.obs_shape, "obs_shape", limits.max_observation_numel, where)
        elif out["encoder"] is None:
            _fail(where, "obs_shape is required without an encoder")
        else:
            out["obs_shape"] = None
        if out["encoder"] is not None and out["obs_shape"] is not None:
            _fail(where, "give obs_shape or an encoder, not both (the encoder sets what the policy reads)")
        n = math.prod(out["action_shape"])
        for name in ("action_low", "action_high"):
            value = getattr(self, name)
            out[name] = None if value is None else _floats(value, name, n, where)
        if out["action_low"] is not None and out["action_high"] is not None and not all(
                lo <= hi for lo, hi in zip(out["action_low"], out["action_high"])):
            _fail(where, "action_low must be <= action_high everywhere")
        out["action_steps"] = None if self.action_steps is None else _int(
            self.action_steps, "action_steps", 1, math.prod(out["action_shape"][:-1]) if len(out["action_shape"]) > 1
            else 1, where)
        out["dtype"] = _dtype(self.dtype, where)
        norm = self.normalization
        if norm is not None and not isinstance(norm, Normalization):
            norm = Normalization.from_dict(norm, limits)
        elif norm is not None:
            norm = Normalization.from_dict(norm.to_dict(), limits)
        out["normalization"] = norm
        return out

    def _check_layout(self, where) -> None:
        """Keys and shapes of the normalisation statistics against the observation and the action."""
        spec = self.observation_spec()
        if len(spec) != len(self.in_keys) or (self.encoder is not None and isinstance(self.encoder,
                                                                                       ObservationEncoderConfig)
                                              and list(spec) != list(self.in_keys)):
            _fail(where, f"in_keys {self.in_keys} do not match the observation keys {list(spec)} of the encoder")
        if self.normalization is None:
            return
        for key, stats in self.normalization.observation.items():
            if key not in spec:
                _fail(where, f"normalization.observation has key {key!r}, which the policy does not read "
                             f"(it reads {list(spec)})")
            shape, dtype = spec[key]
            if dtype != "float32":
                _fail(where, f"normalization.observation[{key!r}]: {key!r} holds {dtype} images, which are not "
                             "normalised by statistics")
            if not (_trailing(stats.shape, shape) or math.prod(stats.shape) == math.prod(shape)):
                _fail(where, f"normalization.observation[{key!r}] has shape {stats.shape}, expected a trailing part "
                             f"of the observation shape {list(shape)} or {math.prod(shape)} entries")
        action = self.normalization.action
        if action is not None and not (_trailing(action.shape, self.action_shape)
                                       or math.prod(action.shape) == self.action_numel):
            _fail(where, f"normalization.action has shape {action.shape}, expected a trailing part of the action "
                         f"shape {self.action_shape}")


def _default_in_keys(in_keys, encoder) -> list:
    """The default ``["observation"]`` with an :class:`ObservationEncoderConfig` means its keys."""
    if isinstance(encoder, ObservationEncoderConfig) and in_keys == ["observation"]:
        return list(encoder.observation_spec())
    return in_keys


@dataclass
class DiffusionPolicyConfig(_Config):
    """A :class:`~torchrl_cdp.ContractiveDiffusionActor`, its sampler and its normalisation.

    Fields mirror the actor's arguments (see its docstring): ``action_shape`` (``[action_dim]``
    or a chunk ``[horizon, action_dim]``), ``obs_shape`` (``[obs_dim]`` or a history
    ``[obs_steps, obs_dim]``; ``None`` with an ``encoder``), ``denoiser`` / ``denoiser_kwargs`` (the
    backbone by name, its defaults filled in), ``encoder`` (an :class:`ObservationEncoderConfig` or
    :class:`MLPEncoderConfig`), ``schedule`` (``{"name": "linear", "beta_min", "beta_max", "t_eps",
    "t_max"}`` or a name), the sampler settings, the clipping bounds ``action_low`` /
    ``action_high`` (flat lists of ``prod(action_shape)`` numbers, or a number). ``action_steps``
    is how many actions of a chunk are executed before re-planning (receding horizon); it is
    information for the robot loop, the actor does not read it. ``normalization`` holds the
    statistics of the raw observations and actions.
    """

    action_shape: list[int]
    obs_shape: list[int] | None = None
    in_keys: list = field(default_factory=lambda: ["observation"])
    out_keys: list = field(default_factory=lambda: ["action"])
    denoiser: str = "dql_mlp"
    denoiser_kwargs: dict = field(default_factory=dict)
    encoder: ObservationEncoderConfig | MLPEncoderConfig | None = None
    schedule: dict | str = field(default_factory=lambda: {"name": "linear"})
    prediction: str = "epsilon"
    solver: str = "dpmsolver++_2m"
    num_steps: int = 15
    time_spacing: str = "logsnr"
    clip_denoised: bool = True
    num_extra_steps: int = 0
    temperature: float = 1.0
    action_low: list[float] | float | None = None
    action_high: list[float] | float | None = None
    action_steps: int | None = None
    dtype: str = "float32"
    normalization: Normalization | None = None
    kind: ClassVar[str] = "diffusion"

    def validate(self, limits: PolicyLimits = DEFAULT_LIMITS) -> DiffusionPolicyConfig:
        """A checked copy with every default filled in (see :meth:`from_dict`)."""
        from ..diffusion.samplers import SAMPLERS
        from .actor import PREDICTIONS

        w = "diffusion policy config"
        out = self._validate_common(limits, w)
        if out["encoder"] is None and out["obs_shape"] is not None and out["obs_shape"] == [0]:
            _fail(w, "obs_shape [0] (an unconditional actor) cannot be deployed")
        in_keys = _default_in_keys(_keys(self.in_keys, "in_keys", limits, w), out["encoder"])
        out_keys = _keys(self.out_keys, "out_keys", limits, w)
        if len(out_keys) != 1 or (len(in_keys) > 1 and out["encoder"] is None):
            _fail(w, f"expected one out_key and one in_key (several in_keys need an encoder), got in_keys={in_keys}, "
                     f"out_keys={out_keys}")
        config = DiffusionPolicyConfig(
            action_shape=out["action_shape"], obs_shape=out["obs_shape"], in_keys=in_keys, out_keys=out_keys,
            denoiser=self.denoiser, denoiser_kwargs=_denoiser_kwargs(self.denoiser, self.denoiser_kwargs, limits, w),
            encoder=out["encoder"], schedule=_schedule(self.schedule, w),
            prediction=_choice(self.prediction, "prediction", PREDICTIONS, w),
            solver=_choice(self.solver, "solver", SAMPLERS, w),
            num_steps=_int(self.num_steps, "num_steps", 1, limits.max_num_steps, w),
            time_spacing=_choice(self.time_spacing, "time_spacing", ("logsnr", "uniform"), w),
            clip_denoised=_bool(self.clip_denoised, "clip_denoised", w),
            num_extra_steps=_int(self.num_extra_steps, "num_extra_steps", 0, limits.max_extra_steps, w),
            temperature=_float(self.temperature, "temperature", 0.0, limits.max_temperature, w),
            action_low=out["action_low"], action_high=out["action_high"], action_steps=out["action_steps"],
            dtype=out["dtype"], normalization=out["normalization"])
        if config.denoiser in ("dit", "unet") and len(config.action_shape) < 1:
            _fail(w, f"the {config.denoiser!r} backbone needs an action shape [horizon, action_dim]")
        if config.denoiser == "unet":
            levels = len(config.denoiser_kwargs["down_dims"])
            if config.horizon % 2 ** (levels - 1):
                _fail(w, f"the UNet's {levels} levels need a horizon that is a multiple of {2 ** (levels - 1)}, "
                         f"got action_shape {config.action_shape}")
        config._check_layout(w)
        return config


@dataclass
class GMMPolicyConfig(_Config):
    """robomimic's BC-GMM (:func:`~torchrl_cdp.modules.gmm.make_gmm_actor`) and its normalisation.

    ``obs_shape`` is the full trailing observation shape (``[obs_steps, obs_dim]`` with a history);
    ``action_low`` / ``action_high`` are the (finite) bounds the component means are squashed into.
    """

    action_shape: list[int]
    obs_shape: list[int] | None = None
    in_keys: list = field(default_factory=lambda: ["observation"])
    encoder: ObservationEncoderConfig | MLPEncoderConfig | None = None
    num_modes: int = 5
    hidden_dim: int = 1024
    num_layers: int = 2
    min_std: float = 1e-4
    low_noise_eval: bool = True
    action_low: list[float] | float = -1.0
    action_high: list[float] | float = 1.0
    action_steps: int | None = None
    dtype: str = "float32"
    normalization: Normalization | None = None
    kind: ClassVar[str] = "gmm"

    def validate(self, limits: PolicyLimits = DEFAULT_LIMITS) -> GMMPolicyConfig:
        w = "gmm policy config"
        out = self._validate_common(limits, w)
        if out["action_low"] is None or out["action_high"] is None or not all(
                lo < hi for lo, hi in zip(out["action_low"], out["action_high"])):
            _fail(w, "action_low and action_high must be finite with action_low < action_high (the means are "
                     "tanh-squashed into them)")
        in_keys = _default_in_keys(_keys(self.in_keys, "in_keys", limits, w), out["encoder"])
        config = GMMPolicyConfig(
            action_shape=out["action_shape"], obs_shape=out["obs_shape"], in_keys=in_keys, encoder=out["encoder"],
            num_modes=_int(self.num_modes, "num_modes", 1, limits.max_modes, w),
            hidden_dim=_int(self.hidden_dim, "hidden_dim", 1, limits.max_width, w),
            num_layers=_int(self.num_layers, "num_layers", 0, limits.max_layers, w),
            min_std=_float(self.min_std, "min_std", 0.0, 1e3, w, low_open=True),
            low_noise_eval=_bool(self.low_noise_eval, "low_noise_eval", w), action_low=out["action_low"],
            action_high=out["action_high"], action_steps=out["action_steps"], dtype=out["dtype"],
            normalization=out["normalization"])
        config._check_layout(w)
        return config


POLICY_CONFIGS = {"diffusion": DiffusionPolicyConfig, "gmm": GMMPolicyConfig}


def policy_config_from_dict(data: Mapping[str, Any], limits: PolicyLimits = DEFAULT_LIMITS):
    """The validated :class:`DiffusionPolicyConfig` or :class:`GMMPolicyConfig` of ``data["kind"]``."""
    if not isinstance(data, Mapping):
        _fail("", f"a policy config must be a JSON object, got {type(data).__name__}")
    kind = data.get("kind")
    if kind not in POLICY_CONFIGS:
        _fail("", f"policy config kind must be one of {sorted(POLICY_CONFIGS)}, got {kind!r}")
    return POLICY_CONFIGS[kind].from_dict(data, limits)


# --- building and describing actors ----------------------------------------------------------------

def build_actor(config: DiffusionPolicyConfig | GMMPolicyConfig | Mapping[str, Any],
                limits: PolicyLimits = DEFAULT_LIMITS) -> nn.Module:
    """The actor ``config`` describes (a :class:`~torchrl_cdp.ContractiveDiffusionActor` or a
    :class:`~torchrl_cdp.modules.gmm.GaussianMixtureActor`), freshly initialised, in ``config.dtype``;
    ``actor.config`` gives the config back (with the live sampler settings)."""
    if isinstance(config, Mapping):
        config = policy_config_from_dict(config, limits)
    else:
        config = config.validate(limits)
    encoder = None if config.encoder is None else build_encoder(config.encoder)
    if config.kind == "diffusion":
        from .actor import ContractiveDiffusionActor

        actor = ContractiveDiffusionActor(
            tuple(config.action_shape), None if config.obs_shape is None else tuple(config.obs_shape),
            in_keys=config.in_keys, out_keys=config.out_keys, schedule=_make_schedule(config.schedule),
            prediction=config.prediction, solver=config.solver, num_steps=config.num_steps,
            time_spacing=config.time_spacing,
            action_low=None if config.action_low is None else _bound_tensor(config.action_low, config.action_shape),
            action_high=None if config.action_high is None else _bound_tensor(config.action_high, config.action_shape),
            clip_denoised=config.clip_denoised, num_extra_steps=config.num_extra_steps,
            temperature=config.temperature, observation_encoder=encoder, denoiser_type=config.denoiser,
            denoiser_kwargs=dict(config.denoiser_kwargs))
    else:
        from .gmm import make_gmm_actor

        shape = tuple(config.action_shape)
        actor = make_gmm_actor(shape, None if config.obs_shape is None else tuple(config.obs_shape),
                               observation_encoder=encoder, in_keys=config.in_keys, num_modes=config.num_modes,
                               hidden_dim=config.hidden_dim, num_layers=config.num_layers, min_std=config.min_std,
                               low_noise_eval=config.low_noise_eval,
                               action_low=_bound_tensor(config.action_low, shape),
                               action_high=_bound_tensor(config.action_high, shape))
        if encoder is not None and actor.in_keys != config.in_keys:
            raise PolicyConfigError(f"gmm policy config: in_keys {config.in_keys} differ from the encoder's "
                                    f"{actor.in_keys}")
    actor._policy_extras = {"action_steps": config.action_steps, "normalization": config.normalization}
    return actor.to(getattr(torch, config.dtype))


def _bound_tensor(values, shape) -> torch.Tensor:
    # on the CPU even under a meta-device context: the actors compare their bounds when built
    return torch.tensor(values, dtype=torch.float32, device="cpu").reshape(shape)


def _extras(actor) -> dict:
    return getattr(actor, "_policy_extras", None) or {"action_steps": None, "normalization": None}


def _encoder_config(encoder, where):
    if encoder is None:
        return None
    config = getattr(encoder, "config", None)
    if not isinstance(config, (ObservationEncoderConfig, MLPEncoderConfig)):
        raise PolicyConfigError(
            f"{where}: its observation_encoder ({type(encoder).__module__}.{type(encoder).__qualname__}) has no "
            "config: build it with torchrl_cdp.modules.policy_config.build_encoder(ObservationEncoderConfig(...)) "
            "(or the whole actor with build_actor) so that the policy can be rebuilt")
    return config


def _param_dtype(module) -> str:
    param = next(module.parameters(), None)
    return "float32" if param is None else str(param.dtype).removeprefix("torch.")


def _bounds(tensor) -> list[float] | None:
    return None if tensor is None else tensor.detach().cpu().reshape(-1).to(torch.float64).tolist()


def policy_config_of(actor: nn.Module) -> DiffusionPolicyConfig | GMMPolicyConfig:
    """The current description of ``actor``: what it was built from (``build_actor``, or its
    constructor's backbone name and kwargs and its encoder's config) with its live sampler settings
    (``num_steps``, ``temperature``, ``schedule`` ... as they are now). Raises
    :class:`PolicyConfigError` for an actor that cannot be rebuilt from a description (a custom
    backbone, schedule or encoder)."""
    from .actor import ContractiveDiffusionActor
    from .gmm import GaussianMixtureActor

    if isinstance(actor, ContractiveDiffusionActor):
        where = "cannot describe this ContractiveDiffusionActor"
        spec = getattr(actor, "_denoiser_spec", None)
        if spec is None:
            raise PolicyConfigError(
                f"{where}: its denoiser is a {type(actor.denoiser).__module__}.{type(actor.denoiser).__qualname__} "
                "module given to the constructor; a policy config covers the built-in backbones (denoiser_type= "
                "'dql_mlp', 'residual_mlp', 'dit' or 'unet' with denoiser_kwargs); save a custom backbone's "
                "state_dict in a torchrl_cdp checkpoint instead")
        if actor.obs_shape == (0,):
            raise PolicyConfigError(f"{where}: it is unconditional (obs_dim=0); a policy maps observations to "
                                    "actions, so the actor needs obs_dim=... or an observation_encoder")
        encoder = _encoder_config(actor.observation_encoder, where)
        extras = _extras(actor)
        config = DiffusionPolicyConfig(
            action_shape=list(actor.action_shape),
            obs_shape=None if encoder is not None else (None if actor.obs_shape is None else list(actor.obs_shape)),
            in_keys=list(actor.in_keys), out_keys=list(actor.out_keys), denoiser=spec[0],
            denoiser_kwargs=dict(spec[1]), encoder=encoder, schedule=_schedule_of(actor.schedule),
            prediction=actor.prediction, solver=actor.solver, num_steps=actor.num_steps,
            time_spacing=actor.time_spacing, clip_denoised=bool(actor.clip_denoised),
            num_extra_steps=actor.num_extra_steps, temperature=float(actor.temperature),
            action_low=_bounds(actor.action_low), action_high=_bounds(actor.action_high),
            action_steps=extras["action_steps"], dtype=_param_dtype(actor), normalization=extras["normalization"])
        if config.obs_shape is None and encoder is None:
            raise PolicyConfigError(f"{where}: it has neither obs_dim nor an observation_encoder")
    elif isinstance(actor, GaussianMixtureActor):
        head = actor.head
        where = "cannot describe this GaussianMixtureActor"
        extras = _extras(actor)
        if not hasattr(head, "hidden_dim"):
            raise PolicyConfigError(f"{where}: build it with make_gmm_actor")
        config = GMMPolicyConfig(
            action_shape=list(head.action_shape), obs_shape=None if head.obs_shape is None else list(head.obs_shape),
            in_keys=list(head.in_keys), encoder=_encoder_config(head.observation_encoder, where),
            num_modes=head.num_modes, hidden_dim=head.hidden_dim, num_layers=head.num_layers, min_std=head.min_std,
            low_noise_eval=actor.low_noise_eval, action_low=_bounds(head.action_low),
            action_high=_bounds(head.action_high), action_steps=extras["action_steps"], dtype=_param_dtype(actor),
            normalization=extras["normalization"])
    else:
        raise PolicyConfigError(f"expected a ContractiveDiffusionActor or a GaussianMixtureActor, got "
                                f"{type(actor).__module__}.{type(actor).__qualname__}")
    try:
        return config.validate(_UNBOUNDED)
    except PolicyConfigError as err:
        raise PolicyConfigError(f"cannot describe this {type(actor).__name__}: {err}") from None


# describing a live actor checks types and consistency, not size (the limits guard what is read from files)
_UNBOUNDED = PolicyLimits(max_width=1 << 62, max_layers=1 << 62, max_parameters=1 << 62, max_num_steps=1 << 62,
                          max_extra_steps=1 << 62, max_action_numel=1 << 62, max_observation_numel=1 << 62,
                          max_image_side=1 << 62, max_modes=1 << 62, max_temperature=math.inf, max_keys=1 << 62)


def with_normalization(actor: nn.Module, normalization: Normalization | None = None, *,
                       action_steps: int | None = None) -> nn.Module:
    """Attach the normalisation statistics (and ``action_steps``) to ``actor``'s config, in place."""
    previous = _extras(actor)
    extras = dict(previous)
    if normalization is not None:
        extras["normalization"] = normalization
    if action_steps is not None:
        extras["action_steps"] = action_steps
    actor._policy_extras = extras
    try:
        policy_config_of(actor)  # checks the statistics against the actor's shapes
    except PolicyConfigError:
        actor._policy_extras = previous
        raise
    return actor
