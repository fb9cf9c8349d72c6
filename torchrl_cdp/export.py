"""Deployed policies: the actor, its description and its normalisation, in one file or one folder.

:func:`export_policy` writes a trained :class:`~torchrl_cdp.ContractiveDiffusionActor` (any
backbone: the MLPs, DiT, UNet; with or without an observation encoder and cameras; observation
history and action chunks) or a BC-GMM actor (:func:`~torchrl_cdp.modules.gmm.make_gmm_actor`) with
its :mod:`policy description <torchrl_cdp.modules.policy_config>` (the architecture is read from the
description, never guessed from layer shapes) and its normalisation statistics, either as

* ONE `safetensors <https://huggingface.co/docs/safetensors>`_ file (``*.safetensors``): the
  tensors, and the JSON description in the file's string metadata; or
* a folder laid out as LeRobot's ``pretrained_model`` folders are: ``config.json`` (the
  description), ``model.safetensors`` (the actor's weights) and ``normalization.safetensors`` (the
  statistics, ``observation.mean``, ``observation.std``, ``action.min``, ``action.max``).

:func:`load_policy` (also ``DeployedPolicy.from_pretrained``) rebuilds either one, or the policy
saved in a training checkpoint (:func:`torchrl_cdp.checkpoint.save_checkpoint` with ``policy=``),
as a :class:`DeployedPolicy` that maps RAW observations (one array, or a dict of arrays for camera
policies) to RAW actions or action chunks. Reading never runs code (safetensors and JSON hold data
only; checkpoints are read weights-only), and the description is validated before anything is
built: unknown keys are named, sizes and step counts are bounded by
:class:`~torchrl_cdp.modules.policy_config.PolicyLimits`, numbers must be finite, and the tensors'
shapes are compared with what the description builds (on PyTorch's meta device, no memory) before
the actor is allocated; each failure is a :class:`PolicyFileError` naming the file and the key.
Files of format version 1 (MLP policies exported before descriptions existed) still load.
User guide: ``docs/export.md``.

The actor is trained on normalised data: observations ``(obs - mean) / (std + eps)``
(:class:`~torchrl_cdp.data.ObservationNormStats`) and actions min-max scaled to ``[-1, 1]``
(``action_scale=(low, high)`` or an :class:`~torchrl_cdp.data.ActionNormalizer`); the deployed
policy returns ``low + (a + 1) / 2 * (high - low)``.

Example:
    >>> import tempfile, numpy as np, torch
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.data import ObservationNormStats
    >>> from torchrl_cdp.export import DeployedPolicy, export_policy, load_policy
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
    ('demo', 2)
    >>> folder = export_policy(policy, f"{tempfile.mkdtemp()}/pretrained_model")  # the folder layout
    >>> sorted(p.name for p in folder.iterdir())
    ['config.json', 'model.safetensors', 'normalization.safetensors']
    >>> again = DeployedPolicy.from_pretrained(folder)
    >>> bool((again(torch.ones(3), deterministic=True) == policy(torch.ones(3), deterministic=True)).all())
    True
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import uuid
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.overrides import TorchFunctionMode
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from .checkpoint import CheckpointError, _fsync_directory, _load_payload, _package_version
from .data.transforms import ObservationNormStats
from .modules.actor import ContractiveDiffusionActor
from .modules.gmm import GaussianMixtureActor
from .modules.policy_config import (
    DEFAULT_LIMITS,
    ActionStats,
    DiffusionPolicyConfig,
    GMMPolicyConfig,
    Normalization,
    ObservationStats,
    PolicyConfigError,
    PolicyLimits,
    _action_stats,
    _trailing,
    build_actor,
    policy_config_from_dict,
    policy_config_of,
)

__all__ = ["CONFIG_NAME", "MODEL_NAME", "NORMALIZATION_NAME", "POLICY_FORMAT", "POLICY_FORMAT_VERSION",
           "DeployedPolicy", "PolicyFileError", "export_policy", "load_policy", "load_policy_config"]

POLICY_FORMAT = "torchrl_cdp.policy"
#: bumped whenever a reader of an older version could not rebuild the policy from the file
POLICY_FORMAT_VERSION = 2
CONFIG_NAME, MODEL_NAME, NORMALIZATION_NAME = "config.json", "model.safetensors", "normalization.safetensors"
_META_KEY = POLICY_FORMAT  # the safetensors metadata entry holding the JSON document
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_HEADER_BYTES = 16 << 20  # a policy's safetensors header is a few kB per hundred tensors
_MAX_DOCUMENT_BYTES = 1 << 20  # the JSON description (statistics travel as tensors)
_SAFETENSORS_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16}


class PolicyFileError(CheckpointError):
    """A policy cannot be exported, found or read; the message names the file (or setting) and why."""


# --- what a policy reads and returns ------------------------------------------------------------

def _observation_spec(actor: nn.Module) -> dict:
    """``{key: (shape, dtype)}`` of one raw observation, from the actor's input layout."""
    from .nn.encoders import MLPEncoder, ObservationEncoder

    if isinstance(actor, GaussianMixtureActor):
        encoder, obs_shape, in_keys = actor.head.observation_encoder, actor.head.obs_shape, actor.head.in_keys
    else:
        encoder, obs_shape, in_keys = actor.observation_encoder, actor.obs_shape, actor.in_keys
    if encoder is None:
        if obs_shape is None or obs_shape == (0,):
            raise ValueError("a deployed policy needs an actor with a fixed observation shape, "
                             f"got obs_shape={obs_shape}")
        return {in_keys[0]: (tuple(obs_shape), "float32")}
    config = getattr(encoder, "config", None)
    if config is not None:
        spec = config.observation_spec()
        return {in_keys[0]: spec[None]} if None in spec else spec
    if isinstance(encoder, ObservationEncoder):
        spec = {encoder.lowdim_key: ((encoder.obs_steps, encoder.lowdim_dim), "float32")} if encoder.lowdim_dim else {}
        spec.update({key: ((encoder.obs_steps, *encoder.image_size, 3), "uint8") for key in encoder.image_keys})
        return spec
    if isinstance(encoder, MLPEncoder):
        return {in_keys[0]: (tuple(encoder.in_shape), "float32")}
    raise ValueError(f"a deployed policy needs the observation layout of its encoder: build the "
                     f"{type(encoder).__name__} with torchrl_cdp.modules.policy_config.build_encoder")


def _or_none(norm: Normalization | None) -> Normalization | None:
    return None if norm is None or (not norm.observation and norm.action is None) else norm


def _check_obs_stats(key, stats: ObservationStats, shape) -> None:
    if not (_trailing(stats.shape, shape) or math.prod(stats.shape) == math.prod(shape)):
        raise PolicyFileError(
            f"obs_stats has mean of shape {tuple(stats.shape)}, expected {math.prod(shape)} entries (the actor's "
            f"observation shape {tuple(shape)}) or a trailing part of that shape, for {key!r}")


def _check_action_stats(stats: ActionStats, shape) -> None:
    if not (_trailing(stats.shape, shape) or math.prod(stats.shape) == math.prod(shape)):
        raise PolicyFileError(f"action_scale low/high of shape {tuple(stats.shape)} must broadcast to the action "
                              f"shape {tuple(shape)} (a trailing part of it, or all of it)")


