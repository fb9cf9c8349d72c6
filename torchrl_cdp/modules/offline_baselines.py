"""Policy networks of the non-diffusion offline-RL baselines of the paper's Table 1: BC and IQL.

Both are plain TorchRL actors, so the losses are TorchRL's own: :func:`make_bc_actor` is a
deterministic MLP whose output goes through a ``tanh`` scaled to the action bounds (a TorchRL
:class:`~torchrl.modules.Actor`, trained with :class:`~torchrl.objectives.BCLoss` and its MSE), and
:func:`make_iql_actor` is IQL's Tanh-Gaussian policy (a :class:`~torchrl.modules.ProbabilisticActor`
with a :class:`~torchrl.modules.TanhNormal`, trained with :class:`~torchrl.objectives.IQLLoss`'s
advantage-weighted likelihood and evaluated at its deterministic sample). IQL's paper (Kostrikov et
al. 2022, appendix B) uses 2 x 256 ReLU layers for the actor, as the defaults here.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> from torchrl.objectives import BCLoss
    >>> spec = Bounded(-1.0, 1.0, shape=(2,))
    >>> bc = make_bc_actor(3, 2, spec, hidden_dim=32)
    >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1}, [8])
    >>> BCLoss(bc, loss_function="l2")(batch)["loss_bc"].shape
    torch.Size([])
    >>> iql = make_iql_actor(3, 2, spec, hidden_dim=32)
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
    ...     action = iql(TensorDict({"observation": torch.randn(4, 3)}, [4]))["action"]
    >>> action.shape, bool(action.abs().max() <= 1)
    (torch.Size([4, 2]), True)
"""
from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal

__all__ = ["ScaledTanh", "make_bc_actor", "make_iql_actor"]


def _bounds(spec: TensorSpec, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of a bounded action spec of shape ``(action_dim,)``."""
    if not isinstance(spec, Bounded):
        raise TypeError(f"spec must be a torchrl.data.Bounded action spec (the policy squashes into its bounds), "
                        f"got {type(spec).__name__}")
    if tuple(spec.shape) != (action_dim,):
        raise ValueError(f"spec has shape {tuple(spec.shape)} but action_dim is {action_dim}: expected "
                         f"({action_dim},)")
    low = spec.space.low.detach().to(torch.float32).clone()
    high = spec.space.high.detach().to(torch.float32).clone()
    if not bool(torch.isfinite(low).all() and torch.isfinite(high).all() and (low < high).all()):
        raise ValueError(f"spec bounds must be finite with low < high, got low={low.tolist()}, high={high.tolist()}")
    return low, high


def _check_sizes(obs_dim: int, action_dim: int, hidden_dim: int, num_layers: int) -> None:
    for name, value, least in (("obs_dim", obs_dim, 1), ("action_dim", action_dim, 1), ("hidden_dim", hidden_dim, 1),
                               ("num_layers", num_layers, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an int >= {least}, got {value!r}")


class ScaledTanh(nn.Module):
    """``low + (high - low) * (tanh(x) + 1) / 2``: any real vector into the box ``[low, high]``."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.center + self.half_range * torch.tanh(x)


def make_bc_actor(obs_dim: int, action_dim: int, spec: Bounded, *, hidden_dim: int = 256,
                  num_layers: int = 2) -> Actor:
    """BC's policy: ``num_layers`` x ``hidden_dim`` ReLU MLP, ``tanh`` scaled to the bounds of ``spec``.

    A TorchRL :class:`~torchrl.modules.Actor` reading ``"observation"`` and writing ``"action"``;
    :class:`~torchrl.objectives.BCLoss` trains it with the MSE to the dataset actions.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor = make_bc_actor(3, 2, Bounded(-2.0, 2.0, shape=(2,)), hidden_dim=16)
        >>> out = actor(TensorDict({"observation": torch.randn(5, 3)}, [5]))
        >>> out["action"].shape, bool(out["action"].abs().max() <= 2)
        (torch.Size([5, 2]), True)
    """
    _check_sizes(obs_dim, action_dim, hidden_dim, num_layers)
    low, high = _bounds(spec, action_dim)
    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=action_dim, num_cells=[hidden_dim] * num_layers,
            activation_class=nn.ReLU),
        ScaledTanh(low, high),
    )
    return Actor(net, in_keys=["observation"], out_keys=["action"], spec=spec)


def make_iql_actor(obs_dim: int, action_dim: int, spec: Bounded, *, hidden_dim: int = 256, num_layers: int = 2,
                   min_scale: float = 1e-3) -> ProbabilisticActor:
    """IQL's policy: a ``num_layers`` x ``hidden_dim`` ReLU MLP giving ``loc`` and ``scale`` of a
    :class:`~torchrl.modules.TanhNormal` squashed into the bounds of ``spec``.

    A :class:`~torchrl.modules.ProbabilisticActor` reading ``"observation"`` and writing ``"action"``;
    it samples under ``ExplorationType.RANDOM`` and returns its deterministic sample (``tanh`` of the
    location, scaled) under ``DETERMINISTIC``, which is how IQL is evaluated. ``scale`` is
    ``biased_softplus_1`` of the network output, at least ``min_scale``. Dataset actions on the bounds
    have a finite log-likelihood (TorchRL's safe ``atanh``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor = make_iql_actor(3, 2, Bounded(-1.0, 1.0, shape=(2,)), hidden_dim=16)
        >>> td = TensorDict({"observation": torch.randn(5, 3)}, [5])
        >>> dist = actor.get_dist(td)
        >>> dist.log_prob(torch.zeros(5, 2)).shape
        torch.Size([5])
    """
    _check_sizes(obs_dim, action_dim, hidden_dim, num_layers)
    if not min_scale > 0:
        raise ValueError(f"min_scale must be > 0, got {min_scale}")
    low, high = _bounds(spec, action_dim)
    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=[hidden_dim] * num_layers,
            activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=min_scale),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], out_keys=["action"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high, "tanh_loc": False},
        default_interaction_type=ExplorationType.RANDOM,
    )
