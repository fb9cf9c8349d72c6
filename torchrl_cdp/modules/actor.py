"""``ContractiveDiffusionActor``: a TensorDict diffusion policy with DPM-Solver++ sampling.

The actor owns a denoiser backbone and a VP schedule, maps ``observation -> action`` by solving
the reverse diffusion ODE, and exposes the pieces the losses need (``add_noise``,
``predict_noise``, ``denoise``). It follows :class:`torchrl.modules.DiffusionActor`'s contract:
``in_keys=["observation"]``, ``out_keys=["action"]``, and ``ExplorationType.DETERMINISTIC``
starts the chain from a zero latent instead of ``N(0, I)``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> actor = ContractiveDiffusionActor(action_dim=2, obs_dim=4, num_steps=5)
    >>> td = actor(TensorDict({"observation": torch.randn(3, 4)}, batch_size=[3]))
    >>> td["action"].shape
    torch.Size([3, 2])
    >>> actor.sample(torch.randn(3, 4), num_samples=10).shape   # 10 candidates per state
    torch.Size([3, 10, 2])

Multi-key observations (cameras + proprioception): give an ``observation_encoder`` that reads a
TensorDict, such as :class:`~torchrl_cdp.nn.ObservationEncoder`. The actor's ``in_keys`` default to
the encoder's (``["observation", "agentview_image", "robot0_eye_in_hand_image"]``); ``forward``
hands the encoder ``tensordict.select(*in_keys)``, and ``sample`` takes that sub-TensorDict:

    >>> from torchrl_cdp.nn import DIT_PRESETS, ObservationEncoder
    >>> enc = ObservationEncoder(lowdim_dim=9, obs_steps=2, width=0.125)
    >>> actor = ContractiveDiffusionActor((16, 7), observation_encoder=enc, num_steps=3,
    ...                                   denoiser_type="dit", denoiser_kwargs=DIT_PRESETS["small"]).eval()
    >>> actor.in_keys
    ['observation', 'agentview_image', 'robot0_eye_in_hand_image']
    >>> td = TensorDict({"observation": torch.randn(3, 2, 9),
    ...                  "agentview_image": torch.zeros(3, 2, 84, 84, 3, dtype=torch.uint8),
    ...                  "robot0_eye_in_hand_image": torch.zeros(3, 2, 84, 84, 3, dtype=torch.uint8)}, [3])
    >>> actor(td)["action"].shape
    torch.Size([3, 16, 7])
    >>> actor.sample(td.select(*actor.in_keys), num_samples=4).shape
    torch.Size([3, 4, 16, 7])
"""
from __future__ import annotations

import contextlib
import math
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type

from ..diffusion.samplers import clipped, diffusion_x_steps, eps_from_x0, get_sampler, solver_step_coefficients
from ..diffusion.schedules import VPSchedule, make_schedule
from ..nn.denoisers import make_denoiser

__all__ = ["ContractiveDiffusionActor"]

PREDICTIONS = ("epsilon", "sample")


def _as_shape(dim, name) -> tuple[int, ...]:
    shape = (dim,) if isinstance(dim, int) else tuple(int(d) for d in dim)
    if not shape or any(d < 1 for d in shape):
        raise ValueError(f"{name} must be a positive int or a shape of positive ints, got {dim!r}")
    return shape


def _plain_inputs(compiled: Callable) -> Callable:
    """``compiled`` called with every tensor argument that is a view replaced by a copy: a view (an observation
    reshaped, a slice of a buffer, a caller's noise) makes a compiled graph guard on its base's shape and strides,
    and compile again for each new layout."""

    def call(*args):
        return compiled(*(a.clone() if isinstance(a, torch.Tensor) and a._base is not None else a for a in args))

    return call


