"""Q critics for EDP and the evaluation policy that picks among diffusion samples by their Q-value.

:func:`make_qvalue_network` builds CleanDiffuser's / Diffusion-QL's critic (an MLP with LayerNorm and
Mish) as a :class:`~torchrl.modules.ValueOperator`. :class:`QSelectionActor` is EDP's evaluation
policy (docs/method.md, 'Baseline settings'): ``N`` candidates per state from a
:class:`~torchrl_cdp.ContractiveDiffusionActor`, scored by the minimum over the Q ensemble, one drawn
with probabilities ``softmax(temperature * min Q)`` (or the best one).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.modules import QSelectionActor, make_qvalue_network
    >>> actor = ContractiveDiffusionActor(2, 3, num_steps=3, action_low=-1.0, action_high=1.0)
    >>> policy = QSelectionActor(actor, make_qvalue_network(3, 2, hidden_dim=32), num_candidates=16)
    >>> policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))["action"].shape
    torch.Size([4, 2])
"""
from __future__ import annotations

import contextlib
import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.modules import ValueOperator

from ..nn.activations import Mish
from .actor import _as_shape

__all__ = ["QValueMLP", "make_qvalue_network", "QSelectionActor"]


class QValueMLP(nn.Module):
    """``Q(s, a)``: ``num_layers`` x (``Linear -> LayerNorm -> Mish``) on ``[s, a]``, then ``Linear(., 1)``.

    ``action_dim`` may be a shape (action chunks): the action's trailing dims are flattened.
    """

    def __init__(self, obs_dim: int, action_dim: int | Sequence[int], hidden_dim: int = 256, num_layers: int = 3):
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        if not isinstance(obs_dim, int) or obs_dim < 1:
            raise ValueError(f"obs_dim must be a positive int, got {obs_dim!r}")
        self.obs_dim = obs_dim
        self.action_shape = _as_shape(action_dim, "action_dim")
        self.action_numel = math.prod(self.action_shape)
        layers, width = [], self.obs_dim + self.action_numel
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), nn.LayerNorm(hidden_dim), Mish()]
            width = hidden_dim
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        n = len(self.action_shape)
        if tuple(action.shape[action.ndim - n:]) != self.action_shape:
            raise ValueError(f"action must end with shape {self.action_shape}, got {tuple(action.shape)}")
        if observation.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"observation must end with shape ({self.obs_dim},), got {tuple(observation.shape)}")
        action = action.reshape(*action.shape[: action.ndim - n], self.action_numel)
        obs = observation.expand(*action.shape[:-1], self.obs_dim)
        return self.mlp(torch.cat([obs, action], -1))


def make_qvalue_network(obs_dim: int, action_dim: int | Sequence[int], hidden_dim: int = 256, num_layers: int = 3, *,
                        in_keys: Sequence[NestedKey] = ("observation", "action"),
                        out_keys: Sequence[NestedKey] = ("state_action_value",)) -> ValueOperator:
    """EDP's critic (256 wide, 3 LayerNorm+Mish layers by default) as a ``ValueOperator`` reading
    ``in_keys = [observation, action]`` and writing ``state_action_value`` of shape ``[*batch, 1]``."""
    return ValueOperator(QValueMLP(obs_dim, action_dim, hidden_dim, num_layers), in_keys=list(in_keys),
                         out_keys=list(out_keys))


