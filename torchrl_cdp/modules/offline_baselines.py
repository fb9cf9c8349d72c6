"""Policy networks of the non-diffusion offline-RL baselines: BC and IQL (the paper's Table 1), and FQL.

Both are plain TorchRL actors, so the losses are TorchRL's own: :func:`make_bc_actor` is a
deterministic MLP whose output goes through a ``tanh`` scaled to the action bounds (a TorchRL
:class:`~torchrl.modules.Actor`, trained with :class:`~torchrl.objectives.BCLoss` and its MSE), and
:func:`make_iql_actor` is IQL's Tanh-Gaussian policy (a :class:`~torchrl.modules.ProbabilisticActor`
with a :class:`~torchrl.modules.TanhNormal`, trained with :class:`~torchrl.objectives.IQLLoss`'s
advantage-weighted likelihood and evaluated at its deterministic sample). IQL's paper (Kostrikov et
al. 2022, appendix B) uses 2 x 256 ReLU layers for the actor, as the defaults here.

:func:`make_fql_loss` builds flow Q-learning (Park, Li and Levine 2025), a row beyond the paper, on
TorchRL's own :class:`~torchrl.objectives.FQLLoss` (new in torchrl 0.15; :func:`fql_unavailable` says why
it cannot be used with an older torchrl): a flow-matching behaviour policy, a one-step policy distilled
from it while it maximises Q, and a Q ensemble. :func:`make_fql_policy` is its evaluation policy.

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
from torchrl.objectives import ValueEstimators

from .q_selection import make_qvalue_network

__all__ = ["ScaledTanh", "fql_unavailable", "make_bc_actor", "make_fql_loss", "make_fql_policy", "make_iql_actor"]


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


def fql_unavailable() -> str | None:
    """Why TorchRL's ``FQLLoss`` cannot be used with the installed torchrl, or ``None`` if it can.

    ``FQLLoss``, ``FlowMatchingPolicy`` and ``OneStepPolicy`` are new in torchrl 0.15; with 0.14 this says
    which version to install.
    """
    try:
        from torchrl.modules import FlowMatchingPolicy, OneStepPolicy  # noqa: F401
        from torchrl.objectives import FQLLoss  # noqa: F401
    except ImportError:
        import torchrl

        return (f"FQL needs torchrl>=0.15 (torchrl.objectives.FQLLoss is new in 0.15), but torchrl "
                f"{torchrl.__version__} is installed: pip install 'torchrl>=0.15,<0.16'")
    return None


def make_fql_loss(obs_dim: int, action_dim: int, spec: Bounded, *, hidden_dim: int = 512, num_layers: int = 4,
                  critic_hidden_dim: int = 512, critic_num_layers: int = 4, num_flow_steps: int = 10,
                  alpha: float = 10.0, num_qvalue_nets: int = 2, q_aggregation: str = "mean",
                  normalize_q_loss: bool = False, gamma: float = 0.99):
    """Flow Q-learning (FQL, Park, Li and Levine 2025) as TorchRL's ``FQLLoss`` with its three networks.

    - the behaviour flow: a :class:`~torchrl.modules.FlowMatchingPolicy` whose velocity network is a
      ``num_layers`` x ``hidden_dim`` GELU MLP on ``[observation, action, time]``, integrated with
      ``num_flow_steps`` Euler steps (``loss.flow_policy``, trained by ``loss_flow``);
    - the one-step policy: a :class:`~torchrl.modules.OneStepPolicy`, the same MLP on
      ``[observation, noise]`` (``loss.actor_network``, trained by ``loss_actor``: ``alpha`` x the distance to
      the flow's action for the same noise, minus the mean Q);
    - ``num_qvalue_nets`` critics, each this package's :func:`~torchrl_cdp.modules.make_qvalue_network`
      (``critic_num_layers`` x ``critic_hidden_dim`` LayerNorm + Mish; FQL's are LayerNorm + GELU), with
      target copies for :class:`~torchrl.objectives.SoftUpdate` (``loss_qvalue``: TD(0) with discount
      ``gamma`` on the one-step policy's next action, the targets aggregated by ``q_aggregation``).

    The defaults are the FQL paper's (4 x 512 networks, 10 flow steps, two critics, mean aggregation,
    ``alpha`` 10 as on D4RL AntMaze; ``alpha`` is tuned per domain). The loss reads ``observation``,
    ``action`` and ``("next", observation | reward | done | terminated)``, the offline replay buffer's
    keys, and returns ``loss_flow``, ``loss_actor`` and ``loss_qvalue`` (to be summed and back-propagated;
    train them with constant learning rates, as FQL) besides per-sample ``distillation_loss``, ``q_loss``
    and ``target_value``. FQL acts in ``[-1, 1]`` (``FQLLoss`` clamps the one-step action there), so
    ``spec`` must have those bounds. Raises ``ImportError`` with torchrl < 0.15 (:func:`fql_unavailable`).

    Example (torchrl >= 0.15)::

        loss = make_fql_loss(obs_dim, action_dim, env.action_spec_unbatched)
        target_updater = SoftUpdate(loss, tau=0.005)
        out = loss(batch)  # a replay-buffer sample
        (out["loss_flow"] + out["loss_actor"] + out["loss_qvalue"]).backward()
        policy = make_fql_policy(loss)  # evaluate_policy(policy, env, ...)
    """
    problem = fql_unavailable()
    if problem is not None:
        raise ImportError(problem)
    from torchrl.modules import FlowMatchingPolicy, OneStepPolicy
    from torchrl.objectives import FQLLoss

    _check_sizes(obs_dim, action_dim, hidden_dim, num_layers)
    for name, value in (("critic_hidden_dim", critic_hidden_dim), ("critic_num_layers", critic_num_layers),
                        ("num_flow_steps", num_flow_steps), ("num_qvalue_nets", num_qvalue_nets)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if not alpha >= 0:
        raise ValueError(f"alpha (the distillation weight) must be >= 0, got {alpha}")
    if not 0 <= gamma <= 1:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    low, high = _bounds(spec, action_dim)
    if not bool((low == -1).all() and (high == 1).all()):
        raise ValueError(f"FQL acts in [-1, 1] (FQLLoss clamps its actions there), but spec has low={low.tolist()}, "
                         f"high={high.tolist()}: rescale the env's actions to [-1, 1]")

    def mlp(in_features):
        return MLP(in_features=in_features, out_features=action_dim, num_cells=[hidden_dim] * num_layers,
                   activation_class=nn.GELU)

    flow = FlowMatchingPolicy(mlp(obs_dim + action_dim + 1), action_dim, num_flow_steps)
    actor = OneStepPolicy(mlp(obs_dim + action_dim), action_dim)
    qvalue = make_qvalue_network(obs_dim, action_dim, hidden_dim=critic_hidden_dim, num_layers=critic_num_layers)
    # q_aggregation is checked by FQLLoss ("mean" or "min")
    loss = FQLLoss(flow, actor, qvalue, num_qvalue_nets=num_qvalue_nets, alpha=float(alpha),
                   q_aggregation=q_aggregation, normalize_q_loss=bool(normalize_q_loss))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=float(gamma))
    return loss


def make_fql_policy(loss) -> TensorDictModule:
    """The evaluation policy of an ``FQLLoss``: its one-step policy, reading ``"observation"`` and writing
    ``"action"`` from fresh ``N(0, I)`` noise, as FQL acts.

    It is ``loss.actor_network`` itself, whose parameters are the very tensors the loss trains (TorchRL's
    functional copy holds none), so the policy follows training and a loaded checkpoint without copying.
    The noise is drawn under every exploration type; :func:`torchrl_cdp.envs.evaluate_policy` runs it
    with either.
    """
    problem = fql_unavailable()
    if problem is not None:
        raise ImportError(problem)
    from torchrl.modules import OneStepPolicy
    from torchrl.objectives import FQLLoss

    if not isinstance(loss, FQLLoss):
        raise TypeError(f"loss must be a torchrl.objectives.FQLLoss (see make_fql_loss), got {type(loss).__name__}")
    if not isinstance(loss.actor_network, OneStepPolicy):
        raise TypeError(f"loss.actor_network must be a torchrl.modules.OneStepPolicy, got "
                        f"{type(loss.actor_network).__name__} (observation encoders are not supported here)")
    return loss.actor_network