def _normalization(base: Normalization | None, obs_stats, action_scale, main_key, spec, action_shape) -> Normalization:
    """``base`` with the observation statistics of ``main_key`` / the action scale replaced when given."""
    norm = Normalization() if base is None else Normalization(dict(base.observation), base.action)
    if obs_stats is not None:
        if isinstance(obs_stats, Normalization):
            norm = Normalization(dict(obs_stats.observation), norm.action)
        else:
            if not isinstance(obs_stats, (ObservationNormStats, Mapping)):
                raise PolicyFileError(f"obs_stats must be an ObservationNormStats or its state_dict, got "
                                      f"{type(obs_stats).__name__}")
            try:
                norm.observation.update(Normalization.from_stats(obs_stats, obs_key=main_key).observation)
            except (PolicyConfigError, KeyError, TypeError, ValueError) as err:
                raise PolicyFileError(f"obs_stats: {err}") from None
    if action_scale is not None:
        try:
            norm.action = _action_stats(action_scale)
        except PolicyConfigError as err:
            raise PolicyFileError(str(err)) from None
    for key, stats in norm.observation.items():
        if key not in spec:
            raise PolicyFileError(f"obs_stats for {key!r}, which the policy does not read (it reads {list(spec)})")
        if spec[key][1] != "float32":
            raise PolicyFileError(f"obs_stats for {key!r}: {spec[key][1]} images are not normalised by statistics")
        _check_obs_stats(key, stats, spec[key][0])
        if not (all(math.isfinite(v) for v in stats.mean + stats.std) and min(stats.std) >= 0):
            raise PolicyFileError("obs_stats must hold finite means and finite, non-negative stds")
    if norm.action is not None:
        _check_action_stats(norm.action, action_shape)
    return norm


