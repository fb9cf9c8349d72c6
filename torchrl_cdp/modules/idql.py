"""IDQL's state-value network and evaluation policy (Hansen-Estruch et al. 2023).

IDQL trains an IQL critic (twin ``Q``, expectile ``V``) beside a diffusion actor fitted by behaviour
cloning, and acts by *resampling*: ``N`` candidates per state from the (EMA) diffusion actor, one
kept with weights from the critic's advantage ``A = min_i Q_i(s, a) - V(s)``
(:func:`selection_probabilities`):

- ``"expectile"``: ``w = |tau - 1(A < 0)|`` (``tau`` if ``A >= 0``, ``1 - tau`` otherwise), the
  implicit policy of the expectile value loss (IDQL section 4, with the behaviour density left out
  as IDQL does), drawn with probabilities ``w / sum w``;
- ``"softmax"``: ``softmax(temperature * A)`` (AWR-style weights; CleanDiffuser's IDQL pipeline);
- ``"greedy"``: the candidate of largest ``min_i Q_i`` (IDQL's ``eval_actions``).

:func:`make_value_network` builds IQL's ``V(s)`` (256 x 2 ReLU MLP) as a TensorDict module.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.modules import make_qvalue_network
    >>> from torchrl_cdp.modules.idql import IDQLSelectionActor, make_value_network
    >>> actor = ContractiveDiffusionActor(2, 3, num_steps=3, action_low=-1.0, action_high=1.0)
    >>> policy = IDQLSelectionActor(actor, make_qvalue_network(3, 2, hidden_dim=32),
    ...                             make_value_network(3, hidden_dim=32), num_candidates=16)
    >>> policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))["action"].shape
    torch.Size([4, 2])
"""
from __future__ import annotations

import contextlib
import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.modules import ValueOperator

from .q_selection import QSelectionActor

__all__ = ["WEIGHTINGS", "ValueMLP", "make_value_network", "selection_probabilities", "IDQLSelectionActor"]

WEIGHTINGS = ("expectile", "softmax", "greedy")


class ValueMLP(nn.Module):
    """``V(s)``: ``num_layers`` x (``Linear -> ReLU``) on the observation, then ``Linear(., 1)`` (IQL's value net)."""

    def __init__(self, obs_dim: int, hidden_dim: int = 256, num_layers: int = 2):
        super().__init__()
        if not isinstance(obs_dim, int) or obs_dim < 1:
            raise ValueError(f"obs_dim must be a positive int, got {obs_dim!r}")
        if not isinstance(hidden_dim, int) or hidden_dim < 1:
            raise ValueError(f"hidden_dim must be a positive int, got {hidden_dim!r}")
        if not isinstance(num_layers, int) or num_layers < 1:
            raise ValueError(f"num_layers must be an int >= 1, got {num_layers!r}")
        self.obs_dim = obs_dim
        layers, width = [], obs_dim
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
            width = hidden_dim
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"observation must end with shape ({self.obs_dim},), got {tuple(observation.shape)}")
        return self.mlp(observation)


def make_value_network(obs_dim: int, hidden_dim: int = 256, num_layers: int = 2, *,
                       in_keys: Sequence[NestedKey] = ("observation",),
                       out_keys: Sequence[NestedKey] = ("state_value",)) -> TensorDictModule:
    """IQL / IDQL's state-value network (``num_layers`` x ``hidden_dim`` ReLU MLP) as a ``ValueOperator``
    reading ``observation`` and writing ``state_value`` of shape ``[*batch, 1]``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> value = make_value_network(3, hidden_dim=8)
        >>> value(TensorDict({"observation": torch.randn(5, 3)}, [5]))["state_value"].shape
        torch.Size([5, 1])
    """
    return ValueOperator(ValueMLP(obs_dim, hidden_dim, num_layers), in_keys=list(in_keys), out_keys=list(out_keys))