class QSelectionActor(TensorDictModuleBase):
    """Draw ``num_candidates`` actions per state, keep one by ``min_i Q_i(s, a)`` (EDP's evaluation policy).

    Under ``ExplorationType.RANDOM`` (or unset) the candidate ``k`` is drawn with probability
    ``softmax(temperature * min_i Q_i(s, a_k))``; under ``DETERMINISTIC`` (or ``MODE`` / ``MEAN``), or
    with ``temperature=None``, the best candidate is kept. The candidates always start from random
    latents: a deterministic latent would make all of them equal. Runs under ``torch.no_grad``.

    Args:
        actor: the :class:`~torchrl_cdp.ContractiveDiffusionActor` that proposes candidates.
        qvalue_network: a Q module reading the observation keys and the actor's action key.

    Keyword Args:
        num_candidates: ``N`` (50 for MuJoCo, 200 for AntMaze in EDP).
        temperature: ``weight_temperature`` of the softmax; ``None`` always takes the argmax.
        qvalue_params: parameters of a Q ensemble with a leading ensemble dimension (e.g.
            ``loss.target_qvalue_network_params``); ``None`` uses ``qvalue_network`` as it is.
        actor_params: parameters loaded into ``actor`` while sampling (e.g. the EMA/target copy);
            ``None`` uses the actor's own.

    Use :meth:`from_loss` to build it from an :class:`~torchrl_cdp.EDPLoss`; the parameters are
    shared, not copied, so the policy follows training.
    """

    def __init__(self, actor, qvalue_network, *, num_candidates: int = 50, temperature: float | None = None,
                 qvalue_params: TensorDictBase | None = None, actor_params: TensorDictBase | None = None):
        super().__init__()
        if int(num_candidates) < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        if temperature is not None and not temperature >= 0:
            raise ValueError(f"temperature must be >= 0 or None, got {temperature}")
        self.actor = actor
        self.qvalue_network = qvalue_network
        self.qvalue_params = qvalue_params
        self.actor_params = actor_params
        self.num_candidates = int(num_candidates)
        self.temperature = None if temperature is None else float(temperature)
        self.action_key = actor.out_keys[0]
        if self.action_key not in qvalue_network.in_keys:
            raise KeyError(f"the qvalue_network reads {qvalue_network.in_keys}, which lacks the actor's action "
                           f"key {self.action_key!r}")
        self.value_key = qvalue_network.out_keys[0]
        self._q_obs_keys = [k for k in qvalue_network.in_keys if k != self.action_key]
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *self._q_obs_keys]))
        self.out_keys = [self.action_key]

    @classmethod
    def from_loss(cls, loss, *, use_target: bool = True, **kwargs) -> "QSelectionActor":
        """The evaluation policy of an :class:`~torchrl_cdp.EDPLoss`: its target (EMA) actor and target Q
        ensemble with ``use_target=True`` (as EDP evaluates), else the online ones."""
        prefix = "target_" if use_target else ""
        return cls(loss.actor_network, loss.qvalue_network,
                   actor_params=getattr(loss, f"{prefix}actor_network_params"),
                   qvalue_params=getattr(loss, f"{prefix}qvalue_network_params"), **kwargs)

    def scores(self, tensordict: TensorDictBase, candidates: torch.Tensor) -> torch.Tensor:
        """``min_i Q_i(s, a_k)`` of candidates ``[*S, N, *action_shape]``: ``[*S, N]``."""
        n_act = len(self.actor.action_shape)
        batch = candidates.shape[: candidates.ndim - n_act]
        inputs = {}
        for key in self._q_obs_keys:
            value = tensordict.get(key)
            value = value.unsqueeze(len(batch) - 1)
            inputs[key] = value.expand(*batch, *value.shape[len(batch):])
        td = TensorDict(inputs, batch_size=batch)
        td.set(self.action_key, candidates)
        if self.qvalue_params is None:
            values = self.qvalue_network(td).get(self.value_key).unsqueeze(0)
        else:
            members = []
            for params in self.qvalue_params.unbind(0):
                with params.to_module(self.qvalue_network):
                    members.append(self.qvalue_network(td.copy()).get(self.value_key))
            values = torch.stack(members)
        if values.ndim > len(batch) + 1:
            values = values.squeeze(-1)
        return values.min(0).values

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in tensordict.keys(True):
                found = ", ".join(sorted(map(repr, tensordict.keys(True, True))))
                raise KeyError(f"QSelectionActor expected key {key!r} in the input tensordict, found [{found}]")
        mode = exploration_type()
        observation = tensordict.get(self.actor.in_keys[0])
        params = self.actor_params.to_module(self.actor) if self.actor_params is not None else contextlib.nullcontext()
        with params, set_exploration_type(ExplorationType.RANDOM):
            candidates = self.actor.sample(observation, num_samples=self.num_candidates)
        q = self.scores(tensordict, candidates)  # [*S, N]
        if self.temperature is None or mode not in (None, ExplorationType.RANDOM):
            index = q.argmax(-1)
        else:
            index = torch.distributions.Categorical(logits=self.temperature * q).sample()
        n_act = len(self.actor.action_shape)
        gather = index.reshape(*index.shape, 1, *([1] * n_act)).expand(*index.shape, 1, *self.actor.action_shape)
        action = candidates.gather(index.ndim, gather).squeeze(index.ndim)
        tensordict.set(self.action_key, action)
        return tensordict