class DeployedPolicy(TensorDictModuleBase):
    """A trained actor with its normalisation: RAW observations in, RAW actions (or chunks) out.

    ``policy(obs)`` takes one observation or a batch. A policy that reads one key (a low-dim
    observation, with its history axis if it has one: ``[obs_steps, obs_dim]``) takes a numpy
    array, a tensor or a nested list of shape ``observation_shape`` or ``[*batch,
    *observation_shape]``; a policy that reads several keys (cameras + proprioception) takes a dict
    (or TensorDict) ``{key: array}`` with the shapes and dtypes of :attr:`observation_spec` (images
    ``uint8 [obs_steps, H, W, 3]``) and one batch shape. It returns actions ``[*batch,
    *action_shape]`` (an action chunk ``[horizon, action_dim]`` for a chunked policy; ``[*batch,
    num_samples, *action_shape]`` with ``num_samples``): a float32 numpy array for numpy or list
    input, a tensor on the input's device (and of its floating dtype) for tensor input.
    ``policy(tensordict)`` reads the raw observation at ``in_keys`` and writes the raw action at
    ``out_keys[0]``, as any TorchRL policy. An observation of the wrong shape, of a non-numeric dtype
    or holding NaN / inf raises ``ValueError``; an actor with clip bounds keeps every action within
    them (mapped into the action scale).

    Args:
        actor: the trained actor, a :class:`~torchrl_cdp.ContractiveDiffusionActor` or a
            :class:`~torchrl_cdp.modules.gmm.GaussianMixtureActor` (it sees normalised observations
            and produces normalised actions).

    Keyword Args:
        obs_stats: observation mean/std (:class:`~torchrl_cdp.data.ObservationNormStats`) of the
            low-dim key; ``None`` keeps the actor's config's (or feeds raw observations).
        action_scale: ``(low, high)`` of the raw action space (or an ``ActionNormalizer``, a
            ``Bounded`` spec, a dict); ``None`` keeps the actor's config's (or returns the actor's
            actions).
        normalization: every statistic at once (:class:`~torchrl_cdp.modules.policy_config.Normalization`).
        deterministic: default for calls that pass none: ``True`` starts the solver from the zero
            latent (``ExplorationType.DETERMINISTIC``; the GMM: its most likely mode's mean), ``False``
            from ``N(0, temperature^2 I)`` (the GMM: a draw), ``None`` follows TorchRL's current
            exploration type (random when unset).
        metadata: free-form JSON-compatible dict saved with the policy.
        action_steps: actions of a chunk to execute before asking again (information for the robot
            loop; default the actor's config's).
    """

    def __init__(self, actor: nn.Module, *, obs_stats: ObservationNormStats | Mapping | None = None,
                 action_scale=None, normalization: Normalization | None = None, deterministic: bool | None = None,
                 metadata: Mapping[str, Any] | None = None, action_steps: int | None = None):
        super().__init__()
        if not isinstance(actor, (ContractiveDiffusionActor, GaussianMixtureActor)):
            raise TypeError(f"actor must be a ContractiveDiffusionActor or a GaussianMixtureActor, got "
                            f"{type(actor).__name__}")
        self.actor = actor
        self.observation_spec = _observation_spec(actor)
        self.in_keys = list(self.observation_spec)
        self.out_keys = ["action"] if isinstance(actor, GaussianMixtureActor) else list(actor.out_keys)
        extras = getattr(actor, "_policy_extras", None) or {}
        base = normalization if normalization is not None else extras.get("normalization")
        self._main_key = next((k for k, (_, dtype) in self.observation_spec.items() if dtype == "float32"),
                              self.in_keys[0])
        self.normalization = _normalization(base, obs_stats, action_scale, self._main_key, self.observation_spec,
                                            self.action_shape)
        self.action_steps = action_steps if action_steps is not None else extras.get("action_steps")
        self._obs_norm = {}
        for key, stats in self.normalization.observation.items():
            shape = self.observation_spec[key][0]
            mean, std = torch.tensor(stats.mean), torch.tensor(stats.std)
            full = math.prod(stats.shape) == math.prod(shape) and not _trailing(stats.shape, shape)
            self._obs_norm[key] = (mean.reshape(shape if full else stats.shape), std.reshape(shape if full else
                                                                                           stats.shape), stats.eps)
        action, self._action_norm = self.normalization.action, None
        if action is not None:  # statistics over the whole action are laid out as it; trailing ones broadcast
            shape = action.shape if _trailing(action.shape, self.action_shape) else self.action_shape
            self._action_norm = (torch.tensor(action.low).reshape(shape), torch.tensor(action.high).reshape(shape),
                                 action.min_range)
        self.deterministic = deterministic
        self.metadata = dict(metadata or {})
        self.format_version = POLICY_FORMAT_VERSION
        self.library_version = _package_version()

    # --- layout --------------------------------------------------------------------------------

    @property
    def kind(self) -> str:
        """``"diffusion"`` or ``"gmm"``."""
        return "gmm" if isinstance(self.actor, GaussianMixtureActor) else "diffusion"

    @property
    def observation_keys(self) -> list:
        return list(self.observation_spec)

    @property
    def observation_shape(self) -> tuple[int, ...] | dict:
        """The shape of one observation; a dict ``{key: shape}`` for a policy that reads several keys."""
        if len(self.observation_spec) == 1:
            return next(iter(self.observation_spec.values()))[0]
        return {key: shape for key, (shape, _) in self.observation_spec.items()}

    @property
    def action_shape(self) -> tuple[int, ...]:
        return tuple(self.actor.action_shape)

    @property
    def obs_stats(self) -> ObservationNormStats | None:
        """The statistics of the low-dim key, as an :class:`~torchrl_cdp.data.ObservationNormStats`."""
        entry = self._obs_norm.get(self._main_key)
        return None if entry is None else ObservationNormStats(mean=entry[0], std=entry[1], eps=entry[2])

    def _action_tensor(self, index) -> torch.Tensor | None:
        if self._action_norm is None:
            return None
        return self._action_norm[index].expand(self.action_shape).clone()

    @property
    def action_scale_low(self) -> torch.Tensor | None:
        """``low`` of the action scale, shape ``action_shape`` (``None`` without one)."""
        return self._action_tensor(0)

    @property
    def action_scale_high(self) -> torch.Tensor | None:
        return self._action_tensor(1)

    def _actor_bound(self, name) -> torch.Tensor | None:
        bound = getattr(self.actor, name)
        return None if bound is None else bound.detach().cpu().to(torch.float32).reshape(self.action_shape)

    @property
    def action_low(self) -> torch.Tensor | None:
        """Raw action lower bound, shape ``action_shape``: the actor's clip bound (-1 without one) mapped
        through the action scale; the actor's own bound without a scale."""
        bound = self._actor_bound("action_low")
        if self.normalization.action is None:
            return bound
        return self.denormalize_action(-torch.ones(self.action_shape) if bound is None else bound)

    @property
    def action_high(self) -> torch.Tensor | None:
        """Raw action upper bound, shape ``action_shape``."""
        bound = self._actor_bound("action_high")
        if self.normalization.action is None:
            return bound
        return self.denormalize_action(torch.ones(self.action_shape) if bound is None else bound)

    @property
    def config(self) -> DiffusionPolicyConfig | GMMPolicyConfig:
        """The policy's description with its normalisation (what :func:`export_policy` writes)."""
        config = policy_config_of(self.actor)
        return dataclasses.replace(config, normalization=_or_none(self.normalization), action_steps=self.action_steps)

    # --- normalisation -------------------------------------------------------------------------

    def normalize_observation(self, observation: torch.Tensor, key=None) -> torch.Tensor:
        """``(obs - mean) / (std + eps)`` for ``key`` (default: the low-dim key), or ``obs`` without stats."""
        entry = self._obs_norm.get(self._main_key if key is None else key)
        if entry is None:
            return observation
        mean, std, eps = entry
        return (observation - mean.to(observation)) / (std.to(observation) + eps)

    def denormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """``low + (a + 1) / 2 * (high - low)`` (min-max scaling undone; a constant dimension of an
        ActionNormalizer is shifted, ``a + low``), or ``a`` without a scale."""
        if self._action_norm is None:
            return action
        low, high, min_range = self._action_norm
        low, high = low.to(action), high.to(action)
        if min_range is None:
            return low + (action + 1.0) * 0.5 * (high - low)
        constant = (high - low) < min_range
        span = torch.where(constant, torch.full_like(low, 2.0), high - low)
        shift = torch.where(constant, torch.zeros_like(low), torch.ones_like(low))
        return (action + shift) * span / 2.0 + low

    # --- acting --------------------------------------------------------------------------------

    def _is_deterministic(self, deterministic: bool | None) -> bool:
        deterministic = self.deterministic if deterministic is None else deterministic
        if deterministic is None:
            return exploration_type() not in (None, ExplorationType.RANDOM)
        return bool(deterministic)

    def _entry(self, name: str, value, shape, dtype, ref) -> tuple[torch.Tensor, tuple, dict | None]:
        """One observation entry as a tensor on the actor's device, and its batch shape."""
        out = None
        if not isinstance(value, torch.Tensor):
            array = np.asarray(value)
            if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
                raise ValueError(f"{name} must hold real numbers, got dtype {array.dtype}")
            tensor = torch.as_tensor(array)
        else:
            tensor = value
            out = {"device": value.device, "dtype": value.dtype if value.is_floating_point() else ref.dtype}
            if value.is_complex():
                raise ValueError(f"{name} must hold real numbers, got dtype {value.dtype}")
        n = len(shape)
        if tensor.ndim < n or tuple(tensor.shape[tensor.ndim - n:]) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)} or [*batch, *{tuple(shape)}], got "
                             f"{tuple(tensor.shape)}")
        if dtype == "uint8":
            if tensor.dtype != torch.uint8:
                if tensor.is_floating_point() or tensor.dtype == torch.bool or (
                        tensor.numel() and (int(tensor.min()) < 0 or int(tensor.max()) > 255)):
                    raise ValueError(f"{name} must hold uint8 images (integers in [0, 255]), got dtype "
                                     f"{tensor.dtype}")
                tensor = tensor.to(torch.uint8)
            tensor = tensor.to(ref.device)
        else:
            tensor = tensor.to(device=ref.device, dtype=ref.dtype)
            if not bool(torch.isfinite(tensor).all()):
                raise ValueError(f"{name} holds NaN or inf values: a deployed policy refuses them rather than "
                                 "return NaN actions")
        return tensor, tuple(tensor.shape[: tensor.ndim - n]), out

    @torch.no_grad()
    def act(self, observation, *, num_samples: int | None = None, deterministic: bool | None = None,
            noise: torch.Tensor | None = None, generator: torch.Generator | None = None):
        """Raw actions for raw ``observation`` (see the class docstring for shapes and types).

        ``noise`` replaces the initial latent of a diffusion policy (normalised action space,
        ``[n, prod(action_shape)]`` with ``n`` the number of actions drawn); ``generator`` seeds its
        random latent. The GMM policy draws from torch's global generator and takes neither.
        """
        ref = next(self.actor.parameters())
        spec = self.observation_spec
        if isinstance(observation, (Mapping, TensorDictBase)):
            present = list(observation.keys())
            missing = [key for key in spec if key not in present]
            if missing:
                raise KeyError(f"the observation lacks {missing}: this policy reads {list(spec)}, got keys "
                               f"{sorted(map(str, present))}")
            values = {key: observation[key] for key in spec}
        elif len(spec) == 1:
            values = {next(iter(spec)): observation}
        else:
            raise TypeError(f"this policy reads several observation keys {list(spec)}: pass a dict of arrays, got "
                            f"{type(observation).__name__}")
        inputs, batch, out = {}, None, None
        for key, value in values.items():
            name = "observation" if len(spec) == 1 else f"observation[{key!r}]"
            tensor, key_batch, key_out = self._entry(name, value, *spec[key], ref)
            if batch is not None and key_batch != batch:
                raise ValueError(f"every observation entry must have the same batch shape: {key!r} has {key_batch}, "
                                 f"the others {batch}")
            batch = key_batch
            if key_out is not None and (out is None or spec[key][1] == "float32"):
                out = key_out
            inputs[key] = self.normalize_observation(tensor, key)
        as_numpy = out is None
        if num_samples is not None and (not isinstance(num_samples, int) or isinstance(num_samples, bool)
                                        or num_samples < 1):
            raise ValueError(f"num_samples must be a positive int or None, got {num_samples!r}")
        deterministic = self._is_deterministic(deterministic)
        count = math.prod(batch)
        shape = (count * (num_samples or 1), math.prod(self.action_shape))
        flat = {key: t.reshape(count, *spec[key][0]) for key, t in inputs.items()}
        if self.kind == "gmm":
            if noise is not None or generator is not None:
                raise ValueError("a GMM policy draws its components and noise from torch's global generator: seed it "
                                 "with torch.manual_seed, it takes no noise= or generator=")
            action = self._act_gmm(flat, count, num_samples, deterministic, ref)
        else:
            action = self._act_diffusion(flat, count, num_samples, deterministic, noise, generator, shape, ref)
        action = action.reshape(*batch, *((num_samples,) if num_samples is not None else ()), *self.action_shape)
        action = self.denormalize_action(action)
        return action.cpu().numpy().astype(np.float32, copy=False) if as_numpy else action.to(**out)

    def compile_sampler(self, *, warm_up: bool = True, min_batch: int = 16, **compile_kwargs) -> "DeployedPolicy":
        """Run a diffusion policy's sampler through :func:`torch.compile` from now on; returns ``self``.

        :meth:`ContractiveDiffusionActor.compile_denoiser` with ``dynamic=True`` unless ``compile_kwargs`` say
        otherwise: one graph for a single action and one for every other batch, so a server's micro-batches of any
        size do not compile again. With ``warm_up`` they compile now, by deterministic calls on zero observations
        (1, 2 and ``min_batch`` of them), so that the first request does not wait for them (seconds to tens of
        seconds on a CPU). The actions are the eager sampler's to float rounding. A GMM policy has no sampler and is
        returned as it is; a DDPM policy (fresh noise at every step) samples step by step, its backbone compiled for
        calls of ``min_batch`` rows or more.

        Example:
            >>> policy = load_policy("policy.safetensors").compile_sampler()  # doctest: +SKIP
        """
        if self.kind != "diffusion":
            return self
        self.actor.compile_denoiser(min_batch, **{"dynamic": True, **compile_kwargs})
        if warm_up:  # one row; any other count; the per-step backbone graph (DDPM)
            for batch in sorted({1, 2, min_batch}):
                self.act({key: np.zeros((batch, *shape), dtype=np.dtype(dtype))
                          for key, (shape, dtype) in self.observation_spec.items()}, deterministic=True)
        return self

    @property
    def sampler_compiled(self) -> bool:
        """Whether :meth:`compile_sampler` was called (always ``False`` for a GMM policy)."""
        return self.kind == "diffusion" and self.actor.denoiser_compiled

    def _condition(self, flat: dict, count: int):
        if len(flat) == 1 and self.actor_reads_tensor:
            return next(iter(flat.values()))
        return TensorDict(flat, batch_size=[count])

    @property
    def actor_reads_tensor(self) -> bool:
        """Whether the actor conditions on a tensor (no encoder, or an encoder without keys)."""
        actor = self.actor.head if self.kind == "gmm" else self.actor
        return getattr(actor.observation_encoder, "in_keys", None) is None

    def _act_diffusion(self, flat, count, num_samples, deterministic, noise, generator, shape, ref):
        if noise is not None and (not isinstance(noise, torch.Tensor) or noise.numel() != math.prod(shape)
                                  or not noise.is_floating_point()):
            got = (f"shape {tuple(noise.shape)}, dtype {noise.dtype}" if isinstance(noise, torch.Tensor)
                   else type(noise).__name__)
            raise ValueError(f"noise must be a floating-point tensor of {list(shape)} latents (one per action drawn), "
                             f"got {got}")
        if count == 0:
            return torch.zeros(shape, device=ref.device, dtype=ref.dtype)
        if noise is None:  # drawn here, so the actor does not read TorchRL's process-wide exploration type
            noise = (torch.zeros(shape, device=ref.device, dtype=ref.dtype) if deterministic else
                     self.actor.temperature * torch.randn(shape, generator=generator, dtype=ref.dtype).to(ref.device))
        # DDPM draws noise at every step and still reads the exploration type
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        context = set_exploration_type(mode) if self.actor.solver == "ddpm" else contextlib.nullcontext()
        with context:
            return self.actor.sample(self._condition(flat, count), noise.to(device=ref.device, dtype=ref.dtype),
                                     num_samples=num_samples, generator=generator)

    def _act_gmm(self, flat, count, num_samples, deterministic, ref):
        if count == 0:
            return torch.zeros(count * (num_samples or 1), *self.action_shape, device=ref.device, dtype=ref.dtype)
        if num_samples is not None:
            flat = {key: t.repeat_interleave(num_samples, dim=0) for key, t in flat.items()}
            count *= num_samples
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            return self.actor(TensorDict(flat, batch_size=[count]))["action"]

    def forward(self, observation, **kwargs):
        """``act(observation, **kwargs)``, or for a TensorDict: writes ``out_keys[0]`` from ``in_keys``."""
        if isinstance(observation, TensorDictBase):
            tensordict = observation
            missing = [key for key in self.in_keys if key not in tensordict.keys(True)]
            if missing:
                what = f"key {self.in_keys[0]!r}" if len(self.in_keys) == 1 else f"keys {self.in_keys}"
                raise KeyError(f"DeployedPolicy expected {what} in the input tensordict, "
                               f"found keys {list(tensordict.keys(True, True))}")
            obs = tensordict.get(self.in_keys[0]) if len(self.in_keys) == 1 else {
                key: tensordict.get(key) for key in self.in_keys}
            tensordict.set(self.out_keys[0], self.act(obs, **kwargs))
            return tensordict
        return self.act(observation, **kwargs)

    # --- files -----------------------------------------------------------------------------------

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, device: str | torch.device = "cpu", *,
                        deterministic: bool | None = None, limits: PolicyLimits = DEFAULT_LIMITS) -> DeployedPolicy:
        """:func:`load_policy`: a policy folder (``config.json`` + ``model.safetensors``), a policy file
        or a training checkpoint that carries a policy."""
        return load_policy(path, device, deterministic=deterministic, limits=limits)

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """:func:`export_policy` to the folder layout (``config.json``, ``model.safetensors``,
        ``normalization.safetensors``)."""
        return export_policy(self, directory, format="directory")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(kind={self.kind!r}, observation_shape={self.observation_shape}, "
                f"action_shape={self.action_shape}, obs_stats={self.obs_stats is not None}, "
                f"action_scale={self.normalization.action is not None}"
                + (f", solver={self.actor.solver!r}, num_steps={self.actor.num_steps})" if self.kind == "diffusion"
                   else f", num_modes={self.actor.num_modes})"))


