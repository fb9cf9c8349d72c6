"""BC-GMM: robomimic's behaviour-cloning baseline with a Gaussian-mixture head, as a TorchRL actor.

:func:`make_gmm_actor` builds a :class:`~torchrl.modules.ProbabilisticActor` (subclass
:class:`GaussianMixtureActor`) that reads the same observation keys as
:class:`~torchrl_cdp.ContractiveDiffusionActor` in the imitation example and writes ``"action"``
``[*B, *action_shape]`` (one action or a chunk ``(horizon, action_dim)``). Its distribution,
:class:`GaussianMixture`, is a mixture of ``num_modes`` diagonal Gaussians whose event is the whole
action (chunk), so ``log_prob`` scores a whole chunk and TorchRL's own
:class:`~torchrl.objectives.BCLoss` trains it by negative log-likelihood (its distribution path:
the actor writes ``"logits"``, ``"loc"`` and ``"scale"``).

Settings follow robomimic's ``BC_GMM`` (``GMMActorNetwork`` with ``algo.gmm`` defaults): 5 modes, an
MLP of two 1024-wide ReLU layers, component means squashed by ``tanh`` into the action bounds, std
``softplus(.) + min_std`` with ``min_std = 1e-4``, unnormalised mixture logits, and "low-noise"
evaluation.

What the actor outputs:

- ``ExplorationType.DETERMINISTIC`` (TorchRL's default when no exploration type is set): the mean of
  the most likely component, ``loc[argmax(logits)]`` (:attr:`GaussianMixture.deterministic_sample`).
  It approximates the mixture's highest mode when the components are apart; it is not the mixture's
  mean, which would average the modes.
- ``ExplorationType.RANDOM``: a draw from the mixture (a component by its weight, then Gaussian
  noise). With ``low_noise_eval`` and the actor in eval mode (``actor.eval()``), the noise has std
  :data:`LOW_NOISE_SCALE` (1e-4), as robomimic does at test time: one component's mean, picked by its
  weight. Unlike robomimic, only sampling uses the small std: ``log_prob`` keeps the learnt stds
  in both modes, so a validation NLL computed in eval mode is the training NLL.

Bounds: the component means are squashed into ``[action_low, action_high]`` by ``tanh`` (as
robomimic, so that every mode and the deterministic action lie inside the bounds by construction),
and Gaussian noise can still leave them, so the actor projects its action onto its
:class:`~torchrl.data.Bounded` spec (TorchRL's ``safe=True``: a clamp). The density
(:meth:`~tensordict.nn.ProbabilisticTensorDictSequential.get_dist`) is the unclamped mixture.
The mixture has no reparameterised sample (``has_rsample`` is ``False``): the component choice is
discrete. ``BCLoss`` does not need one.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.objectives import BCLoss
    >>> from torchrl_cdp.modules.gmm import make_gmm_actor
    >>> _ = torch.manual_seed(0)
    >>> actor = make_gmm_actor((16, 7), obs_dim=9, obs_steps=2, hidden_dim=64)  # chunks, 2-step history
    >>> batch = TensorDict({"observation": torch.randn(8, 2, 9),
    ...                     "action": torch.rand(8, 16, 7) * 2 - 1}, batch_size=[8])
    >>> loss = BCLoss(actor)(batch)["loss_bc"]       # mean negative log-likelihood of the chunks
    >>> loss.shape, bool(torch.isfinite(loss))
    (torch.Size([]), True)
    >>> nll = -actor.get_dist(batch.clone()).log_prob(batch["action"]).mean()
    >>> torch.allclose(loss, nll)
    True
    >>> actor(batch.exclude("action"))["action"].shape
    torch.Size([8, 16, 7])
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import distributions as D
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor

from .actor import _as_shape

__all__ = ["LOW_NOISE_SCALE", "GaussianMixture", "GaussianMixtureHead", "GaussianMixtureActor", "make_gmm_actor"]

LOW_NOISE_SCALE = 1e-4  # robomimic's test-time std of every component (GMMActorNetwork, low_noise_eval)
DIST_KEYS = ("logits", "loc", "scale")  # BCLoss takes its NLL path when the actor writes loc / scale / logits


class GaussianMixture(D.MixtureSameFamily):
    """Mixture of diagonal Gaussians over a whole action (chunk): ``sum_k w_k N(a; loc_k, diag(scale_k^2))``.

    Args:
        logits: unnormalised mixture weights ``[*B, K]`` (``w = softmax(logits)``).
        loc: component means ``[*B, K, *event]``; ``event`` (one or more dims) is what
            :meth:`log_prob` scores jointly, e.g. ``(horizon, action_dim)``.
        scale: component stds, same shape as ``loc``, positive.

    Keyword Args:
        sample_scale: when set, :meth:`sample` draws ``loc_k + sample_scale * N(0, I)`` with ``k``
            drawn from the weights (robomimic's low-noise evaluation); :meth:`log_prob` always uses
            ``scale``.
        validate_args: as for every torch distribution.

    Example:
        >>> import torch
        >>> from torchrl_cdp.modules.gmm import GaussianMixture
        >>> dist = GaussianMixture(torch.tensor([0.0, 2.0]), torch.tensor([[-1.0], [1.0]]), torch.full((2, 1), 0.1))
        >>> dist.deterministic_sample      # mean of the most likely component
        tensor([1.])
        >>> dist.log_prob(torch.tensor([1.0])).exp()   # 0.88 * N(1; 1, 0.1^2) (the other mode adds ~0)
        tensor(3.5139)
    """

    def __init__(self, logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, *,
                 sample_scale: float | None = None, validate_args: bool | None = None):
        if loc.shape != scale.shape:
            raise ValueError(f"loc and scale must have the same shape [*B, K, *event], got {tuple(loc.shape)} "
                             f"and {tuple(scale.shape)}")
        if logits.ndim < 1 or loc.ndim < logits.ndim + 1 or loc.shape[:logits.ndim] != logits.shape:
            raise ValueError(f"logits must have shape [*B, K] and loc [*B, K, *event] (at least one event dim), "
                             f"got logits {tuple(logits.shape)} and loc {tuple(loc.shape)}")
        if sample_scale is not None and not sample_scale > 0:
            raise ValueError(f"sample_scale must be > 0 or None, got {sample_scale}")
        event_dims = loc.ndim - logits.ndim
        components = D.Independent(D.Normal(loc, scale, validate_args=validate_args), event_dims)
        super().__init__(D.Categorical(logits=logits, validate_args=validate_args), components,
                         validate_args=validate_args)
        self.sample_scale = sample_scale

    def _pick(self, per_component: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``per_component[..., index, *event]``: one component per entry of ``index`` (shape ``[*S, *B]``)."""
        event = self.event_shape
        index = index.reshape(*index.shape, 1, *(1,) * len(event)).expand(*index.shape, 1, *event)
        per_component = per_component.expand(*index.shape[:-len(event) - 1], *per_component.shape[-len(event) - 1:])
        return per_component.gather(index.ndim - len(event) - 1, index).squeeze(index.ndim - len(event) - 1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The mean of the most likely component, ``[*B, *event]`` (what TorchRL's DETERMINISTIC returns)."""
        return self._pick(self.component_distribution.mean, self.mixture_distribution.logits.argmax(-1))

    def sample(self, sample_shape: torch.Size | Sequence[int] = torch.Size()) -> torch.Tensor:
        if self.sample_scale is None:
            return super().sample(sample_shape)
        with torch.no_grad():
            index = self.mixture_distribution.sample(torch.Size(sample_shape))
            mean = self._pick(self.component_distribution.mean, index)
            return mean + self.sample_scale * torch.randn_like(mean)


class GaussianMixtureHead(TensorDictModuleBase):
    """Observation -> mixture parameters ``logits [*B, K]``, ``loc`` and ``scale`` ``[*B, K, *action_shape]``.

    An MLP (``num_layers`` x ``Linear(hidden_dim) -> ReLU``, then one linear layer) on the flattened
    observation, or on an ``observation_encoder``'s features; means ``low + (high - low) *
    (tanh(.) + 1) / 2``, stds ``softplus(.) + min_std``. Built by :func:`make_gmm_actor`, which
    documents the arguments.
    """

    def __init__(self, action_shape: Sequence[int], obs_shape: Sequence[int] | None, *,
                 in_keys: Sequence[NestedKey], observation_encoder: nn.Module | None, num_modes: int,
                 hidden_dim: int, num_layers: int, min_std: float, action_low: torch.Tensor,
                 action_high: torch.Tensor):
        super().__init__()
        self.in_keys, self.out_keys = list(in_keys), list(DIST_KEYS)
        self.action_shape = tuple(action_shape)
        self.action_numel = math.prod(self.action_shape)
        self.obs_shape = None if obs_shape is None else tuple(obs_shape)
        self.observation_encoder = observation_encoder
        self.num_modes, self.min_std = int(num_modes), float(min_std)
        self.hidden_dim, self.num_layers = int(hidden_dim), int(num_layers)  # for the actor's config
        if observation_encoder is not None:
            in_features = getattr(observation_encoder, "out_features", None)
            if not isinstance(in_features, int) or in_features < 1:
                raise ValueError(f"observation_encoder must have a positive int attribute out_features (its "
                                 f"feature size), got {in_features!r} on {type(observation_encoder).__name__}")
        else:
            in_features = math.prod(self.obs_shape)
        layers, width = [], in_features
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
            width = hidden_dim
        # one linear layer for the K means, K stds and K logits (robomimic has one layer per output)
        layers.append(nn.Linear(width, self.num_modes * (2 * self.action_numel + 1)))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("action_low", action_low)
        self.register_buffer("action_high", action_high)

    def _dtype(self) -> torch.dtype:
        return self.mlp[-1].weight.dtype

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """What the MLP reads, ``[*B, in_features]``: the encoder's output or the flattened observation."""
        missing = [key for key in self.in_keys if key not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"the GMM actor expected keys {self.in_keys} in the input tensordict, missing {missing}; "
                           f"found keys {list(tensordict.keys(True, True))}")
        encoder = self.observation_encoder
        if encoder is not None:
            # an encoder that names its keys (ObservationEncoder) reads a TensorDict, any other one a tensor
            reads_td = getattr(encoder, "in_keys", None) is not None
            features = encoder(tensordict.select(*self.in_keys) if reads_td else tensordict.get(self.in_keys[0]))
            if features.shape[-1:] != (encoder.out_features,):
                raise ValueError(f"observation_encoder returned shape {tuple(features.shape)}, expected "
                                 f"[..., {encoder.out_features}] (its out_features)")
            return features.to(self._dtype())
        observation = tensordict.get(self.in_keys[0])
        if not torch.is_floating_point(observation):
            raise ValueError(f"{self.in_keys[0]!r} must be a floating-point tensor, got dtype {observation.dtype}")
        if observation.dtype != self._dtype():
            raise ValueError(f"{self.in_keys[0]!r} has dtype {observation.dtype} but the actor's parameters are "
                             f"{self._dtype()}: cast the input (TorchRL's DoubleToFloat) or the actor (actor.to(...))")
        n = len(self.obs_shape)
        if observation.ndim < n or tuple(observation.shape[observation.ndim - n:]) != self.obs_shape:
            raise ValueError(f"{self.in_keys[0]!r} must have shape [*batch, {', '.join(map(str, self.obs_shape))}], "
                             f"got {tuple(observation.shape)}")
        return observation.reshape(*observation.shape[:observation.ndim - n], -1)

    def parameters_from_features(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(logits, loc, scale)`` from features ``[*B, in_features]``."""
        out = self.mlp(features)
        batch, k, d = out.shape[:-1], self.num_modes, self.action_numel
        raw_loc, raw_scale, logits = out.split([k * d, k * d, k], dim=-1)
        shape = (*batch, k, *self.action_shape)
        half = (self.action_high - self.action_low) / 2
        loc = (self.action_low + half) + half * torch.tanh(raw_loc.reshape(shape))
        scale = F.softplus(raw_scale.reshape(shape)) + self.min_std
        return logits, loc, scale

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in zip(self.out_keys, self.parameters_from_features(self.features(tensordict))):
            tensordict.set(key, value)
        return tensordict


class GaussianMixtureActor(ProbabilisticActor):
    """The BC-GMM policy: a :class:`GaussianMixtureHead` followed by a :class:`GaussianMixture`.

    A :class:`~torchrl.modules.ProbabilisticActor` (``safe=True`` on a bounded spec) that also switches
    the low-noise sampling on in eval mode when ``low_noise_eval``; build it with :func:`make_gmm_actor`.

    Attributes:
        action_shape, num_modes, action_low, action_high: the head's settings (the bounds are buffers
            of shape ``action_shape``, on the actor's device).
    """

    def __init__(self, head: GaussianMixtureHead, *, low_noise_eval: bool = True):
        spec = Bounded(head.action_low.reshape(head.action_shape), head.action_high.reshape(head.action_shape),
                       shape=head.action_shape, dtype=head.action_low.dtype)
        super().__init__(head, in_keys=list(DIST_KEYS), out_keys=["action"], spec=spec, safe=True,
                         distribution_class=GaussianMixture, distribution_kwargs={"sample_scale": None},
                         default_interaction_type=ExplorationType.DETERMINISTIC)
        self.low_noise_eval = bool(low_noise_eval)

    @classmethod
    def from_config(cls, config) -> GaussianMixtureActor:
        """The actor a :class:`~torchrl_cdp.modules.policy_config.GMMPolicyConfig` (or its dict) describes."""
        from .policy_config import GMMPolicyConfig, build_actor

        if not isinstance(config, GMMPolicyConfig):
            config = GMMPolicyConfig.from_dict(config)
        return build_actor(config)

    @property
    def config(self):
        """This actor's :class:`~torchrl_cdp.modules.policy_config.GMMPolicyConfig`."""
        from .policy_config import policy_config_of

        return policy_config_of(self)

    @property
    def head(self) -> GaussianMixtureHead:
        return self.module[0]

    @property
    def action_shape(self) -> tuple[int, ...]:
        return self.head.action_shape

    @property
    def num_modes(self) -> int:
        return self.head.num_modes

    @property
    def action_low(self) -> torch.Tensor:
        return self.head.action_low

    @property
    def action_high(self) -> torch.Tensor:
        return self.head.action_high

    def train(self, mode: bool = True) -> GaussianMixtureActor:
        super().train(mode)
        # robomimic samples with a tiny std when the policy is not training (GMMActorNetwork.forward_train)
        low_noise = self.low_noise_eval and not mode
        self.module[-1].distribution_kwargs["sample_scale"] = LOW_NOISE_SCALE if low_noise else None
        return self


def make_gmm_actor(action_shape: int | Sequence[int], obs_dim: int | Sequence[int] | None = None, *,
                   obs_steps: int = 1, observation_encoder: nn.Module | None = None,
                   in_keys: Sequence[NestedKey] | None = None, num_modes: int = 5, hidden_dim: int = 1024,
                   num_layers: int = 2, min_std: float = 1e-4, low_noise_eval: bool = True,
                   action_low: float | torch.Tensor = -1.0,
                   action_high: float | torch.Tensor = 1.0) -> GaussianMixtureActor:
    """robomimic's BC-GMM policy as a :class:`~torchrl.modules.ProbabilisticActor`; train it with ``BCLoss``.

    Args:
        action_shape: the action, ``action_dim`` or a chunk ``(horizon, action_dim)``; one mixture
            scores the whole of it.
        obs_dim: the observation size per step, or the full trailing observation shape (e.g.
            ``(obs_steps, obs_dim)``, as :class:`~torchrl_cdp.ContractiveDiffusionActor` takes it); leave
            it ``None`` with an ``observation_encoder``.

    Keyword Args:
        obs_steps: history length when ``obs_dim`` is an int: the observation is
            ``[*B, obs_steps, obs_dim]`` when ``obs_steps > 1`` and ``[*B, obs_dim]`` when it is 1. The
            imitation replay buffer keeps the step axis with one step too (``[B, 1, obs_dim]``): pass
            ``obs_dim=(1, obs_dim)`` there.
        observation_encoder: optional module giving ``[*B, out_features]`` features (its
            ``out_features`` attribute sets the MLP's input). One with an ``in_keys`` attribute (such as
            :class:`~torchrl_cdp.nn.ObservationEncoder`) receives ``tensordict.select(*in_keys)`` and
            lends the actor its keys; any other one (e.g. :class:`~torchrl_cdp.nn.MLPEncoder`) receives
            the tensor at the single in_key. Its ``obs_steps``, if it has one, must match ``obs_steps``
            unless that is left at 1.
        in_keys: observation keys (default the encoder's ``in_keys``, else ``["observation"]``).
        num_modes: mixture components (robomimic: 5).
        hidden_dim / num_layers: the MLP (robomimic's ``actor_layer_dims = (1024, 1024)``, ReLU).
        min_std: floor added to the softplus std (robomimic: 1e-4).
        low_noise_eval: in eval mode, RANDOM sampling draws a component's mean plus
            :data:`LOW_NOISE_SCALE` noise (robomimic's test-time behaviour); ``log_prob`` is unchanged.
        action_low / action_high: finite bounds, floats or tensors broadcastable to ``action_shape``;
            the means are ``tanh``-squashed into them and the action is clamped to them.

    Returns:
        a :class:`GaussianMixtureActor` with ``in_keys`` the observation keys and ``out_keys``
        ``["logits", "loc", "scale", "action"]``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_cdp.modules.gmm import make_gmm_actor
        >>> actor = make_gmm_actor(2, obs_dim=3, hidden_dim=32).eval()
        >>> td = TensorDict({"observation": torch.randn(4, 3)}, batch_size=[4])
        >>> with set_exploration_type(ExplorationType.RANDOM):   # a mode's mean, +- 1e-4 (low-noise eval)
        ...     actor(td)["action"].shape
        torch.Size([4, 2])
        >>> td["loc"].shape, td["logits"].shape                  # 5 components
        (torch.Size([4, 5, 2]), torch.Size([4, 5]))
    """
    shape = _as_shape(action_shape, "action_shape")
    if isinstance(num_modes, bool) or not isinstance(num_modes, int) or num_modes < 1:
        raise ValueError(f"num_modes must be an int >= 1, got {num_modes!r}")
    if not (isinstance(min_std, (int, float)) and math.isfinite(min_std) and min_std > 0):
        raise ValueError(f"min_std must be a finite float > 0 (robomimic uses 1e-4), got {min_std!r}")
    if not isinstance(num_layers, int) or num_layers < 0 or not isinstance(hidden_dim, int) or hidden_dim < 1:
        raise ValueError(f"num_layers must be an int >= 0 and hidden_dim an int >= 1, got {num_layers!r} and "
                         f"{hidden_dim!r}")
    if not isinstance(obs_steps, int) or obs_steps < 1:
        raise ValueError(f"obs_steps must be an int >= 1, got {obs_steps!r}")
    obs_shape = None
    if observation_encoder is not None:
        if obs_dim is not None:
            raise ValueError("give obs_dim or observation_encoder, not both: the encoder's out_features sets the "
                             "MLP's input")
        enc_steps = getattr(observation_encoder, "obs_steps", None)
        if obs_steps != 1 and enc_steps is not None and enc_steps != obs_steps:
            raise ValueError(f"obs_steps={obs_steps} does not match the observation_encoder's obs_steps={enc_steps}")
    elif obs_dim is None:
        raise ValueError("obs_dim is required without an observation_encoder")
    elif isinstance(obs_dim, int):
        obs_shape = _as_shape(obs_dim, "obs_dim")
        obs_shape = (obs_steps, *obs_shape) if obs_steps > 1 else obs_shape
    else:
        obs_shape = _as_shape(obs_dim, "obs_dim")
        if obs_steps != 1 and obs_shape[0] != obs_steps:
            raise ValueError(f"obs_dim={obs_shape} is a full observation shape; its first dim should be "
                             f"obs_steps={obs_steps}")

    if in_keys is None:
        in_keys = getattr(observation_encoder, "in_keys", None) or ["observation"]
    in_keys = list(in_keys)
    reads_td = getattr(observation_encoder, "in_keys", None) is not None
    if not in_keys or (len(in_keys) > 1 and not reads_td):
        raise ValueError(f"expected one observation key (several need an observation_encoder with in_keys that "
                         f"reads a TensorDict), got in_keys={in_keys}")

    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in (action_low, action_high))
    try:
        low, high = (b.expand(shape).clone() for b in (low, high))
    except RuntimeError as err:
        raise ValueError(f"action_low / action_high must broadcast to action_shape {shape}, got shapes "
                         f"{tuple(low.shape)} and {tuple(high.shape)}") from err
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (low < high).all()):
        raise ValueError(f"action_low must be < action_high and both finite (the means are tanh-squashed into "
                         f"them), got action_low={low.tolist()} and action_high={high.tolist()}")

    head = GaussianMixtureHead(shape, obs_shape, in_keys=in_keys, observation_encoder=observation_encoder,
                               num_modes=num_modes, hidden_dim=hidden_dim, num_layers=num_layers, min_std=min_std,
                               action_low=low, action_high=high)
    return GaussianMixtureActor(head, low_noise_eval=low_noise_eval)
