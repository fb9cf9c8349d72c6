"""Self-contained deployed policies: one file with weights, architecture and normalisation.

:func:`export_policy` writes a trained :class:`~torchrl_cdp.ContractiveDiffusionActor` to ONE
`safetensors <https://huggingface.co/docs/safetensors>`_ file: the tensors (actor weights and
buffers, observation mean/std, raw action low/high) and, in the file's string metadata, a JSON
document with everything else (architecture, solver settings, normalisation constants, the
library version and a format version). :func:`load_policy` rebuilds it in one call as a
:class:`DeployedPolicy` that maps RAW observations to RAW actions. Reading a file never runs code
(safetensors holds tensors and strings only).

The actor is trained on normalised data: observations ``(obs - mean) / (std + eps)``
(:class:`~torchrl_cdp.data.ObservationNormStats`) and actions min-max scaled to ``[-1, 1]``;
``action_scale=(low, high)`` are the raw action space's bounds, and the deployed policy returns
``low + (a + 1) / 2 * (high - low)``.

Example:
    >>> import tempfile, numpy as np, torch
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.data import ObservationNormStats
    >>> from torchrl_cdp.export import export_policy, load_policy
    >>> actor = ContractiveDiffusionActor(2, 3, num_steps=5, action_low=-1.0, action_high=1.0)
    >>> stats = ObservationNormStats(mean=torch.zeros(3), std=torch.ones(3))
    >>> path = export_policy(actor, f"{tempfile.mkdtemp()}/policy.safetensors", obs_stats=stats,
    ...                      action_scale=([0.0, -2.0], [1.0, 2.0]), metadata={"task": "demo"})
    >>> policy = load_policy(path)
    >>> policy(np.zeros(3, dtype=np.float32), deterministic=True).shape   # one raw observation
    (2,)
    >>> policy(torch.zeros(4, 3), num_samples=8).shape                    # a batch, 8 candidates
    torch.Size([4, 8, 2])
    >>> policy.metadata["task"], policy.format_version
    ('demo', 1)
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import uuid
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from .checkpoint import CheckpointError, _fsync_directory, _package_version
from .data.transforms import ObservationNormStats
from .diffusion.schedules import CosineVPSchedule, LinearVPSchedule, make_schedule
from .modules.actor import ContractiveDiffusionActor
from .nn.denoisers import DENOISERS, DQLMLPDenoiser, ResidualMLPDenoiser, make_denoiser

__all__ = ["POLICY_FORMAT", "POLICY_FORMAT_VERSION", "DeployedPolicy", "PolicyFileError", "export_policy",
           "load_policy"]

POLICY_FORMAT = "torchrl_cdp.policy"
#: bumped whenever a reader of an older version could not rebuild the policy from the file
POLICY_FORMAT_VERSION = 1
_META_KEY = POLICY_FORMAT  # the safetensors metadata entry holding the JSON document
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_HEADER_BYTES = 100_000_000  # safetensors' own limit on the JSON header


class PolicyFileError(CheckpointError):
    """A policy cannot be exported, found or read; the message names the file (or setting) and why."""


# --- what the file records about the actor -----------------------------------------------------

def _denoiser_config(denoiser: nn.Module) -> tuple[str, dict[str, int]]:
    """Name and constructor kwargs of a default backbone, read off its layers and then checked by
    rebuilding it: a backbone these kwargs do not rebuild exactly is refused."""
    kind = type(denoiser)
    if kind is DQLMLPDenoiser:
        name = "dql_mlp"
        kwargs = {"hidden_dim": denoiser.mlp[0].out_features, "num_layers": (len(denoiser.mlp) - 1) // 2,
                  "time_dim": denoiser.time_mlp[1].in_features}
    elif kind is ResidualMLPDenoiser:
        name = "residual_mlp"
        kwargs = {"hidden_dim": denoiser.inp.out_features, "num_layers": len(denoiser.layers) + 1,
                  "time_dim": denoiser.time_emb[1].in_features}
    else:
        raise PolicyFileError(
            f"cannot export a {kind.__module__}.{kind.__qualname__} denoiser: a deployed policy is rebuilt from "
            f"its config, which only the default backbones allow ({sorted(DENOISERS)}, exactly these classes, "
            "built by ContractiveDiffusionActor(denoiser_type=..., denoiser_kwargs=...)); wrap a custom "
            "backbone's state_dict in a torchrl_cdp checkpoint instead"
        )
    rebuilt = make_denoiser(name, denoiser.action_dim, denoiser.cond_dim, **kwargs)
    got = {k: tuple(v.shape) for k, v in denoiser.state_dict().items()}
    expected = {k: tuple(v.shape) for k, v in rebuilt.state_dict().items()}
    time_scale = {m.scale for m in denoiser.modules() if hasattr(m, "freqs")}
    if got != expected or time_scale != {1000.0}:
        raise PolicyFileError(
            f"cannot export this {name} denoiser: its layers were changed after construction, so "
            f"make_denoiser({name!r}, {denoiser.action_dim}, {denoiser.cond_dim}, **{kwargs}) does not rebuild it"
        )
    return name, kwargs


def _schedule_config(schedule) -> dict[str, Any]:
    kind = type(schedule)
    if kind is LinearVPSchedule:
        config = {"name": "linear", "beta_min": float(schedule.beta_min), "beta_max": float(schedule.beta_max)}
    elif kind is CosineVPSchedule:
        config = {"name": "cosine", "s": float(schedule.s), "t_clip": float(schedule.t_clip)}
    else:
        raise PolicyFileError(
            f"cannot export a {kind.__module__}.{kind.__qualname__} schedule: a deployed policy supports the "
            "built-in 'linear' and 'cosine' schedules"
        )
    return {**config, "t_eps": float(schedule.t_eps), "t_max": float(schedule.t_max)}


def _build_schedule(config: Mapping[str, Any]):
    name = config["name"]
    params = {"linear": ("beta_min", "beta_max"), "cosine": ("s", "t_clip")}.get(name)
    if params is None:
        raise ValueError(f"unknown schedule {name!r}")
    schedule = make_schedule(name, **{p: float(config[p]) for p in params})
    schedule.t_eps, schedule.t_max = float(config["t_eps"]), float(config["t_max"])
    return schedule


def _key_to_json(key):
    return key if isinstance(key, str) else list(key)


def _key_from_json(key):
    return key if isinstance(key, str) else tuple(key)


def _actor_config(actor: ContractiveDiffusionActor) -> dict[str, Any]:
    if actor.observation_encoder is not None:
        raise PolicyFileError(
            "cannot export an actor with an observation_encoder: a deployed policy is rebuilt from its config, "
            "which covers flat (or fixed-shape) observations fed to the default backbones only"
        )
    if actor.obs_shape is None or actor.obs_shape == (0,):
        raise PolicyFileError(
            f"cannot export an actor with obs_dim={actor.obs_shape!r}: a deployed policy maps observations to "
            "actions, so the actor needs a fixed observation shape (obs_dim=...)"
        )
    denoiser_type, denoiser_kwargs = _denoiser_config(actor.denoiser)
    params = list(actor.parameters())
    return {
        "action_shape": list(actor.action_shape),
        "obs_shape": list(actor.obs_shape),
        "in_keys": [_key_to_json(k) for k in actor.in_keys],
        "out_keys": [_key_to_json(k) for k in actor.out_keys],
        "denoiser_type": denoiser_type,
        "denoiser_kwargs": denoiser_kwargs,
        "schedule": _schedule_config(actor.schedule),
        "prediction": actor.prediction,
        "solver": actor.solver,
        "num_steps": actor.num_steps,
        "time_spacing": actor.time_spacing,
        "clip_denoised": bool(actor.clip_denoised),
        "num_extra_steps": actor.num_extra_steps,
        "temperature": actor.temperature,
        "has_action_low": actor.action_low is not None,
        "has_action_high": actor.action_high is not None,
        "dtype": str(params[0].dtype).removeprefix("torch.") if params else "float32",
    }


def _build_actor(config: Mapping[str, Any]) -> ContractiveDiffusionActor:
    shape = tuple(config["action_shape"])
    # placeholders with the right shape: load_state_dict fills in the saved bounds
    low = torch.zeros(shape) if config["has_action_low"] else None
    high = torch.zeros(shape) if config["has_action_high"] else None
    actor = ContractiveDiffusionActor(
        shape, tuple(config["obs_shape"]),
        in_keys=[_key_from_json(k) for k in config["in_keys"]],
        out_keys=[_key_from_json(k) for k in config["out_keys"]],
        schedule=_build_schedule(config["schedule"]), prediction=config["prediction"], solver=config["solver"],
        num_steps=int(config["num_steps"]), time_spacing=config["time_spacing"],
        action_low=low, action_high=high, clip_denoised=bool(config["clip_denoised"]),
        num_extra_steps=int(config["num_extra_steps"]), temperature=float(config["temperature"]),
        denoiser_type=config["denoiser_type"], denoiser_kwargs=dict(config["denoiser_kwargs"]),
    )
    dtype = getattr(torch, str(config["dtype"]), None)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must name a floating-point torch dtype, got {config['dtype']!r}")
    return actor.to(dtype)


# --- normalisation arguments -------------------------------------------------------------------

def _as_obs_stats(obs_stats, obs_shape) -> ObservationNormStats | None:
    if obs_stats is None:
        return None
    if isinstance(obs_stats, Mapping):
        obs_stats = ObservationNormStats.from_state_dict(obs_stats)
    if not isinstance(obs_stats, ObservationNormStats):
        raise PolicyFileError(f"obs_stats must be an ObservationNormStats or its state_dict, got {type(obs_stats).__name__}")
    numel = math.prod(obs_shape)
    if obs_stats.mean.numel() != numel:
        raise PolicyFileError(
            f"obs_stats has mean of shape {tuple(obs_stats.mean.shape)}, expected {numel} entries "
            f"(the actor's observation shape {tuple(obs_shape)})"
        )
    mean = obs_stats.mean.detach().to(torch.float32).reshape(obs_shape)
    std = obs_stats.std.detach().to(torch.float32).reshape(obs_shape)
    if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std >= 0).all()):
        raise PolicyFileError("obs_stats must hold finite means and finite, non-negative stds")
    return ObservationNormStats(mean=mean.cpu(), std=std.cpu(), eps=obs_stats.eps)


def _as_action_scale(action_scale, action_shape) -> tuple[torch.Tensor, torch.Tensor] | None:
    if action_scale is None:
        return None
    if isinstance(action_scale, Bounded):
        low, high = action_scale.space.low, action_scale.space.high
    elif isinstance(action_scale, Mapping):
        missing = [key for key in ("low", "high") if key not in action_scale]
        if missing:
            raise PolicyFileError(f"action_scale dict lacks {missing}; expected keys 'low' and 'high', "
                                  f"got {sorted(map(str, action_scale))}")
        low, high = action_scale["low"], action_scale["high"]
    else:
        try:
            low, high = action_scale
        except (TypeError, ValueError):
            raise PolicyFileError(
                "action_scale must be (low, high) of the raw action space, a {'low', 'high'} dict or a Bounded spec, "
                f"got {type(action_scale).__name__}"
            ) from None
    try:
        low = torch.as_tensor(np.asarray(low, dtype=np.float32)).expand(action_shape).clone()
        high = torch.as_tensor(np.asarray(high, dtype=np.float32)).expand(action_shape).clone()
    except (RuntimeError, ValueError, TypeError) as err:
        raise PolicyFileError(
            f"action_scale low/high must broadcast to the action shape {tuple(action_shape)}: {err}") from None
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (low < high).all()):
        raise PolicyFileError(f"action_scale needs finite bounds with low < high everywhere, got low={low} high={high}")
    return low, high


# --- the deployed policy ------------------------------------------------------------------------

class DeployedPolicy(TensorDictModuleBase):
    """A :class:`~torchrl_cdp.ContractiveDiffusionActor` with its normalisation: RAW observations
    in, RAW actions out.

    ``policy(obs)`` takes a numpy array, a tensor or a nested list of shape ``obs_shape`` (one
    observation) or ``[*batch, *obs_shape]`` and returns actions of shape ``[*batch, *action_shape]``
    (``[*batch, num_samples, *action_shape]`` with ``num_samples``): a float32 numpy array for numpy
    or list input, a tensor on the input's device and of its floating dtype for tensor input.
    ``policy(tensordict)`` reads the raw observation at ``in_keys[0]`` and writes the raw action at
    ``out_keys[0]``, as any TorchRL policy. An observation of the wrong shape, of a non-numeric dtype
    or holding NaN / inf raises ``ValueError``; an actor with clip bounds keeps every action within
    them (mapped into ``action_scale``).

    Args:
        actor: the trained actor (it sees normalised observations and produces normalised actions).

    Keyword Args:
        obs_stats: observation mean/std (:class:`~torchrl_cdp.data.ObservationNormStats`); ``None``
            feeds raw observations.
        action_scale: ``(low, high)`` of the raw action space; ``None`` returns the actor's actions.
        deterministic: default for calls that pass none: ``True`` starts the solver from the zero
            latent (``ExplorationType.DETERMINISTIC``), ``False`` from ``N(0, temperature^2 I)``,
            ``None`` follows TorchRL's current exploration type (random when unset).
        metadata: free-form JSON-compatible dict saved with the policy.
    """

    def __init__(self, actor: ContractiveDiffusionActor, *, obs_stats: ObservationNormStats | None = None,
                 action_scale=None, deterministic: bool | None = None, metadata: Mapping[str, Any] | None = None):
        super().__init__()
        if not isinstance(actor, ContractiveDiffusionActor):
            raise TypeError(f"actor must be a ContractiveDiffusionActor, got {type(actor).__name__}")
        if actor.obs_shape is None or actor.obs_shape == (0,):
            raise ValueError("a deployed policy needs an actor with a fixed observation shape, "
                             f"got obs_shape={actor.obs_shape}")
        self.actor = actor
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        self.obs_stats = _as_obs_stats(obs_stats, actor.obs_shape)
        scale = _as_action_scale(action_scale, actor.action_shape)
        self.register_buffer("action_scale_low", None if scale is None else scale[0])
        self.register_buffer("action_scale_high", None if scale is None else scale[1])
        self.deterministic = deterministic
        self.metadata = dict(metadata or {})
        self.format_version = POLICY_FORMAT_VERSION
        self.library_version = _package_version()

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.actor.obs_shape)

    @property
    def action_shape(self) -> tuple[int, ...]:
        return tuple(self.actor.action_shape)

    @property
    def action_low(self) -> torch.Tensor | None:
        """Raw action lower bound (``action_scale``'s low, else the actor's clip bound), shape ``action_shape``."""
        if self.action_scale_low is not None:
            return self.action_scale_low
        return None if self.actor.action_low is None else self.actor.action_low.reshape(self.action_shape)

    @property
    def action_high(self) -> torch.Tensor | None:
        """Raw action upper bound, shape ``action_shape``."""
        if self.action_scale_high is not None:
            return self.action_scale_high
        return None if self.actor.action_high is None else self.actor.action_high.reshape(self.action_shape)

    def normalize_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """``(obs - mean) / (std + eps)``, or ``obs`` without stats."""
        return observation if self.obs_stats is None else self.obs_stats.normalize(observation)

    def denormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """``low + (a + 1) / 2 * (high - low)`` (min-max scaling undone), or ``a`` without a scale."""
        if self.action_scale_low is None:
            return action
        low, high = self.action_scale_low.to(action), self.action_scale_high.to(action)
        return low + (action + 1.0) * 0.5 * (high - low)

    def _is_deterministic(self, deterministic: bool | None) -> bool:
        deterministic = self.deterministic if deterministic is None else deterministic
        if deterministic is None:
            return exploration_type() not in (None, ExplorationType.RANDOM)
        return bool(deterministic)

    @torch.no_grad()
    def act(self, observation, *, num_samples: int | None = None, deterministic: bool | None = None,
            noise: torch.Tensor | None = None, generator: torch.Generator | None = None):
        """Raw actions for raw ``observation`` (see the class docstring for shapes and types).

        ``noise`` replaces the initial latent (normalised action space, ``[n, prod(action_shape)]``
        with ``n`` the number of actions drawn); ``generator`` seeds the random latent.
        """
        as_numpy = not isinstance(observation, torch.Tensor)
        ref = next(self.actor.parameters())
        if as_numpy:
            array = np.asarray(observation)
            if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
                raise ValueError(f"observation must hold real numbers, got dtype {array.dtype}")
            obs = torch.as_tensor(array).to(device=ref.device, dtype=ref.dtype)
        else:
            dtype = observation.dtype if observation.is_floating_point() else ref.dtype
            out = {"device": observation.device, "dtype": dtype}
            obs = observation.to(device=ref.device, dtype=ref.dtype)
        n = len(self.observation_shape)
        if tuple(obs.shape[obs.ndim - n:]) != self.observation_shape:
            raise ValueError(f"observation must have shape {self.observation_shape} or "
                             f"[*batch, *{self.observation_shape}], got {tuple(obs.shape)}")
        if num_samples is not None and (not isinstance(num_samples, int) or num_samples < 1):
            raise ValueError(f"num_samples must be a positive int or None, got {num_samples!r}")
        if not bool(torch.isfinite(obs).all()):
            raise ValueError("observation holds NaN or inf values: a deployed policy refuses them rather than "
                             "return NaN actions")
        deterministic = self._is_deterministic(deterministic)
        count = math.prod(obs.shape[: obs.ndim - n]) * (num_samples or 1)
        shape = (count, self.actor.action_numel)
        if noise is not None and (not isinstance(noise, torch.Tensor) or noise.numel() != math.prod(shape)
                                  or not noise.is_floating_point()):
            got = (f"shape {tuple(noise.shape)}, dtype {noise.dtype}" if isinstance(noise, torch.Tensor)
                   else type(noise).__name__)
            raise ValueError(f"noise must be a floating-point tensor of {list(shape)} latents (one per action drawn), "
                             f"got {got}")
        if noise is None:  # drawn here, so the actor does not read TorchRL's process-wide exploration type
            noise = (torch.zeros(shape, device=ref.device, dtype=ref.dtype) if deterministic else
                     self.actor.temperature * torch.randn(shape, generator=generator, dtype=ref.dtype).to(ref.device))
        # DDPM draws noise at every step and still reads the exploration type
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        context = set_exploration_type(mode) if self.actor.solver == "ddpm" else contextlib.nullcontext()
        with context:
            action = self.actor.sample(self.normalize_observation(obs), noise.to(device=ref.device, dtype=ref.dtype),
                                       num_samples=num_samples, generator=generator)
        action = self.denormalize_action(action)
        return action.cpu().numpy().astype(np.float32, copy=False) if as_numpy else action.to(**out)

    def forward(self, observation, **kwargs):
        """``act(observation, **kwargs)``, or for a TensorDict: writes ``out_keys[0]`` from ``in_keys[0]``."""
        if isinstance(observation, TensorDictBase):
            tensordict = observation
            obs = tensordict.get(self.in_keys[0], None)
            if obs is None:
                raise KeyError(f"DeployedPolicy expected key {self.in_keys[0]!r} in the input tensordict, "
                               f"found keys {list(tensordict.keys(True, True))}")
            tensordict.set(self.out_keys[0], self.act(obs, **kwargs))
            return tensordict
        return self.act(observation, **kwargs)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(observation_shape={self.observation_shape}, action_shape={self.action_shape}, "
                f"obs_stats={self.obs_stats is not None}, action_scale={self.action_scale_low is not None}, "
                f"solver={self.actor.solver!r}, num_steps={self.actor.num_steps})")


# --- writing and reading -------------------------------------------------------------------------

def _json_document(config: dict, path) -> str:
    try:
        return json.dumps(config, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise PolicyFileError(f"cannot export {path}: metadata must be JSON-compatible (str keys; str, number, "
                              f"bool, None, list and dict values; finite floats): {err}") from None


def export_policy(actor: ContractiveDiffusionActor | nn.Module, path: str | os.PathLike, *,
                  obs_stats: ObservationNormStats | Mapping[str, torch.Tensor] | None = None,
                  action_scale=None, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``actor`` and its normalisation to ONE self-contained safetensors file at ``path``.

    Args:
        actor: a :class:`~torchrl_cdp.ContractiveDiffusionActor` with a default backbone
            (``"dql_mlp"`` / ``"residual_mlp"``), an :class:`~torchrl_cdp.EMA` of one (its copy is
            exported) or a :class:`DeployedPolicy` (its normalisation is kept unless given here).
        path: destination file (conventionally ``*.safetensors``); written atomically.

    Keyword Args:
        obs_stats: the observation normalisation the actor was trained with.
        action_scale: ``(low, high)`` of the RAW action space (or a ``Bounded`` spec, or a dict):
            the actor's ``[-1, 1]`` actions are mapped to it.
        metadata: JSON-compatible dict stored as is (task name, training step, scores ...).

    Raises:
        PolicyFileError: the actor cannot be rebuilt from a config (custom backbone or schedule,
            observation encoder, unconditional actor), or an argument is malformed; nothing is written.
    """
    from safetensors.torch import save as safetensors_save

    path = Path(path)
    deterministic = None
    if isinstance(actor, DeployedPolicy):
        obs_stats = actor.obs_stats if obs_stats is None else obs_stats
        if action_scale is None and actor.action_scale_low is not None:
            action_scale = (actor.action_scale_low, actor.action_scale_high)
        metadata = actor.metadata if metadata is None else metadata
        deterministic = actor.deterministic
        actor = actor.actor
    elif type(actor).__name__ == "EMA" and isinstance(getattr(actor, "module", None), ContractiveDiffusionActor):
        actor = actor.module
    if type(actor) is not ContractiveDiffusionActor:
        raise PolicyFileError(f"cannot export {path}: expected a ContractiveDiffusionActor (or an EMA of one), got "
                              f"{type(actor).__module__}.{type(actor).__qualname__}; for a QSelectionActor export its actor")
    config = _actor_config(actor)
    stats = _as_obs_stats(obs_stats, actor.obs_shape)
    scale = _as_action_scale(action_scale, actor.action_shape)
    tensors = {f"actor.{k}": v.detach().cpu().clone().contiguous() for k, v in actor.state_dict().items()}
    if stats is not None:
        tensors["observation_norm.mean"], tensors["observation_norm.std"] = stats.mean.clone(), stats.std.clone()
    if scale is not None:
        tensors["action_scale.low"], tensors["action_scale.high"] = scale
    document = _json_document({
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "torchrl_cdp_version": _package_version(),
        "torch_version": str(torch.__version__),
        "actor": config,
        "observation_norm": None if stats is None else {"eps": float(stats.eps)},
        "action_scale": scale is not None,
        "deterministic": deterministic,
        "metadata": dict(metadata or {}),
    }, path)
    blob = safetensors_save(tensors, metadata={_META_KEY: document})
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as file:
            file.write(blob)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_directory(path.parent)
    return path