# --- the description and the tensors of a policy ------------------------------------------------

def _json_text(document: dict, path, indent=None) -> str:
    try:
        return json.dumps(document, allow_nan=False, sort_keys=indent is None, indent=indent)
    except (TypeError, ValueError) as err:
        raise PolicyFileError(f"cannot export {path}: metadata must be JSON-compatible (str keys; str, number, "
                              f"bool, None, list and dict values; finite floats): {err}") from None


def _split_normalization(norm: Normalization | None) -> tuple[dict | None, dict[str, torch.Tensor]]:
    """The JSON part of the statistics (shapes, eps) and their values as tensors (``<key>.mean``,
    ``<key>.std``, ``action.min``, ``action.max``, as LeRobot names its statistics)."""
    if norm is None:
        return None, {}
    tensors, described = {}, {"observation": {}, "action": None}
    for key, stats in norm.observation.items():
        if key == "action":
            raise PolicyFileError("an observation key named 'action' clashes with the action statistics")
        tensors[f"{key}.mean"] = torch.tensor(stats.mean, dtype=torch.float32).reshape(stats.shape)
        tensors[f"{key}.std"] = torch.tensor(stats.std, dtype=torch.float32).reshape(stats.shape)
        described["observation"][key] = {"shape": list(stats.shape), "eps": stats.eps}
    if norm.action is not None:
        a = norm.action
        tensors["action.min"] = torch.tensor(a.low, dtype=torch.float32).reshape(a.shape)
        tensors["action.max"] = torch.tensor(a.high, dtype=torch.float32).reshape(a.shape)
        described["action"] = {"shape": list(a.shape), "min_range": a.min_range}
    return described, tensors