def _check_expectile(expectile: float) -> float:
    expectile = float(expectile)
    if not 0.0 < expectile < 1.0:
        raise ValueError(f"expectile must be in (0, 1), got {expectile}")
    return expectile


def _check_temperature(temperature: float) -> float:
    temperature = float(temperature)
    if not (temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"temperature must be a finite number > 0, got {temperature}")
    return temperature


def selection_probabilities(advantage: torch.Tensor, weighting: str = "expectile", *, expectile: float = 0.7,
                            temperature: float = 3.0) -> torch.Tensor:
    """IDQL's resampling probabilities over the candidates (last dim of ``advantage = Q - V``).

    ``"expectile"``: ``w = |expectile - 1(A < 0)|`` normalised to sum to 1; ``"softmax"``:
    ``softmax(temperature * A)``; ``"greedy"``: one-hot on the largest advantage.

    Example:
        >>> selection_probabilities(torch.tensor([1.0, -2.0, 0.5, -0.1]), "expectile", expectile=0.7)
        tensor([0.3500, 0.1500, 0.3500, 0.1500])
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {list(WEIGHTINGS)}, got {weighting!r}")
    if weighting == "expectile":
        tau = _check_expectile(expectile)
        weights = torch.where(advantage < 0, 1.0 - tau, tau)
        return weights / weights.sum(-1, keepdim=True)
    if weighting == "softmax":
        return torch.softmax(_check_temperature(temperature) * advantage, -1)
    return nn.functional.one_hot(advantage.argmax(-1), advantage.shape[-1]).to(advantage.dtype)


class IDQLSelectionActor(QSelectionActor):
    """IDQL's policy: ``num_candidates`` actions per state from a diffusion actor, one resampled by
    the critic's advantage ``A = min_i Q_i(s, a) - V(s)`` (:func:`selection_probabilities`).

    Exploration types follow :class:`~torchrl_cdp.modules.QSelectionActor`: under
    ``ExplorationType.RANDOM`` (or unset; what :func:`~torchrl_cdp.envs.evaluate_policy` uses) the
    candidate is drawn with the ``weighting``'s probabilities; under ``DETERMINISTIC`` (or ``MODE`` /
    ``MEAN``) the greedy candidate (largest ``min_i Q_i``) is kept whatever the weighting, as IDQL's
    deterministic evaluation does. The candidates always start from random latents (a deterministic
    latent would make them all equal), so seed torch for repeatable actions. Runs under
    ``torch.no_grad``.

    Args:
        actor: the :class:`~torchrl_cdp.ContractiveDiffusionActor` that proposes candidates.
        qvalue_network: a Q module reading the observation keys and the actor's action key.
        value_network: a V module reading observation keys and writing one value per state
            (:func:`make_value_network`).

    Keyword Args:
        num_candidates: ``N`` (IDQL: 32 for locomotion, 128 for AntMaze).
        weighting: ``"expectile"`` (default), ``"softmax"`` or ``"greedy"``.
        expectile: ``tau`` of the expectile weights (the critic's expectile; 0.7 in IDQL locomotion).
        temperature: inverse temperature of the ``"softmax"`` weights.
        qvalue_params: parameters of a Q ensemble with a leading ensemble dimension (e.g.
            ``loss.target_qvalue_network_params``); ``None`` uses ``qvalue_network`` as it is.
        value_params: parameters loaded into ``value_network`` (e.g. ``loss.value_network_params``).
        actor_params: parameters loaded into ``actor`` while sampling (e.g. the EMA copy).

    Use :meth:`from_loss` to build it from an :class:`~torchrl_cdp.objectives.idql.IDQLLoss`; the
    parameters are shared, not copied, so the policy follows training.
    """

    def __init__(self, actor, qvalue_network, value_network, *, num_candidates: int = 32,
                 weighting: str = "expectile", expectile: float = 0.7, temperature: float = 3.0,
                 qvalue_params: TensorDictBase | None = None, value_params: TensorDictBase | None = None,
                 actor_params: TensorDictBase | None = None):
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {list(WEIGHTINGS)}, got {weighting!r}")
        if qvalue_params is not None and qvalue_params.batch_dims == 0:  # a single Q net: an ensemble of one
            qvalue_params = qvalue_params.unsqueeze(0)
        super().__init__(actor, qvalue_network, num_candidates=num_candidates,
                         temperature=_check_temperature(temperature), qvalue_params=qvalue_params,
                         actor_params=actor_params)
        self.weighting = weighting
        self.expectile = _check_expectile(expectile)
        if not (isinstance(value_network, nn.Module) and getattr(value_network, "out_keys", None)):
            raise TypeError(f"value_network must be a TensorDict module with out_keys (see make_value_network), "
                            f"got {type(value_network).__name__}")
        self.value_network = value_network
        self.value_params = value_params
        self.state_value_key = value_network.out_keys[0]
        self.in_keys = list(dict.fromkeys([*self.in_keys, *value_network.in_keys]))

    @classmethod
    def from_loss(cls, loss, *, use_target: bool = True, **kwargs) -> "IDQLSelectionActor":
        """The evaluation policy of an :class:`~torchrl_cdp.objectives.idql.IDQLLoss`: with
        ``use_target=True`` the EMA actor and the target Q ensemble (as IDQL evaluates), else the
        online ones; always the loss's value network (IQL keeps no target ``V``). ``expectile``
        defaults to the loss's."""
        prefix = "target_" if use_target else ""
        kwargs.setdefault("expectile", loss.expectile)
        return cls(loss.actor_network, loss.qvalue_network, loss.value_network,
                   actor_params=getattr(loss, f"{prefix}actor_network_params"),
                   qvalue_params=getattr(loss, f"{prefix}qvalue_network_params"),
                   value_params=loss.value_network_params, **kwargs)

    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``V(s)`` of the states of ``tensordict``: ``[*S]``."""
        td = tensordict.select(*self.value_network.in_keys)
        params = self.value_params.to_module(self.value_network) if self.value_params is not None \
            else contextlib.nullcontext()
        with params:
            value = self.value_network(td).get(self.state_value_key)
        return value.squeeze(-1) if value.ndim > td.batch_dims else value

    def advantages(self, tensordict: TensorDictBase, candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(min_i Q_i(s, a_k), A_k = min_i Q_i(s, a_k) - V(s))`` of candidates ``[*S, N, *action_shape]``,
        both ``[*S, N]``."""
        q = self.scores(tensordict, candidates)
        return q, q - self.state_value(tensordict).unsqueeze(-1)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in tensordict.keys(True):
                found = ", ".join(sorted(map(repr, tensordict.keys(True, True))))
                raise KeyError(f"IDQLSelectionActor expected key {key!r} in the input tensordict, found [{found}]")
        mode = exploration_type()
        observation = self.actor.read_observation(tensordict)
        params = self.actor_params.to_module(self.actor) if self.actor_params is not None else contextlib.nullcontext()
        with params, set_exploration_type(ExplorationType.RANDOM):
            candidates = self.actor.sample(observation, num_samples=self.num_candidates)
        q, advantage = self.advantages(tensordict, candidates)  # [*S, N]
        if self.weighting == "greedy" or mode not in (None, ExplorationType.RANDOM):
            index = q.argmax(-1)
        else:
            probs = selection_probabilities(advantage, self.weighting, expectile=self.expectile,
                                            temperature=self.temperature)
            index = torch.distributions.Categorical(probs=probs).sample()
        n_act = len(self.actor.action_shape)
        gather = index.reshape(*index.shape, 1, *([1] * n_act)).expand(*index.shape, 1, *self.actor.action_shape)
        tensordict.set(self.action_key, candidates.gather(index.ndim, gather).squeeze(index.ndim))
        return tensordict