def _read_document(path: Path, data: bytes) -> dict[str, Any]:
    """The JSON document of a policy file, with every way a file can be foreign or damaged named."""
    if not data:
        raise PolicyFileError(f"policy {path} is empty (0 bytes)")
    if data.startswith(_ZIP_MAGIC):
        raise PolicyFileError(f"{path} is a torch zip archive (a training checkpoint?), not an exported policy: "
                              "write one with torchrl_cdp.export.export_policy(actor, path, ...)")
    if len(data) < 8:
        raise PolicyFileError(f"{path} is not a torchrl_cdp policy: {len(data)} bytes, too short for a safetensors header")
    header_len = int.from_bytes(data[:8], "little")
    if header_len > _MAX_HEADER_BYTES or data[8:9] != b"{":
        raise PolicyFileError(f"{path} is not a torchrl_cdp policy: not a safetensors file "
                              f"(the file starts with {data[:8]!r})")
    if 8 + header_len > len(data):
        raise PolicyFileError(f"{path} is truncated: its safetensors header needs {8 + header_len} bytes, "
                              f"the file has {len(data)}")
    try:
        header = json.loads(data[8: 8 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PolicyFileError(f"{path} is not a torchrl_cdp policy: its safetensors header is not JSON ({err})") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or _META_KEY not in meta:
        found = sorted(meta) if isinstance(meta, dict) else None
        raise PolicyFileError(f"{path} is a safetensors file but not a torchrl_cdp policy: its metadata has no "
                              f"{_META_KEY!r} entry (found {found}); write one with export_policy")
    try:
        ends = [int(info["data_offsets"][1]) for key, info in header.items() if key != "__metadata__"]
    except (KeyError, TypeError, ValueError, IndexError):
        raise PolicyFileError(f"{path} is corrupt: its safetensors header has malformed tensor entries") from None
    needed = 8 + header_len + max(ends, default=0)
    if needed > len(data):
        raise PolicyFileError(f"{path} is truncated: its tensors need {needed} bytes, the file has {len(data)} "
                              "(a file cut short, e.g. by an interrupted copy)")
    try:
        document = json.loads(meta[_META_KEY])
    except (TypeError, json.JSONDecodeError) as err:
        raise PolicyFileError(f"{path} is corrupt: its {_META_KEY!r} metadata is not JSON ({err})") from None
    if not isinstance(document, dict) or document.get("format") != POLICY_FORMAT:
        raise PolicyFileError(f"{path} is corrupt: its {_META_KEY!r} metadata lacks format={POLICY_FORMAT!r}")
    version = document.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise PolicyFileError(f"{path} is corrupt: policy format version {version!r} is not a positive int")
    if version > POLICY_FORMAT_VERSION:
        raise PolicyFileError(
            f"{path} has policy format version {version} (written by torchrl_cdp "
            f"{document.get('torchrl_cdp_version', '?')}); this torchrl_cdp (version {_package_version()}) "
            f"reads versions up to {POLICY_FORMAT_VERSION}: upgrade torchrl_cdp"
        )
    return document


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu", *,
                deterministic: bool | None = None) -> DeployedPolicy:
    """Rebuild the policy written by :func:`export_policy`, ready to act on raw observations.

    Args:
        path: the exported file.
        device: where the actor lives; inputs are moved there and outputs back.
        deterministic: override the default sampling mode saved with the policy
            (see :class:`DeployedPolicy`).

    Raises:
        PolicyFileError: the file is missing, empty, truncated, not a safetensors file, a
            safetensors file not written by :func:`export_policy`, from a newer format version,
            or inconsistent with the architecture it records.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load as safetensors_load

    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy {path} does not exist (or is not a file)")
    data = path.read_bytes()
    document = _read_document(path, data)
    try:
        tensors = safetensors_load(data)
    except SafetensorError as err:
        raise PolicyFileError(f"{path} is corrupt: safetensors cannot read its tensors ({err})") from None
    try:
        actor = _build_actor(document["actor"])
        state = {k.removeprefix("actor."): v for k, v in tensors.items() if k.startswith("actor.")}
        actor.load_state_dict(state, strict=True)
        stats = None
        if document["observation_norm"] is not None:
            stats = ObservationNormStats(mean=tensors["observation_norm.mean"], std=tensors["observation_norm.std"],
                                         eps=float(document["observation_norm"]["eps"]))
        scale = (tensors["action_scale.low"], tensors["action_scale.high"]) if document["action_scale"] else None
        default = document.get("deterministic") if deterministic is None else deterministic
        policy = DeployedPolicy(actor, obs_stats=stats, action_scale=scale, deterministic=default,
                                metadata=document.get("metadata") or {})
    except PolicyFileError as err:
        raise PolicyFileError(f"{path} cannot be rebuilt: {err}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as err:
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise PolicyFileError(f"{path} is corrupt: its policy config does not rebuild the actor "
                              f"({type(err).__name__}: {detail})") from None
    policy.format_version = document["format_version"]
    policy.library_version = document.get("torchrl_cdp_version", "unknown")
    policy.eval()
    return policy.to(device)