def _merge_normalization(described, tensors: Mapping[str, torch.Tensor], where: str) -> dict | None:
    """The statistics' dict (for ``Normalization.from_dict``) from the JSON part and the tensors,
    each tensor checked against its declared shape; tensors nobody declared are refused."""
    if described is None:
        if tensors:
            raise PolicyFileError(f"{where} is corrupt: it holds statistics {sorted(tensors)[:6]} but its config "
                                  "declares no normalization")
        return None
    if not isinstance(described, Mapping):
        raise PolicyFileError(f"{where} is corrupt: normalization must be a JSON object or null")
    used, out = set(), {"observation": {}, "action": None}

    def take(name, shape):
        if name not in tensors:
            raise PolicyFileError(f"{where} is corrupt: the statistic {name!r} its config declares is missing")
        tensor = tensors[name]
        if not isinstance(shape, list) or list(tensor.shape) != shape:
            raise PolicyFileError(f"{where} is corrupt: the statistic {name!r} has shape {list(tensor.shape)}, its "
                                  f"config declares {shape!r}")
        if tensor.dtype != torch.float32:
            raise PolicyFileError(f"{where} is corrupt: the statistic {name!r} has dtype {tensor.dtype}, expected "
                                  "float32")
        used.add(name)
        return tensor.reshape(-1).tolist()

    observation = described.get("observation") or {}
    if not isinstance(observation, Mapping):
        raise PolicyFileError(f"{where} is corrupt: normalization.observation must be a JSON object")
    for key, entry in observation.items():
        entry = dict(entry) if isinstance(entry, Mapping) else {}
        shape = entry.get("shape")
        out["observation"][key] = {**entry, "mean": take(f"{key}.mean", shape), "std": take(f"{key}.std", shape)}
    action = described.get("action")
    if action is not None:
        action = dict(action) if isinstance(action, Mapping) else {}
        shape = action.get("shape")
        out["action"] = {**action, "low": take("action.min", shape), "high": take("action.max", shape)}
    unknown = sorted(set(map(str, described)) - {"observation", "action"})
    if unknown:
        raise PolicyFileError(f"{where} is corrupt: normalization has unknown key(s) {unknown}")
    extra = sorted(set(tensors) - used)
    if extra:
        raise PolicyFileError(f"{where} is corrupt: statistics {extra[:6]} are not declared by its config")
    return out


def _document(config, deterministic, metadata, path) -> tuple[dict, dict[str, torch.Tensor]]:
    policy = config.to_dict()
    described, stats = _split_normalization(config.normalization)
    policy["normalization"] = described
    document = {
        "type": f"torchrl_cdp.{config.kind}",
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "torchrl_cdp_version": _package_version(),
        "torch_version": str(torch.__version__),
        "policy": policy,
        "deterministic": deterministic,
        "metadata": dict(metadata or {}),
    }
    _json_text(document, path)  # names a metadata entry JSON cannot hold
    return document, stats


class _MetaConstructors(TorchFunctionMode):
    """Tensors made from sizes (``torch.empty``, ``zeros``, ``randn`` ...: every parameter) go to PyTorch's
    meta device, which records shapes without memory; tensors made from data (``torch.tensor``,
    ``as_tensor``: an actor's bounds, which it compares when built) stay real."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func in _SIZE_CONSTRUCTORS and kwargs.get("device") is None:
            kwargs["device"] = "meta"
        return func(*args, **kwargs)


def _size_constructors() -> set:
    try:
        from torch.utils._device import _device_constructors
        constructors = set(_device_constructors())
    except ImportError:  # a torch without the list: the common ones
        constructors = {torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn, torch.randint,
                        torch.arange, torch.linspace, torch.logspace, torch.eye, torch.empty_strided}
    return constructors - {torch.tensor, torch.as_tensor, torch.asarray}


_SIZE_CONSTRUCTORS = _size_constructors()


@contextlib.contextmanager
def _no_allocation():
    """Build modules with their parameters on PyTorch's meta device: shapes without memory."""
    with _MetaConstructors():
        yield


def _expected_tensors(config, limits: PolicyLimits, where: str) -> dict[str, tuple[list[int], torch.dtype]]:
    """Names, shapes and dtypes of the state_dict ``config`` builds, with no memory allocated."""
    try:
        with _no_allocation():
            actor = build_actor(config, limits)
    except (PolicyConfigError, ValueError, TypeError, RuntimeError) as err:
        raise PolicyFileError(f"{where}: its policy config does not build an actor ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''})") from None
    numel = sum(p.numel() for p in actor.parameters())
    if numel > limits.max_parameters:
        raise PolicyFileError(f"{where}: its policy config describes {numel} parameters, more than the limit "
                              f"{limits.max_parameters} (PolicyLimits.max_parameters)")
    return {k: (list(v.shape), v.dtype) for k, v in actor.state_dict().items()}


def _compare_tensors(expected: dict, found: Mapping[str, tuple[list[int], Any]], where: str) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = [f"{k} {found[k][0]} (expected {expected[k][0]})" for k in sorted(set(expected) & set(found))
             if list(found[k][0]) != expected[k][0]]
    dtypes = [f"{k} {found[k][1]} (expected {expected[k][1]})" for k in sorted(set(expected) & set(found))
              if found[k][1] is not None and found[k][1] != expected[k][1]]
    problems = []
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        problems.append(f"missing tensors {missing[:5]}{more}")
    if unexpected:
        problems.append(f"unexpected tensors {unexpected[:5]}"
                        + (f" and {len(unexpected) - 5} more" if len(unexpected) > 5 else ""))
    if wrong:
        problems.append(f"tensors of other shapes: {', '.join(wrong[:5])}")
    if dtypes:
        problems.append(f"tensors of other dtypes: {', '.join(dtypes[:5])}")
    if problems:
        raise PolicyFileError(f"{where}: its tensors do not match its policy config: {'; '.join(problems)}")


def _actor_and_config(actor) -> tuple[nn.Module, Any, DeployedPolicy | None]:
    """``(actor, config, deployed policy or None)`` of an actor, an EMA or a DeployedPolicy."""
    deployed = None
    if isinstance(actor, DeployedPolicy):
        deployed, actor = actor, actor.actor
    elif type(actor).__name__ == "EMA" and isinstance(getattr(actor, "module", None), (ContractiveDiffusionActor,
                                                                                       GaussianMixtureActor)):
        actor = actor.module
    if not isinstance(actor, (ContractiveDiffusionActor, GaussianMixtureActor)):
        raise PolicyFileError(f"expected a ContractiveDiffusionActor or a GaussianMixtureActor (or an EMA of one, or a "
                              f"DeployedPolicy), got {type(actor).__module__}.{type(actor).__qualname__}; for a "
                              "QSelectionActor export its actor")
    try:
        config = policy_config_of(actor)
    except PolicyConfigError as err:
        raise PolicyFileError(str(err)) from None
    return actor, config, deployed