class ContractiveDiffusionActor(TensorDictModuleBase):
    """Diffusion policy ``pi(a | s)`` sampled with an ODE solver; the actor of CDP, EDP and DBC.

    Args:
        action_dim: action size, or a shape such as ``(horizon, action_dim)`` for action chunks
            (the denoiser sees it flattened).
        obs_dim: observation size or shape (flattened into the condition); needed when no
            ``denoiser`` is given. ``0`` means unconditional.
        denoiser: a backbone called as ``denoiser(noisy_action, t, condition)`` on flattened
            actions; defaults to the DQL MLP (``denoiser_kwargs`` go to it).

    Keyword Args:
        in_keys / out_keys: TensorDict keys (``["observation"]`` / ``["action"]``). Several
            ``in_keys`` need an ``observation_encoder``, which then receives the sub-TensorDict
            ``tensordict.select(*in_keys)``; without ``in_keys`` an encoder's own ``in_keys``
            attribute is used when it has one. One key may also name a nested TensorDict, which
            goes to the encoder as is.
        spec: the action spec; a :class:`~torchrl.data.Bounded` spec gives the clipping bounds.
        schedule: ``"linear"`` (default) or ``"cosine"``, or a :class:`VPSchedule`.
        prediction: what the backbone predicts, ``"epsilon"`` (noise) or ``"sample"`` (clean action).
        solver: ``"dpmsolver++_2m"`` (default), ``"ddim"``, ``"ddpm"`` or ``"euler"``.
        num_steps: solver steps (15).
        time_spacing: ``"logsnr"`` (default) or ``"uniform"`` time grid.
        action_low / action_high: clipping bounds when no bounded spec is given.
        clip_denoised: clip the predicted clean action to the bounds at every solver step.
        num_extra_steps: DBC's "Diffusion-X" extra final denoising steps (0).
        temperature: scale of the initial noise (1.0).
        observation_encoder: optional module applied to the observation (a tensor, or a
            TensorDict of several keys) giving ``[*batch, cond_dim]``; it validates its own input
            (e.g. uint8 images), and its ``out_features`` sets the default denoiser's condition
            size. It runs once per :meth:`sample` call, not per solver step; its gradients flow
            from the losses. Call ``actor.eval()`` before acting if it augments in training mode.
        denoiser_type / denoiser_kwargs: the default backbone (``"dql_mlp"``, ``"residual_mlp"``,
            ``"dit"``: a transformer over the chunk ``action_dim = (horizon, per-step size)``, or ``"unet"``:
            Diffusion Policy's temporal UNet with FiLM over the same chunk).
    """

    def __init__(self, action_dim: int | Sequence[int], obs_dim: int | Sequence[int] | None = None,
                 denoiser: nn.Module | None = None, *, in_keys: Sequence[NestedKey] | None = None,
                 out_keys: Sequence[NestedKey] | None = None, spec: TensorSpec | None = None,
                 schedule: str | VPSchedule = "linear", prediction: str = "epsilon",
                 solver: str = "dpmsolver++_2m", num_steps: int = 15, time_spacing: str = "logsnr",
                 action_low: float | torch.Tensor | None = None, action_high: float | torch.Tensor | None = None,
                 clip_denoised: bool = True, num_extra_steps: int = 0, temperature: float = 1.0,
                 observation_encoder: nn.Module | None = None, denoiser_type: str = "dql_mlp",
                 denoiser_kwargs: dict | None = None):
        super().__init__()
        if in_keys is None:
            in_keys = getattr(observation_encoder, "in_keys", None) or ["observation"]
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys) if out_keys is not None else ["action"]
        if not self.in_keys or len(self.out_keys) != 1 or (len(self.in_keys) > 1 and observation_encoder is None):
            raise ValueError(f"expected one in_key and one out_key (several in_keys need an observation_encoder that "
                             f"reads a TensorDict), got in_keys={self.in_keys}, out_keys={self.out_keys}")
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        self.action_shape = _as_shape(action_dim, "action_dim")
        self.action_numel = math.prod(self.action_shape)
        self.obs_shape = None if obs_dim is None else ((0,) if obs_dim == 0 else _as_shape(obs_dim, "obs_dim"))
        # the backbone by name, which ``config`` describes (None: a module given here, which no config rebuilds)
        self._denoiser_spec = (denoiser_type, dict(denoiser_kwargs or {})) if denoiser is None else None
        if denoiser is None:
            if self.obs_shape is None and observation_encoder is None:
                raise ValueError("obs_dim is required when no denoiser is given (0 for an unconditional actor)")
            cond_dim = getattr(observation_encoder, "out_features", None) or (math.prod(self.obs_shape) if self.obs_shape != (0,) else 0)
            denoiser = make_denoiser(denoiser_type, self.action_numel, cond_dim, action_shape=self.action_shape,
                                     **(denoiser_kwargs or {}))
        self.denoiser = denoiser
        self.observation_encoder = observation_encoder
        self.schedule = make_schedule(schedule)
        self.prediction = prediction
        get_sampler(solver)  # validates the name
        self.solver = solver
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        self.num_steps = int(num_steps)
        self.time_spacing = time_spacing
        self.clip_denoised = clip_denoised
        self.num_extra_steps = int(num_extra_steps)
        self.temperature = float(temperature)

        if spec is not None and not isinstance(spec, Composite):
            spec = Composite({self.out_keys[0]: spec})
        self._spec = spec
        leaf = spec[self.out_keys[0]] if spec is not None else None
        if isinstance(leaf, Bounded):
            action_low, action_high = leaf.space.low, leaf.space.high
        self.register_buffer("action_low", None if action_low is None else self._bound(action_low))
        self.register_buffer("action_high", None if action_high is None else self._bound(action_high))
        if self.action_low is not None and self.action_high is not None and not bool(
                (self.action_low <= self.action_high).all()):
            raise ValueError(f"action_low must be <= action_high everywhere, got action_low={self.action_low.tolist()} "
                             f"and action_high={self.action_high.tolist()}")

    @classmethod
    def from_config(cls, config) -> ContractiveDiffusionActor:
        """The actor a :class:`~torchrl_cdp.modules.policy_config.DiffusionPolicyConfig` (or its dict) describes."""
        from .policy_config import DiffusionPolicyConfig, build_actor

        if not isinstance(config, DiffusionPolicyConfig):
            config = DiffusionPolicyConfig.from_dict(config)
        return build_actor(config)

    @property
    def config(self):
        """This actor's :class:`~torchrl_cdp.modules.policy_config.DiffusionPolicyConfig`, with the sampler
        settings as they are now; ``PolicyConfigError`` for a custom backbone or an encoder without a config."""
        from .policy_config import policy_config_of

        return policy_config_of(self)

    # --- helpers -----------------------------------------------------------------------------

    def _bound(self, value) -> torch.Tensor:
        b = torch.as_tensor(value, dtype=torch.float32)
        return b.expand(self.action_shape).reshape(-1).clone()

    @property
    def spec(self):
        return self._spec

    def _dtype(self) -> torch.dtype:
        """The dtype of the denoiser's parameters, which every input must have."""
        param = next(self.denoiser.parameters(), None)
        return param.dtype if param is not None else torch.get_default_dtype()

    def _check_dtype(self, name: str, x: torch.Tensor) -> None:
        if not torch.is_floating_point(x):
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
        if x.dtype != self._dtype():
            raise ValueError(f"{name} has dtype {x.dtype} but the actor's parameters are {self._dtype()}: cast the "
                             f"input (TorchRL's DoubleToFloat for env observations) or the actor (actor.to(...))")

    def _flat_action(self, a: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        self._check_dtype("action", a)
        n = len(self.action_shape)
        if tuple(a.shape[a.ndim - n:]) != self.action_shape:
            raise ValueError(f"action must end with shape {self.action_shape}, got {tuple(a.shape)}")
        batch = a.shape[: a.ndim - n]
        return a.reshape(-1, self.action_numel), batch

    def encode(self, observation: torch.Tensor | TensorDictBase | None) -> tuple[torch.Tensor | None, torch.Size]:
        """The denoiser's condition ``[B, cond_dim]`` and the batch shape of ``observation``.

        ``observation`` is a tensor, or (with an ``observation_encoder`` that reads one) a
        TensorDict such as ``tensordict.select(*actor.in_keys)``."""
        if observation is None:
            return None, torch.Size([])
        if self.observation_encoder is not None:
            obs = self.observation_encoder(observation)
            return obs.reshape(-1, obs.shape[-1]), obs.shape[:-1]
        if isinstance(observation, TensorDictBase):
            raise TypeError(f"a TensorDict observation (keys {sorted(map(str, observation.keys(True, True)))}) needs "
                            "an observation_encoder that reads it; this actor has none")
        self._check_dtype("observation", observation)
        if self.obs_shape is None:  # custom denoiser without obs_dim: flatten the last dim only
            return observation.reshape(-1, observation.shape[-1]), observation.shape[:-1]
        n = len(self.obs_shape)
        if tuple(observation.shape[observation.ndim - n:]) != self.obs_shape:
            raise ValueError(f"observation must end with shape {self.obs_shape}, got {tuple(observation.shape)}")
        batch = observation.shape[: observation.ndim - n]
        return observation.reshape(-1, math.prod(self.obs_shape)), batch

    def _times(self, t, batch_numel, ref) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=ref.dtype, device=ref.device)
        if t.numel() == 1:
            return t.expand(batch_numel)
        if t.numel() != batch_numel:
            raise ValueError(f"t must hold one time or one per sample ({batch_numel}), got shape {tuple(t.shape)}")
        return t.reshape(batch_numel)

    def model_output(self, noisy_flat: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """Raw backbone output on flattened actions ``[B, D]``, times ``[B]`` and conditions ``[B, C]``
        (through the compiled backbone after :meth:`compile_denoiser`, except inside :meth:`eager_denoiser`
        and ``torch.func`` transforms)."""
        compiled = self._compiled_graph("denoiser")
        if compiled is not None and noisy_flat.shape[0] >= self.__dict__["_compiled"]["min_batch"]:
            return compiled(noisy_flat, t, cond)
        return self.denoiser(noisy_flat, t, cond)

    def _compiled_graph(self, name: str, *, in_eager_context: bool = False):
        """The compiled callable ``name`` of :meth:`compile_denoiser` (``"denoiser"``, ``"solve"``, ``"jacobian"``),
        or ``None``: not compiled, inside another compiled graph or a ``torch.func`` transform, or (unless
        ``in_eager_context``) inside :meth:`eager_denoiser`."""
        compiled = self.__dict__.get("_compiled", {}).get(name)
        if (compiled is None or torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active()
                or (self.__dict__.get("_eager_depth") and not in_eager_context)):
            return None
        return compiled

    def _solve(self, cond: torch.Tensor | None, x: torch.Tensor, ts: torch.Tensor, solver: str) -> torch.Tensor:
        """The deterministic solver loop (DDPM without its step noise, its mean map), then the Diffusion-X steps:
        :meth:`sampler_map`, and what :meth:`compile_denoiser` compiles as one graph for :meth:`sample`."""
        x0_fn = self.x0_fn(cond)
        x = get_sampler(solver)(x0_fn, x, ts, self.schedule, **({"noise": False} if solver == "ddpm" else {}))
        if self.num_extra_steps:
            x = diffusion_x_steps(x0_fn, x, ts[-1], self.num_extra_steps)
        return x

    def compile_denoiser(self, min_batch: int = 16, sampler: bool = True, **compile_kwargs) -> "ContractiveDiffusionActor":
        """Run the backbone through :func:`torch.compile` (``dynamic=False`` unless given) from now on; returns ``self``.

        Two kinds of graphs: (1) the backbone alone, for calls of at least ``min_batch`` rows with or without
        grad (the diffusion loss's forward and backward); smaller calls stay eager: there the kernels are not where the
        time goes, and a compiled call first checks the guards of every graph compiled for this backbone. (2) With ``sampler=True``, a :meth:`sample` call without grad
        (evaluation, candidates, the losses' target actions) runs its whole solver loop, and the Diffusion-X
        steps, as one graph, for any number of rows (one state included); DDPM (fresh noise at every step) and
        ``return_trajectory`` take the per-call path.

        (3) :meth:`action_jacobian`, the contraction term's exact Jacobian for the MLP backbones (forward
        tangents: a first-order graph, which compiles).

        Parameters stay the module's own: state dicts, optimizers, EMA copies and TorchRL's parameter swaps
        (``to_module``) are unchanged, and a swap does not recompile. Where the contraction term differentiates
        the backbone twice (backbones without ``forward_with_jacobian``, the matrix-free estimator, the
        sampler-wide penalties), which compiled graphs do not support, it runs the eager backbone
        (:meth:`eager_denoiser`; ``torch.func`` transforms always do). Each new input shape, grad mode, solver
        or step count compiles once (seconds on a CPU, longer for the unrolled solver loop). Copies
        (``copy.deepcopy``, pickling) are not compiled: call this on the copy. ``benchmarks/bench_step.py``
        (the ``*_compiled`` cases; docs/benchmarks.md) measures what it buys.

        Example:
            >>> import torch
            >>> from torchrl_cdp import ContractiveDiffusionActor
            >>> actor = ContractiveDiffusionActor(2, 3).compile_denoiser()
            >>> obs = torch.randn(64, 3)
            >>> compiled = actor.sample(obs, noise=torch.zeros(64, 2))  # doctest: +SKIP
            >>> with actor.eager_denoiser():
            ...     eager = actor.sample(obs, noise=torch.zeros(64, 2))
            >>> eager.shape
            torch.Size([64, 2])
        """
        if isinstance(min_batch, bool) or not isinstance(min_batch, int) or min_batch < 1:
            raise ValueError(f"min_batch must be a positive int (the fewest rows a compiled call takes), got {min_batch!r}")
        kwargs = {"dynamic": False, **compile_kwargs}

        def compiled(fn):
            return _plain_inputs(torch.compile(fn, **kwargs))

        self.__dict__["_compiled"] = {
            "min_batch": min_batch, "denoiser": compiled(self.denoiser),
            "solve": compiled(self._solve) if sampler else None,
            "jacobian": compiled(self._action_jacobian) if self._has_tangent_jacobian() else None}
        return self

    def _has_tangent_jacobian(self) -> bool:
        return callable(getattr(self.denoiser, "forward_with_jacobian", None))

    @property
    def denoiser_compiled(self) -> bool:
        """Whether :meth:`compile_denoiser` was called on this actor."""
        return "_compiled" in self.__dict__

    @contextlib.contextmanager
    def eager_denoiser(self):
        """Within this context the backbone's calls run eagerly even after :meth:`compile_denoiser` (the contraction
        term's double backward; :meth:`action_jacobian`, first-order, stays compiled); re-entrant."""
        self.__dict__["_eager_depth"] = self.__dict__.get("_eager_depth", 0) + 1
        try:
            yield self
        finally:
            self.__dict__["_eager_depth"] -= 1

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_compiled", None)  # compiled graphs are not copied or pickled (see compile_denoiser)
        state.pop("_eager_depth", None)
        return state

    def eps_from_condition(self, noisy_flat, t, cond):
        """Predicted noise on flattened inputs, whatever the head predicts."""
        out = self.model_output(noisy_flat, t, cond)
        return out if self.prediction == "epsilon" else eps_from_x0(out, noisy_flat, t, self.schedule)

    def x0_from_condition(self, noisy_flat, t, cond):
        """Predicted clean action on flattened inputs, whatever the head predicts."""
        out = self.model_output(noisy_flat, t, cond)
        if self.prediction == "sample":
            return out
        alpha, sigma = self.schedule.alpha_sigma(t)
        return (noisy_flat - sigma.unsqueeze(-1) * out) / alpha.unsqueeze(-1)

    def action_jacobian(self, kind: str, noisy_flat: torch.Tensor, t: torch.Tensor,
                        cond: torch.Tensor | None) -> torch.Tensor | None:
        """``d x0_hat / d a`` (``kind="x0"``) or ``d eps_hat / d a`` (``"eps"``), ``[B, D, D]``, at flattened noisy
        actions ``[B, D]``, times ``[B]`` and conditions ``[B, C]``, from the backbone's ``forward_with_jacobian``
        (the MLP backbones: forward tangents, one first-order graph, compiled after :meth:`compile_denoiser`);
        ``None`` for a backbone without it (the contraction term then differentiates twice with autograd)."""
        if kind not in ("x0", "eps"):
            raise ValueError(f"kind must be 'x0' or 'eps', got {kind!r}")
        if not self._has_tangent_jacobian():
            return None
        compiled = self._compiled_graph("jacobian", in_eager_context=True)  # first order: compiled even there
        return (compiled or self._action_jacobian)(kind, noisy_flat, t, cond)

    def _action_jacobian(self, kind, noisy_flat, t, cond):
        _, jac = self.denoiser.forward_with_jacobian(noisy_flat, t, cond)
        if (kind == "x0") == (self.prediction == "sample"):
            return jac
        # the other quantity: x0 = (a - sigma eps) / alpha, eps = (a - alpha x0) / sigma
        alpha, sigma = self.schedule.alpha_sigma(t)
        scale, shift = (sigma, alpha) if kind == "x0" else (alpha, sigma)
        eye = torch.eye(jac.shape[-1], dtype=jac.dtype, device=jac.device)
        return (eye - scale.reshape(-1, 1, 1) * jac) / shift.reshape(-1, 1, 1)

    # --- public API --------------------------------------------------------------------------

    def add_noise(self, action: torch.Tensor, t: torch.Tensor, noise: torch.Tensor | None = None):
        """Forward process ``a_t = alpha_t a + sigma_t eps``; returns ``(noisy_action, noise)``."""
        if noise is None:
            noise = torch.randn_like(action)
        t = torch.as_tensor(t, dtype=action.dtype, device=action.device)
        if 0 < t.ndim < action.ndim:  # one time per sample: broadcast over the action dims
            t = t.reshape(t.shape + (1,) * (action.ndim - t.ndim))
        return self.schedule.alpha(t) * action + self.schedule.sigma(t) * noise, noise

    def _call(self, fn, noisy_action, t, observation):
        flat, batch = self._flat_action(noisy_action)
        cond, _ = self.encode(observation)
        out = fn(flat, self._times(t, flat.shape[0], flat), cond)
        return out.reshape(noisy_action.shape)

    def predict_noise(self, noisy_action: torch.Tensor, t, observation: torch.Tensor | None) -> torch.Tensor:
        """``eps_theta(a_t, s, t)``, same shape as ``noisy_action``."""
        return self._call(self.eps_from_condition, noisy_action, t, observation)

    def denoise(self, noisy_action: torch.Tensor, t, observation: torch.Tensor | None) -> torch.Tensor:
        """The predicted clean action ``a0_hat(a_t, s, t)``, same shape as ``noisy_action``."""
        return self._call(self.x0_from_condition, noisy_action, t, observation)

    def x0_fn(self, cond: torch.Tensor | None, clip: bool | None = None):
        """``(x, t) -> a0_hat`` for the samplers, conditioned on ``cond`` and clipped to the bounds."""
        fn = lambda x, t: self.x0_from_condition(x, t, cond)  # noqa: E731
        clip = self.clip_denoised if clip is None else clip
        return clipped(fn, self.action_low, self.action_high) if clip else fn

    def initial_noise(self, shape, *, device=None, dtype=torch.float32, generator: torch.Generator | None = None,
                      temperature: float | None = None) -> torch.Tensor:
        """``N(0, temperature^2 I)`` under ExplorationType.RANDOM (or unset), zeros otherwise."""
        mode = exploration_type()
        if mode not in (None, ExplorationType.RANDOM):
            return torch.zeros(shape, device=device, dtype=dtype)
        temperature = self.temperature if temperature is None else temperature
        return temperature * torch.randn(shape, device=device, dtype=dtype, generator=generator)

    def _time_grid(self, num_steps: int, dtype, device) -> torch.Tensor:
        """The solver's time grid, built once per (schedule, steps, spacing, dtype, device): its
        float64 construction cost more than a small-batch denoiser call. Read-only."""
        key = (self.schedule, num_steps, self.time_spacing, dtype, device)
        cache = self.__dict__.setdefault("_time_grid_cache", {})
        if key not in cache:
            cache[key] = self.schedule.time_grid(num_steps, spacing=self.time_spacing, dtype=dtype, device=device)
        return cache[key]

    def sample(self, observation: torch.Tensor | TensorDictBase | None, noise: torch.Tensor | None = None, *,
               num_samples: int | None = None, solver: str | None = None, num_steps: int | None = None,
               temperature: float | None = None, generator: torch.Generator | None = None,
               return_trajectory: bool = False):
        """Actions for ``observation`` (batch shape ``S``): ``[*S, *action_shape]``, or ``[*S, N, ...]``
        with ``num_samples=N`` candidates per state. The observation is encoded once (then repeated
        for the candidates); every solver step reuses that condition. ``noise`` (flattened to
        ``[-1, D]`` in that order) replaces the initial latent. With ``return_trajectory=True`` also returns the
        solver's :class:`~torchrl_cdp.diffusion.SamplerTrajectory` (flattened actions)."""
        cond, batch = self.encode(observation)
        if cond is not None and num_samples is not None:
            cond = cond.repeat_interleave(num_samples, dim=0)
        n = cond.shape[0] if cond is not None else (num_samples or 1)
        ref = self.action_low if self.action_low is not None else next(self.denoiser.parameters())
        if noise is None:
            x = self.initial_noise((n, self.action_numel), device=ref.device, dtype=ref.dtype,
                                   generator=generator, temperature=temperature)
        else:
            if not torch.is_floating_point(noise):
                raise ValueError(f"noise must be a floating-point tensor, got dtype {noise.dtype}")
            x = noise.to(device=ref.device, dtype=ref.dtype).reshape(-1, self.action_numel)
            if x.shape[0] != n:
                raise ValueError(f"noise holds {x.shape[0]} latents of size {self.action_numel}, expected {n}")
        solver = solver or self.solver
        sampler = get_sampler(solver)
        ts = self._time_grid(self.num_steps if num_steps is None else num_steps, x.dtype, x.device)
        ts = ts.clone() if return_trajectory else ts  # the trajectory hands ts to the caller
        compiled = self._compiled_graph("solve")
        if compiled is not None and solver != "ddpm" and not return_trajectory and not torch.is_grad_enabled():
            x, traj = compiled(cond, x, ts, solver), None  # the whole solver loop as one graph
        else:
            x0_fn = self.x0_fn(cond)
            # DDPM draws noise at every step: seed it with ``generator``, and keep it off outside RANDOM
            # exploration so that DETERMINISTIC sampling is deterministic for every solver
            extra = {}
            if solver == "ddpm":
                extra = {"generator": generator, "noise": exploration_type() in (None, ExplorationType.RANDOM)}
            out = sampler(x0_fn, x, ts, self.schedule, return_trajectory=return_trajectory, **extra)
            x, traj = out if return_trajectory else (out, None)
            if self.num_extra_steps:
                x = diffusion_x_steps(x0_fn, x, ts[-1], self.num_extra_steps)
        if self.action_low is not None or self.action_high is not None:
            x = x.clamp(min=self.action_low, max=self.action_high)
        shape = tuple(batch) + ((num_samples,) if num_samples is not None else ()) + self.action_shape
        x = x.reshape(shape)
        return (x, traj) if return_trajectory else x

    def sampler_steps(self, num_steps: int | None = None, solver: str | None = None, *, dtype=torch.float32,
                      device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every step :meth:`sample` takes, as ``(times, a, b)`` (each ``[M]``): step ``i`` starts at
        ``times[i]`` and its Jacobian with respect to its state is ``a_i I + b_i J_x0(x_i, times[i])``.

        ``M = num_steps + num_extra_steps``: the solver's steps on its grid (its spacing; DPM-Solver++(2M)'s
        multistep coefficient on the current prediction; DDPM's mean map), then DBC's Diffusion-X steps
        ``x <- x0_hat(x, t_end)`` (``a = 0``, ``b = 1``). The contraction penalties of
        :mod:`torchrl_cdp.contraction` take their step maps from here, so they bound the steps the
        sampler actually takes. Clipping of the prediction (``clip_denoised``) is not in ``b``; it only
        lowers the Jacobian where it acts."""
        solver = solver or self.solver
        ts = self._time_grid(self.num_steps if num_steps is None else num_steps, dtype, device)
        a, b = solver_step_coefficients(solver, ts, self.schedule)
        times = ts[:-1]
        if self.num_extra_steps:
            n = self.num_extra_steps
            times = torch.cat([times, ts[-1:].expand(n)])
            a = torch.cat([a, a.new_zeros(n)])
            b = torch.cat([b, b.new_ones(n)])
        return times, a, b

    def sampler_map(self, cond: torch.Tensor | None, noise: torch.Tensor) -> torch.Tensor:
        """The sampler as a differentiable map from initial latents ``noise`` ``[B, D]`` to flattened actions
        ``[B, D]``, for encoded conditions ``cond`` ``[B, C]``: the actor's solver on its grid, then the
        Diffusion-X steps; DDPM without its step noise (its mean map); no clamping to the action bounds. What
        the ``end_to_end`` contraction penalty differentiates (:func:`torchrl_cdp.objectives.common.contraction_term`)."""
        return self._solve(cond, noise, self._time_grid(self.num_steps, noise.dtype, noise.device), self.solver)

    def sampler_states(self, cond: torch.Tensor | None, noise: torch.Tensor, *, num_steps: int | None = None,
                       solver: str | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """The states ``[M, B, D]`` at which each step of :meth:`sampler_steps` is taken, from the initial
        latents ``noise`` ``[B, D]`` and encoded conditions ``cond`` ``[B, C]`` (no gradient)."""
        solver = solver or self.solver
        ts = self._time_grid(self.num_steps if num_steps is None else num_steps, noise.dtype, noise.device)
        x0_fn = self.x0_fn(cond)
        extra = {"generator": generator, "noise": True} if solver == "ddpm" else {}
        with torch.no_grad():
            x, traj = get_sampler(solver)(x0_fn, noise, ts, self.schedule, return_trajectory=True, **extra)
            states = [traj.xs[:-1]]
            for _ in range(self.num_extra_steps):
                states.append(x.unsqueeze(0))
                x = x0_fn(x, ts[-1].to(x.dtype).expand(x.shape[0]))
        return torch.cat(states)

    def read_observation(self, tensordict: TensorDictBase) -> torch.Tensor | TensorDictBase | None:
        """What :meth:`sample` conditions on: the ``in_keys[0]`` entry, or ``tensordict.select(*in_keys)``
        when the actor reads several keys or the keys of its encoder (an encoder with ``in_keys``, such
        as :class:`~torchrl_cdp.nn.ObservationEncoder`, reads a TensorDict, even of one key); ``None`` for an
        unconditional actor without the key. A missing key raises a KeyError that lists the keys present."""
        if len(self.in_keys) > 1 or list(getattr(self.observation_encoder, "in_keys", ())) == self.in_keys:
            missing = [key for key in self.in_keys if key not in tensordict.keys(True)]
            if missing:
                raise KeyError(f"ContractiveDiffusionActor expected keys {self.in_keys} in the input tensordict, "
                               f"missing {missing}; found keys {list(tensordict.keys(True, True))}")
            return tensordict.select(*self.in_keys)
        observation = tensordict.get(self.in_keys[0], None)
        if observation is None and self.obs_shape != (0,):
            raise KeyError(f"ContractiveDiffusionActor expected key {self.in_keys[0]!r} in the input tensordict, "
                           f"found keys {list(tensordict.keys(True, True))}")
        return observation

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = self.read_observation(tensordict)
        if observation is None:  # unconditional: one action per entry of the tensordict's batch
            batch = tensordict.batch_size
            action = self.sample(None, num_samples=batch.numel()).reshape(*batch, *self.action_shape)
        else:
            action = self.sample(observation)
        tensordict.set(self.out_keys[0], action)
        return tensordict
