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

    def forward_ensemble(self, params: TensorDictBase, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``[E, *batch, 1]``: every member of an ensemble of this network at the same inputs.

        ``params`` holds this module's parameters with a leading ensemble dimension ``E`` (keys
        ``("mlp", "0", "weight")``, ...; the ``"module"`` entry of a loss's ``qvalue_network_params``).
        Equal to calling the module once per member (up to float rounding), without ``vmap`` or
        parameter swaps: the first layer of all members is one matrix product on the shared input,
        the others batched matrix products, LayerNorm and Mish one call each for the whole ensemble.
        """
        n = len(self.action_shape)
        if tuple(action.shape[action.ndim - n:]) != self.action_shape:
            raise ValueError(f"action must end with shape {self.action_shape}, got {tuple(action.shape)}")
        if observation.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"observation must end with shape ({self.obs_dim},), got {tuple(observation.shape)}")
        batch = action.shape[: action.ndim - n]
        action = action.reshape(-1, self.action_numel)
        obs = observation.expand(*batch, self.obs_dim).reshape(-1, self.obs_dim)
        h = torch.cat([obs, action], -1)  # [N, in], shared by every member
        tensors = []
        for i, layer in enumerate(self.mlp):
            if isinstance(layer, nn.Linear) or (isinstance(layer, nn.LayerNorm) and layer.elementwise_affine):
                tensors += [params["mlp", str(i), "weight"], params.get(("mlp", str(i), "bias"), None)]
        compiled = self.__dict__.get("_compiled_ensemble")
        if compiled is not None and not torch.compiler.is_compiling() and not torch._C._are_functorch_transforms_active():
            h = compiled(h, tensors)
        else:
            h = self._ensemble_layers(h, tensors)
        return h.reshape(h.shape[0], *batch, h.shape[-1])

    def _ensemble_layers(self, h: torch.Tensor, tensors: list) -> torch.Tensor:
        """The layers of :meth:`forward_ensemble` on the shared input ``h`` ``[N, in]``: ``[E, N, out]``;
        ``tensors`` the members' stacked weights and biases in layer order (a tensor-only function, what
        :meth:`compile_ensemble` compiles)."""
        members, k = None, 0
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                weight, bias = tensors[k], tensors[k + 1]
                k += 2
                if members is None:  # all members' first layers in one product: [N, E * out]
                    members, out = weight.shape[0], weight.shape[1]
                    h = torch.addmm(bias.reshape(-1), h, weight.reshape(members * out, -1).t())
                    h = h.reshape(-1, members, out).transpose(0, 1)  # [E, N, out]
                else:
                    h = torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2))
            elif isinstance(layer, nn.LayerNorm):
                h = nn.functional.layer_norm(h, layer.normalized_shape, eps=layer.eps)
                if layer.elementwise_affine:
                    weight, bias = tensors[k], tensors[k + 1]
                    k += 2
                    h = torch.addcmul(bias.unsqueeze(1), h, weight.unsqueeze(1)) if bias is not None else h * weight.unsqueeze(1)
            else:
                h = layer(h)
        return h

    def compile_ensemble(self, **compile_kwargs) -> "QValueMLP":
        """Run :meth:`forward_ensemble`'s layers through :func:`torch.compile` (``dynamic=False`` unless given)
        from now on; returns ``self``. The parameters stay the caller's (the loss's stacked ensemble), so
        optimizers and target updates are unchanged. Copies and pickles are not compiled."""
        self.__dict__["_compiled_ensemble"] = torch.compile(self._ensemble_layers, **{"dynamic": False, **compile_kwargs})
        return self

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_compiled_ensemble", None)
        return state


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
        selection_start: training steps the critic needs before it is trusted to choose. While
            :attr:`training_step` is below it the policy returns one plain sample of the actor
            (no candidates, no critic call): a young critic picks out-of-distribution actions
            (docs/recipe.md, 'Candidate selection'). 0 (default): always select.
        selection_warmup: over this many steps after ``selection_start`` the softmax temperature
            grows linearly from 0 (a uniform pick among the candidates, i.e. a plain sample) to
            ``temperature``; 0: the full temperature at once. Ignored with ``temperature=None``.

    The trainer tells the policy how far the critic has trained by setting :attr:`training_step`
    (``None``, the default, counts as fully trained); :meth:`current_temperature` and
    :meth:`selects` give the schedule at that step.

    Use :meth:`from_loss` to build it from an :class:`~torchrl_cdp.EDPLoss`; the parameters are
    shared, not copied, so the policy follows training.
    """

    def __init__(self, actor, qvalue_network, *, num_candidates: int = 50, temperature: float | None = None,
                 qvalue_params: TensorDictBase | None = None, actor_params: TensorDictBase | None = None,
                 selection_start: int = 0, selection_warmup: int = 0):
        super().__init__()
        if int(num_candidates) < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        for name, value in (("selection_start", selection_start), ("selection_warmup", selection_warmup)):
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ValueError(f"{name} must be an int >= 0 (training steps), got {value!r}")
        self.selection_start = int(selection_start)
        self.selection_warmup = int(selection_warmup)
        #: gradient steps the critic has had; set by the trainer (None: trained, select as configured)
        self.training_step: int | None = None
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

    def selects(self) -> bool:
        """Whether the critic chooses among candidates at :attr:`training_step`."""
        return self.training_step is None or self.training_step >= self.selection_start

    def current_temperature(self) -> float | None:
        """The softmax temperature at :attr:`training_step` (``None``: argmax): 0 before ``selection_start``,
        then a linear ramp over ``selection_warmup`` steps to ``temperature``."""
        if self.temperature is None:
            return None
        if self.training_step is None:
            return self.temperature
        if self.training_step < self.selection_start:
            return 0.0
        if self.selection_warmup == 0:
            return self.temperature
        return self.temperature * min(1.0, (self.training_step - self.selection_start) / self.selection_warmup)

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
        module = getattr(self.qvalue_network, "module", None)
        if self.qvalue_params is None:
            values = self.qvalue_network(td).get(self.value_key).unsqueeze(0)
        elif (isinstance(module, QValueMLP) and len(self.qvalue_network.in_keys) == 2
              and self.qvalue_network.in_keys[1] == self.action_key):
            # every member at once, without parameter swaps (equal up to float rounding)
            values = module.forward_ensemble(self.qvalue_params.get("module"),
                                             td.get(self.qvalue_network.in_keys[0]), candidates)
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
        if not self.selects():  # a young critic: the actor's own sample, under the caller's exploration type
            with params:
                tensordict.set(self.action_key, self.actor.sample(observation))
            return tensordict
        with params, set_exploration_type(ExplorationType.RANDOM):
            candidates = self.actor.sample(observation, num_samples=self.num_candidates)
        q = self.scores(tensordict, candidates)  # [*S, N]
        temperature = self.current_temperature()
        if temperature is None or mode not in (None, ExplorationType.RANDOM):
            index = q.argmax(-1)
        else:
            index = torch.distributions.Categorical(logits=temperature * q).sample()
        n_act = len(self.actor.action_shape)
        gather = index.reshape(*index.shape, 1, *([1] * n_act)).expand(*index.shape, 1, *self.actor.action_shape)
        action = candidates.gather(index.ndim, gather).squeeze(index.ndim)
        tensordict.set(self.action_key, action)
        return tensordict