def _policy_parts(actor, path, *, obs_stats=None, action_scale=None, metadata=None, action_steps=None):
    """The validated config, the actor's tensors and the document fields of what :func:`export_policy` writes."""
    actor, config, deployed = _actor_and_config(actor)
    spec = _observation_spec(actor)
    main = next((k for k, (_, dtype) in spec.items() if dtype == "float32"), next(iter(spec)))
    base = deployed.normalization if deployed is not None else config.normalization
    norm = _normalization(base, obs_stats, action_scale, main, spec, tuple(config.action_shape))
    steps = action_steps if action_steps is not None else (deployed.action_steps if deployed is not None
                                                           else config.action_steps)
    norm = _or_none(norm)
    try:
        config = dataclasses.replace(config, normalization=norm, action_steps=steps).validate(_NO_LIMITS)
    except PolicyConfigError as err:
        raise PolicyFileError(f"cannot export {path}: {err}") from None
    state = {k: v.detach().cpu().clone().contiguous() for k, v in actor.state_dict().items()}
    expected = _expected_tensors(config, _NO_LIMITS, f"cannot export {path}")
    try:
        _compare_tensors(expected, {k: (list(v.shape), v.dtype) for k, v in state.items()}, f"cannot export {path}")
    except PolicyFileError as err:
        raise PolicyFileError(f"{err} (were the actor's layers changed after it was built?)") from None
    if metadata is None and deployed is not None:
        metadata = deployed.metadata
    deterministic = deployed.deterministic if deployed is not None else None
    return config, state, metadata, deterministic


_NO_LIMITS = PolicyLimits(**{f.name: (math.inf if f.name == "max_temperature" else 1 << 62)
                             for f in dataclasses.fields(PolicyLimits)})


def _write_atomic(path: Path, blob: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as file:
            file.write(blob)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def export_policy(actor: nn.Module, path: str | os.PathLike, *,
                  obs_stats: ObservationNormStats | Mapping[str, torch.Tensor] | None = None,
                  action_scale=None, metadata: Mapping[str, Any] | None = None, action_steps: int | None = None,
                  format: str | None = None) -> Path:
    """Write ``actor``, its description and its normalisation to ``path``: one safetensors file, or a folder.

    Args:
        actor: a :class:`~torchrl_cdp.ContractiveDiffusionActor` (built-in backbone; its encoder, if
            any, built by :func:`~torchrl_cdp.modules.policy_config.build_encoder` or
            :func:`~torchrl_cdp.modules.policy_config.build_actor`), a BC-GMM actor, an
            :class:`~torchrl_cdp.EMA` of one (its copy is exported) or a :class:`DeployedPolicy` (its
            normalisation and metadata are kept unless given here).
        path: destination: a ``*.safetensors`` file, or a folder (``config.json``,
            ``model.safetensors``, ``normalization.safetensors``); written atomically (a folder: file
            by file, ``config.json`` last).

    Keyword Args:
        obs_stats: the observation normalisation of the low-dim key the actor was trained with
            (default: the actor's config's).
        action_scale: ``(low, high)`` of the RAW action space (or a ``Bounded`` spec, a dict, an
            :class:`~torchrl_cdp.data.ActionNormalizer`): the actor's ``[-1, 1]`` actions are mapped
            to it.
        metadata: JSON-compatible dict stored as is (task name, training step, scores ...).
        action_steps: actions of a chunk executed per call (stored for the robot loop).
        format: ``"file"`` or ``"directory"``; default from ``path``: a file for ``*.safetensors``.

    Raises:
        PolicyFileError: the actor cannot be rebuilt from a description (custom backbone, schedule or
            encoder; unconditional actor; layers changed after it was built), or an argument is
            malformed; nothing is written.
    """
    from safetensors.torch import save as safetensors_save

    path = Path(path)
    if format is None:
        format = "file" if path.suffix == ".safetensors" else "directory"
    if format not in ("file", "directory"):
        raise PolicyFileError(f"format must be 'file', 'directory' or None, got {format!r}")
    config, state, metadata, deterministic = _policy_parts(actor, path, obs_stats=obs_stats,
                                                           action_scale=action_scale, metadata=metadata,
                                                           action_steps=action_steps)
    document, stats = _document(config, deterministic, metadata, path)
    if format == "file":
        tensors = {f"actor.{k}": v for k, v in state.items()}
        tensors.update({f"normalization.{k}": v for k, v in stats.items()})
        blob = safetensors_save(tensors, metadata={_META_KEY: _json_text(document, path)})
        _write_atomic(path, blob)
        _fsync_directory(path.parent)
        return path
    if path.exists() and not path.is_dir():
        raise PolicyFileError(f"cannot export to the folder {path}: a file of that name exists")
    path.mkdir(parents=True, exist_ok=True)
    _write_atomic(path / MODEL_NAME, safetensors_save(state, metadata={"format": "pt"}))
    stats_file = path / NORMALIZATION_NAME
    if stats:
        _write_atomic(stats_file, safetensors_save(stats, metadata={"format": "pt"}))
    else:
        stats_file.unlink(missing_ok=True)
    _write_atomic(path / CONFIG_NAME, (_json_text(document, path, indent=2) + "\n").encode())
    _fsync_directory(path)
    return path


# --- reading ---------------------------------------------------------------------------------------

def _read_header(path: Path, data: bytes, what: str = "a torchrl_cdp policy") -> dict:
    """The safetensors header of ``data``, with every way a file can be foreign or damaged named."""
    if not data:
        raise PolicyFileError(f"policy {path} is empty (0 bytes)")
    if data.startswith(_ZIP_MAGIC):
        raise PolicyFileError(f"{path} is a torch zip archive (a training checkpoint?), not an exported policy: "
                              "write one with torchrl_cdp.export.export_policy(actor, path, ...)")
    if len(data) < 8:
        raise PolicyFileError(f"{path} is not {what}: {len(data)} bytes, too short for a safetensors header")
    header_len = int.from_bytes(data[:8], "little")
    if header_len > _MAX_HEADER_BYTES or data[8:9] != b"{":
        raise PolicyFileError(f"{path} is not {what}: not a safetensors file (the file starts with {data[:8]!r}), "
                              f"or its header is over {_MAX_HEADER_BYTES} bytes")
    if 8 + header_len > len(data):
        raise PolicyFileError(f"{path} is truncated: its safetensors header needs {8 + header_len} bytes, "
                              f"the file has {len(data)}")
    try:
        header = json.loads(data[8: 8 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise PolicyFileError(f"{path} is not {what}: its safetensors header is not JSON ({err})") from None
    if not isinstance(header, dict):
        raise PolicyFileError(f"{path} is not {what}: its safetensors header is not a JSON object")
    try:
        ends = [int(info["data_offsets"][1]) for key, info in header.items() if key != "__metadata__"]
        shapes = {key: [int(d) for d in info["shape"]] for key, info in header.items() if key != "__metadata__"}
        dtypes = {key: str(info["dtype"]) for key, info in header.items() if key != "__metadata__"}
    except (KeyError, TypeError, ValueError, IndexError):
        raise PolicyFileError(f"{path} is corrupt: its safetensors header has malformed tensor entries") from None
    needed = 8 + header_len + max(ends, default=0)
    if needed > len(data):
        raise PolicyFileError(f"{path} is truncated: its tensors need {needed} bytes, the file has {len(data)} "
                              "(a file cut short, e.g. by an interrupted copy)")
    return {"metadata": header.get("__metadata__"),
            "tensors": {k: (shapes[k], _SAFETENSORS_DTYPES.get(dtypes[k], dtypes[k])) for k in shapes}}


def _check_document(document, path, *, version_1: bool = False) -> dict:
    if not isinstance(document, dict) or document.get("format") != POLICY_FORMAT:
        raise PolicyFileError(f"{path} is corrupt: its policy document lacks format={POLICY_FORMAT!r}")
    version = document.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise PolicyFileError(f"{path} is corrupt: policy format version {version!r} is not a positive int")
    if version > POLICY_FORMAT_VERSION:
        raise PolicyFileError(
            f"{path} has policy format version {version} (written by torchrl_cdp "
            f"{document.get('torchrl_cdp_version', '?')}); this torchrl_cdp (version {_package_version()}) "
            f"reads versions up to {POLICY_FORMAT_VERSION}: upgrade torchrl_cdp")
    if version == 1 and version_1:  # upgraded by the one-file reader, which has its tensors
        return document
    if version < POLICY_FORMAT_VERSION:
        raise PolicyFileError(f"{path} is corrupt: policy format version {version} had no policy folders or "
                              "checkpoint policies")
    allowed = {"type", "format", "format_version", "torchrl_cdp_version", "torch_version", "policy", "deterministic",
               "metadata"}
    unknown = sorted(set(map(str, document)) - allowed)
    if unknown:
        raise PolicyFileError(f"{path} is corrupt: its policy document has unknown key(s) {unknown}; expected "
                              f"{sorted(allowed)}")
    if "policy" not in document:
        raise PolicyFileError(f"{path} is corrupt: its policy document has no 'policy' entry")
    if document.get("deterministic") not in (None, True, False):
        raise PolicyFileError(f"{path} is corrupt: deterministic must be true, false or null, got "
                              f"{document.get('deterministic')!r}")
    if not isinstance(document.get("metadata", {}), dict):
        raise PolicyFileError(f"{path} is corrupt: metadata must be a JSON object")
    return document


def _parse_json(text: bytes | str, path, what) -> Any:
    if len(text) > _MAX_DOCUMENT_BYTES:
        raise PolicyFileError(f"{path} is not a torchrl_cdp policy: its {what} has {len(text)} bytes, more than "
                              f"{_MAX_DOCUMENT_BYTES} (a policy description is a few kB)")
    try:
        return json.loads(text)
    except (TypeError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise PolicyFileError(f"{path} is corrupt: its {what} is not JSON ({err})") from None


def _config_of(policy: Any, stats: Mapping[str, torch.Tensor] | None, path, limits):
    """The validated config of a document's ``policy`` entry, its statistics merged from ``stats``
    (``None``: the entry holds them as lists, as a checkpoint does)."""
    if not isinstance(policy, Mapping):
        raise PolicyFileError(f"{path} is corrupt: its policy config must be a JSON object")
    if stats is not None:
        policy = {**policy, "normalization": _merge_normalization(policy.get("normalization"), stats, str(path))}
    try:
        return policy_config_from_dict(policy, limits)
    except PolicyConfigError as err:
        raise PolicyFileError(f"{path}: {err}") from None


def _read_policy(path: Path, limits: PolicyLimits):
    """``(document, config, weight shapes, load_weights)`` of a policy file, folder or checkpoint; the
    config validated and no weight read yet."""
    from safetensors import SafetensorError
    from safetensors.torch import load as safetensors_load

    def tensors_of(data, where):
        try:
            return safetensors_load(data)
        except SafetensorError as err:
            raise PolicyFileError(f"{where} is corrupt: safetensors cannot read its tensors ({err})") from None

    if path.is_dir():
        config_file, model_file = path / CONFIG_NAME, path / MODEL_NAME
        for name in (config_file, model_file):
            if not name.is_file():
                raise PolicyFileError(f"{path} is not a policy folder: it has no {name.name} (expected "
                                      f"{CONFIG_NAME}, {MODEL_NAME} and optionally {NORMALIZATION_NAME})")
        if config_file.stat().st_size > _MAX_DOCUMENT_BYTES:
            raise PolicyFileError(f"{config_file} has {config_file.stat().st_size} bytes, more than "
                                  f"{_MAX_DOCUMENT_BYTES} (a policy description is a few kB)")
        document = _check_document(_parse_json(config_file.read_bytes(), config_file, "config"), config_file)
        stats = {}
        stats_file = path / NORMALIZATION_NAME
        if stats_file.is_file():
            data = stats_file.read_bytes()
            _read_header(stats_file, data, "a statistics file")
            stats = tensors_of(data, stats_file)
        config = _config_of(document["policy"], stats, config_file, limits)
        data = model_file.read_bytes()
        header = _read_header(model_file, data, "a model weights file")
        return document, config, header["tensors"], lambda: tensors_of(data, model_file)
    if not path.is_file():
        raise PolicyFileError(f"policy {path} does not exist (or is not a file or folder)")
    data = path.read_bytes()
    if data.startswith(_ZIP_MAGIC):  # a training checkpoint, read weights-only
        try:
            payload = _load_payload(path)
        except CheckpointError as err:
            raise PolicyFileError(str(err)) from None
        entry = payload.get("policy")
        if entry is None:
            raise PolicyFileError(f"{path} is a torch zip archive (a training checkpoint?) without a policy: save "
                                  "one with save_checkpoint(..., policy=actor), or write one with "
                                  "torchrl_cdp.export.export_policy(actor, path, ...)")
        if not isinstance(entry, dict) or not isinstance(entry.get("state_dict"), dict):
            raise PolicyFileError(f"{path} is corrupt: its 'policy' entry must hold a document and a state_dict")
        document = _check_document(entry.get("document"), path)
        state = entry["state_dict"]
        if not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise PolicyFileError(f"{path} is corrupt: its policy state_dict holds non-tensors")
        config = _config_of(document["policy"], None, path, limits)
        return document, config, {k: (list(v.shape), v.dtype) for k, v in state.items()}, lambda: state
    header = _read_header(path, data)
    meta = header["metadata"]
    if not isinstance(meta, dict) or _META_KEY not in meta:
        found = sorted(meta) if isinstance(meta, dict) else None
        raise PolicyFileError(f"{path} is a safetensors file but not a torchrl_cdp policy: its metadata has no "
                              f"{_META_KEY!r} entry (found {found}); write one with export_policy")
    document = _check_document(_parse_json(meta[_META_KEY], path, f"{_META_KEY!r} metadata"), path, version_1=True)
    loaded = {}

    def load_all():
        if not loaded:
            loaded.update(tensors_of(data, path))
        return loaded

    if document["format_version"] == 1:
        document, renamed = _upgrade_version_1(document, load_all(), path)
        loaded.clear()
        loaded.update(renamed)
        header["tensors"] = {k: (list(v.shape), v.dtype) for k, v in renamed.items()}
    weights = {k.removeprefix("actor."): v for k, v in header["tensors"].items() if k.startswith("actor.")}
    others = sorted(k for k in header["tensors"] if not k.startswith(("actor.", "normalization.")))
    if others:
        raise PolicyFileError(f"{path} is corrupt: unexpected tensors {others[:5]}")

    stats = {}
    if any(k.startswith("normalization.") for k in header["tensors"]):
        stats = {k.removeprefix("normalization."): v for k, v in load_all().items() if k.startswith("normalization.")}
    config = _config_of(document["policy"], stats, path, limits)
    return document, config, weights, lambda: {k.removeprefix("actor."): v for k, v in load_all().items()
                                               if k.startswith("actor.")}


_VERSION_1_ACTOR = {"action_shape", "obs_shape", "in_keys", "out_keys", "denoiser_type", "denoiser_kwargs", "schedule",
                    "prediction", "solver", "num_steps", "time_spacing", "clip_denoised", "num_extra_steps",
                    "temperature", "has_action_low", "has_action_high", "dtype"}


def _upgrade_version_1(document: dict, tensors: dict, path) -> tuple[dict, dict]:
    """A version-1 file (MLP policies, written by torchrl_cdp before policy descriptions) as version 2:
    the same settings as a description, and the tensors under the version-2 names."""
    allowed = {"format", "format_version", "torchrl_cdp_version", "torch_version", "actor", "observation_norm",
               "action_scale", "deterministic", "metadata"}
    actor = document.get("actor")
    unknown = sorted(set(map(str, document)) - allowed) + sorted(
        set(map(str, actor)) - _VERSION_1_ACTOR if isinstance(actor, dict) else [])
    if not isinstance(actor, dict) or unknown:
        raise PolicyFileError(f"{path} is corrupt: its version-1 policy document has unknown key(s) {unknown} or no "
                              "'actor' entry")
    missing = sorted(_VERSION_1_ACTOR - set(actor))
    if missing:
        raise PolicyFileError(f"{path} is corrupt: its version-1 actor config lacks {missing}")
    renamed = {k: v for k, v in tensors.items() if k.startswith("actor.")}
    policy = {"kind": "diffusion", "denoiser": actor["denoiser_type"],
              **{k: actor[k] for k in _VERSION_1_ACTOR if k not in ("denoiser_type", "has_action_low",
                                                                   "has_action_high")}}
    for name in ("action_low", "action_high"):
        bound = tensors.get(f"actor.{name}")
        policy[name] = None if not actor[f"has_{name}"] or bound is None else bound.reshape(-1).tolist()
    normalization = {"observation": {}, "action": None}
    key = actor["in_keys"][0] if isinstance(actor["in_keys"], list) and actor["in_keys"] else "observation"
    norm = document.get("observation_norm")
    if norm is not None:
        mean, std = tensors.get("observation_norm.mean"), tensors.get("observation_norm.std")
        if mean is None or std is None or not isinstance(norm, dict):
            raise PolicyFileError(f"{path} is corrupt: its observation statistics are missing")
        renamed[f"normalization.{key}.mean"], renamed[f"normalization.{key}.std"] = mean, std
        normalization["observation"][key] = {"shape": list(mean.shape), "eps": norm.get("eps")}
    if document.get("action_scale"):
        low, high = tensors.get("action_scale.low"), tensors.get("action_scale.high")
        if low is None or high is None:
            raise PolicyFileError(f"{path} is corrupt: its action scale is missing")
        renamed["normalization.action.min"], renamed["normalization.action.max"] = low, high
        normalization["action"] = {"shape": list(low.shape), "min_range": None}
    extra = sorted(set(tensors) - {k for k in tensors if k.startswith("actor.")} - {
        "observation_norm.mean", "observation_norm.std", "action_scale.low", "action_scale.high"})
    if extra:
        raise PolicyFileError(f"{path} is corrupt: unexpected tensors {extra[:5]}")
    policy["normalization"] = normalization if normalization["observation"] or normalization["action"] else None
    upgraded = {k: document[k] for k in ("format", "torchrl_cdp_version", "torch_version", "deterministic",
                                          "metadata") if k in document}
    return {**upgraded, "format_version": 1, "policy": policy}, renamed


def load_policy_config(path: str | os.PathLike, *, limits: PolicyLimits = DEFAULT_LIMITS):
    """The validated description (:class:`~torchrl_cdp.modules.policy_config.DiffusionPolicyConfig` or
    :class:`~torchrl_cdp.modules.policy_config.GMMPolicyConfig`) of a policy file, folder or
    checkpoint, without building it."""
    return _read_policy(Path(path), limits)[1]


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu", *,
                deterministic: bool | None = None, limits: PolicyLimits = DEFAULT_LIMITS) -> DeployedPolicy:
    """Rebuild the policy written by :func:`export_policy` (or saved in a checkpoint), ready to act on raw
    observations.

    Args:
        path: a policy file (``*.safetensors``), a policy folder (``config.json`` +
            ``model.safetensors`` [+ ``normalization.safetensors``]) or a training checkpoint saved with
            ``policy=``.
        device: where the actor lives; inputs are moved there and outputs back.
        deterministic: override the default sampling mode saved with the policy
            (see :class:`DeployedPolicy`).
        limits: bounds on what the description may ask for
            (:class:`~torchrl_cdp.modules.policy_config.PolicyLimits`).

    Raises:
        PolicyFileError: the file is missing, empty, truncated, not a safetensors file, a
            safetensors file not written by :func:`export_policy`, from another format version; its
            description has unknown keys, sizes or step counts over ``limits``, non-finite numbers; or
            its tensors do not match its description (checked before the actor is allocated).
    """
    path = Path(path)
    document, config, found, load_weights = _read_policy(path, limits)
    expected = _expected_tensors(config, limits, str(path))
    _compare_tensors(expected, found, str(path))
    state = load_weights()
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise PolicyFileError(f"{path} is corrupt: tensors {bad[:5]} hold NaN or inf values")
    try:
        actor = build_actor(config, limits)
        actor.load_state_dict(state, strict=True)
        for name, values in (("action_low", config.action_low), ("action_high", config.action_high)):
            bound = getattr(actor, name)
            if values is not None and not torch.equal(bound.detach().reshape(-1).double().cpu(),
                                                      torch.tensor(values, dtype=torch.float64)
                                                      .to(bound.dtype).double()):
                raise PolicyFileError(f"{path} is corrupt: the {name} tensor differs from its config's {name}")
        default = document.get("deterministic") if deterministic is None else deterministic
        policy = DeployedPolicy(actor, deterministic=default, metadata=document.get("metadata") or {})
    except PolicyFileError:
        raise
    except (PolicyConfigError, KeyError, TypeError, ValueError, RuntimeError) as err:
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise PolicyFileError(f"{path} is corrupt: its policy config does not rebuild the policy "
                              f"({type(err).__name__}: {detail})") from None
    policy.format_version = document["format_version"]
    policy.library_version = document.get("torchrl_cdp_version", "unknown")
    policy.eval()
    return policy.to(device)


def policy_entry(actor) -> dict:
    """What a training checkpoint stores for ``save_checkpoint(..., policy=actor)``: the document and
    the actor's state_dict (plain containers and tensors, weights-only safe)."""
    config, state, metadata, deterministic = _policy_parts(actor, "the checkpoint's policy")
    document, _ = _document(config, deterministic, metadata, "the checkpoint's policy")
    document["policy"]["normalization"] = None if config.normalization is None else config.normalization.to_dict()
    return {"document": document, "state_dict": state}
