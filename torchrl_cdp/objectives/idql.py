"""``IDQLLoss``: Implicit Diffusion Q-Learning (Hansen-Estruch et al. 2023) with the CDP contraction term.

IDQL is IQL with its actor replaced by a diffusion policy trained by plain behaviour cloning: the
critic (twin ``Q``, expectile ``V``) is TorchRL's :class:`~torchrl.objectives.IQLLoss` unchanged, the
actor loss is the denoising loss of the dataset action (plus, for CDP, the contraction term), and
the critic enters only at acting time, through resampling
(:class:`~torchrl_cdp.modules.idql.IDQLSelectionActor`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import IQLLoss
from torchrl.objectives.utils import ValueEstimators

from ..contraction.config import ContractionConfig
from ..diffusion.training_times import diffusion_options
from .common import ContractionClock, _check_finite, behaviour_cloning_terms

__all__ = ["IDQLLoss"]

LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
REDUCTIONS = ("mean", "sum", "none")


class IDQLLoss(IQLLoss):
    """IDQL's losses for a :class:`~torchrl_cdp.ContractiveDiffusionActor`: IQL's critic and value,
    diffusion behaviour cloning for the actor, and the CDP contraction term (paper eq. 8).

    Critic and value are :class:`~torchrl.objectives.IQLLoss`'s own :meth:`qvalue_loss` and
    :meth:`value_loss`:

    - ``loss_qvalue = sum_i dist(Q_i(s, a), r + gamma (1 - terminated) V(s'))`` (``V`` detached; the
      discount is the value estimator's, ``loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)``);
    - ``loss_value = mean(|tau - 1(u < 0)| u^2)`` with ``u = min_i Q'_i(s, a) - V(s)``, ``Q'`` the
      *target* Q ensemble and ``tau = expectile``.

    The actor (:meth:`actor_loss`) never sees the critic::

        L_actor = L_diffusion(a | s) + gamma * L_c

    with the denoising loss and the contraction term computed exactly as
    :class:`~torchrl_cdp.DBCLoss` does (:func:`~torchrl_cdp.objectives.diffusion_loss`,
    :func:`~torchrl_cdp.objectives.contraction_term`). IQL's advantage-weighted ``log_prob`` actor
    loss and its ``entropy`` output are never computed (a diffusion actor has no tractable density).

    Target parameters: ``target_qvalue_network_params`` (IQL's target critic, used by the value loss)
    and ``target_actor_network_params``, the EMA actor IDQL acts with (the selection actor samples
    from it); both move only through an updater, ``SoftUpdate(loss, tau=0.005)``. IQL keeps no target
    value network.

    Args:
        actor_network: the :class:`~torchrl_cdp.ContractiveDiffusionActor` to train; its ``in_keys``
            are the observation (several keys need its ``observation_encoder``).
        qvalue_network: a Q module reading observation keys and ``action`` and writing
            ``state_action_value`` (:func:`~torchrl_cdp.modules.make_qvalue_network`), expanded into
            ``num_qvalue_nets`` re-initialised copies as in TorchRL. It may read only keys the actor
            reads (IQLLoss's critic loss passes the actor's ``in_keys`` and the action).
        value_network: a V module writing ``state_value``
            (:func:`~torchrl_cdp.modules.idql.make_value_network`).

    Keyword Args:
        num_qvalue_nets: ensemble size (2 = twin Q).
        expectile: ``tau`` in (0, 1) of the value loss (IDQL: 0.7 locomotion, 0.9 AntMaze).
        loss_function: critic distance, ``"l2"`` (default; IDQL's MSE), ``"l1"`` or ``"smooth_l1"``.
        contraction: the contraction term, a :class:`~torchrl_cdp.contraction.ContractionConfig` or a
            mapping of its fields (``None``, the default, or ``coef = 0``: plain IDQL, no Jacobian computed).
        time_distribution: training times of the denoising loss, ``"uniform"`` (default), ``"power:k"``,
            ``"logsnr"`` or ``"lognormal:m,s"`` (:mod:`torchrl_cdp.diffusion.training_times`, docs/recipe.md).
        loss_weighting: per-sample weight of the denoising loss, ``"none"`` (default) or ``"min_snr:g"``.
        check_values: check every batch for NaN / inf values (default ``True``); ``False`` skips those checks
            (each reads a value on the host, a synchronisation per step on an accelerator), for data checked
            once at load time (the D4RL and Minari loaders check every value; the Robomimic loader only the
            actions). Shapes and keys are checked either way.
        separate_losses: parameters the critic shares with the actor are trained by the actor loss only.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``; masks (:attr:`loss_mask_key`) are
            honoured as in every TorchRL loss.
        deactivate_vmap: evaluate the Q ensemble with a Python loop instead of :func:`torch.vmap`.

    Returns (``forward``): a TensorDict with the differentiable ``loss_actor``, ``loss_qvalue`` and
    ``loss_value`` (each reaches only its own network's parameters, so their sum can be
    back-propagated at once), and detached diagnostics: ``loss_diffusion`` and ``loss_contraction``
    (the parts of ``loss_actor``), ``lambda_max`` and ``contraction_violation`` (NaN when the
    coefficient is 0), ``state_action_value`` (mean ``Q_i(s, a)`` of the dataset actions over the
    online ensemble) and ``state_value`` (mean ``V(s)``). As in IQLLoss, ``forward`` writes the
    per-sample maximum over the ensemble of ``(Q_i - y)^2`` at ``tensor_keys.priority`` of the input.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_cdp import ContractiveDiffusionActor
        >>> from torchrl_cdp.modules import make_qvalue_network
        >>> from torchrl_cdp.modules.idql import IDQLSelectionActor, make_value_network
        >>> from torchrl_cdp.objectives.idql import IDQLLoss
        >>> actor = ContractiveDiffusionActor(2, 3, num_steps=5, action_low=-1.0, action_high=1.0)
        >>> loss_fn = IDQLLoss(actor, make_qvalue_network(3, 2, hidden_dim=32), make_value_network(3, hidden_dim=32),
        ...                    expectile=0.7, contraction={"coef": 0.1})
        >>> updater = SoftUpdate(loss_fn, tau=0.005)
        >>> n = 8
        >>> batch = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
        ...              "done": torch.zeros(n, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)},
        ... }, [n])
        >>> out = loss_fn(batch)
        >>> (out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]).backward()
        >>> updater.step()
        >>> policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=16)
        >>> policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))["action"].shape
        torch.Size([4, 2])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written by the loss.

        Attributes:
            value: the value network's output. Defaults to ``"state_value"``.
            action: the dataset action, also the Q network's action input. Defaults to ``"action"``.
            priority: where the TD error is written. Defaults to ``"td_error"``.
            state_action_value: the Q network's output. Defaults to ``"state_action_value"``.
            reward / done / terminated: read under ``"next"`` by the value estimator.
            priority_weight: per-sample weights of a prioritized buffer, which torchrl >= 0.15's IQL
                critic and value losses read when present. Defaults to ``"priority_weight"``.
        """

        value: NestedKey = "state_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
        state_action_value: NestedKey = "state_action_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"  # torchrl 0.15's IQLLoss looks it up

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [
        "loss_actor", "loss_qvalue", "loss_value", "loss_diffusion", "loss_contraction", "lambda_max",
        "contraction_violation", "state_action_value", "state_value",
    ]

    actor_network: torch.nn.Module
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(self, actor_network, qvalue_network, value_network, *, num_qvalue_nets: int = 2,
                 expectile: float = 0.7, loss_function: str = "l2",
                 contraction: ContractionConfig | dict | None = None, separate_losses: bool = False,
                 reduction: str = "mean", deactivate_vmap: bool = False, time_distribution: str = "uniform",
                 loss_weighting: str = "none", check_values: bool = True):
        for attr in ("sample", "encode", "action_shape", "schedule"):
            if not hasattr(actor_network, attr):
                raise TypeError(f"actor_network must be a ContractiveDiffusionActor (missing {attr!r}), "
                                f"got {type(actor_network).__name__}; for a Gaussian actor use torchrl's IQLLoss")
        if value_network is None:
            raise TypeError("IDQLLoss needs a value_network (see torchrl_cdp.modules.idql.make_value_network)")
        if not 0.0 < float(expectile) < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {expectile}")
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {list(LOSS_FUNCTIONS)}, got {loss_function!r}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {list(REDUCTIONS)}, got {reduction!r}")
        if not (isinstance(num_qvalue_nets, int) and num_qvalue_nets >= 1):
            raise ValueError(f"num_qvalue_nets must be an int >= 1, got {num_qvalue_nets!r}")
        q_action_dim = getattr(getattr(qvalue_network, "module", qvalue_network), "action_numel", None)
        if q_action_dim is not None and q_action_dim != actor_network.action_numel:
            raise ValueError(f"qvalue_network takes actions of size {q_action_dim} but the actor's actions have "
                             f"shape {actor_network.action_shape} (size {actor_network.action_numel})")
        contraction = ContractionConfig.coerce(contraction)
        super().__init__(actor_network, qvalue_network, value_network, num_qvalue_nets=num_qvalue_nets,
                         loss_function=loss_function, expectile=float(expectile), separate_losses=separate_losses,
                         reduction=reduction, deactivate_vmap=deactivate_vmap, scalar_output_mode="exclude")
        self.contraction = contraction
        # contraction.every > 1: which calls compute the term (and, amortise='reuse', its last gradient)
        self._contraction_clock = ContractionClock(self.actor_network_params)
        self.diffusion_options = diffusion_options(time_distribution, loss_weighting, check_values)
        self.check_values = self.diffusion_options["check_values"]  # also the transition checks of the loss
        del self.temperature  # IQL's advantage-weighting temperature: IDQL's actor loss has none

    def convert_to_functional(self, module, module_name, expand_dim=None, create_target_params=False,
                              compare_against=None, **kwargs):
        # IQLLoss keeps no target actor; IDQL acts with an EMA of the diffusion actor
        if module_name == "actor_network":
            create_target_params = True
        return super().convert_to_functional(module, module_name, expand_dim, create_target_params,
                                             compare_against, **kwargs)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """IQLLoss's (TD0 by default, ``V(s')`` from the value network); returns the loss."""
        super().make_value_estimator(value_type, **hyperparams)
        return self

    # --- input checks --------------------------------------------------------------------------

    def _q_observation_keys(self) -> list:
        return [k for k in self.qvalue_network.in_keys if k != self.tensor_keys.action]

    def _check_keys(self, tensordict: TensorDictBase, keys, what: str) -> None:
        present = set(tensordict.keys(True))
        for key in keys:
            if key not in present:
                found = ", ".join(sorted(map(repr, tensordict.keys(True, True))))
                raise KeyError(f"IDQLLoss.{what} expected key {key!r} in the input tensordict, found [{found}]; "
                               "use loss.set_keys(...) (or the networks' in_keys) to rename")

    def _batch_shape(self, tensordict: TensorDictBase) -> torch.Size:
        action = tensordict.get(self.tensor_keys.action)
        shape = tuple(self.actor_network.action_shape)
        if tuple(action.shape[action.ndim - len(shape):]) != shape:
            raise ValueError(f"{self.tensor_keys.action!r} must end with the actor's action shape {shape}, "
                             f"got {tuple(action.shape)}")
        return action.shape[: action.ndim - len(shape)]

    def _check_transitions(self, tensordict: TensorDictBase) -> None:
        batch = tuple(self._batch_shape(tensordict))
        keys = self.tensor_keys
        for key in (("next", keys.reward), ("next", keys.done), ("next", keys.terminated)):
            value = tensordict.get(key)
            if tuple(value.shape) != (*batch, 1):
                raise ValueError(f"{key} must have shape {[*batch, 1]} (one value per transition), "
                                 f"got {tuple(value.shape)}")
        for key in (("next", keys.done), ("next", keys.terminated)):
            if tensordict.get(key).dtype != torch.bool:
                raise ValueError(f"{key} must be torch.bool, got {tensordict.get(key).dtype}")
        if self.check_values:
            _check_finite(str(("next", keys.reward)), tensordict.get(("next", keys.reward)))
            for key in self.value_network.in_keys:
                _check_finite(str(("next", key)), tensordict.get(("next", key)))

    # --- losses --------------------------------------------------------------------------------

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Diffusion behaviour cloning of the dataset action plus ``gamma * L_c``, as in
        :class:`~torchrl_cdp.DBCLoss`; the critic is not involved.

        Returns ``(loss_actor, metadata)`` with the detached ``loss_diffusion``, ``loss_contraction``,
        ``lambda_max`` and ``contraction_violation``.
        """
        actor = self.actor_network
        conditioned = getattr(actor, "obs_shape", None) != (0,)
        self._check_keys(tensordict, [self.tensor_keys.action, *(actor.in_keys if conditioned else [])],
                         "actor_loss")
        self._batch_shape(tensordict)
        action = tensordict.get(self.tensor_keys.action)
        with self.actor_network_params.to_module(actor):
            loss_diff, loss_contr, lam_mean, violation = behaviour_cloning_terms(
                actor, action, actor.read_observation(tensordict), self.contraction, self._contraction_clock,
                **self.diffusion_options)
        # the contraction term is one number per batch (possibly on a sub-batch): spread over the samples
        loss_actor = self._reduce_loss(loss_diff + loss_contr, tensordict=tensordict)
        with torch.no_grad():
            metadata = {
                "loss_diffusion": self._reduce_loss(loss_diff, tensordict=tensordict).detach(),
                "loss_contraction": self._reduce_loss(loss_contr.expand_as(loss_diff),
                                                      tensordict=tensordict).detach(),
                "lambda_max": lam_mean,
                "contraction_violation": violation,
            }
        return loss_actor, metadata

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """IQLLoss's critic loss (TD target from ``V(s')``), after checking the transitions.

        Returns ``(loss_qvalue, metadata)`` with ``td_error`` (``[E, *batch]``, squared, as IQLLoss) and
        the detached ``state_action_value`` (mean online ``Q_i(s, a)``).
        """
        keys = [self.tensor_keys.action, *self._q_observation_keys(),
                *[("next", k) for k in self.value_network.in_keys],
                *[("next", k) for k in (self.tensor_keys.reward, self.tensor_keys.done, self.tensor_keys.terminated)]]
        unread = [k for k in self._q_observation_keys() if k not in self.actor_network.in_keys]
        if unread:
            raise ValueError(f"qvalue_network reads {unread}, which the actor (in_keys {self.actor_network.in_keys}) "
                             "does not: IQLLoss's critic loss passes only the actor's in_keys and the action")
        self._check_keys(tensordict, keys, "qvalue_loss")
        self._check_transitions(tensordict)
        loss_qvalue, metadata = super().qvalue_loss(tensordict)
        with torch.no_grad():
            td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
            q = self._vmap_qvalue_networkN0(td_q, self.qvalue_network_params).get(self.tensor_keys.state_action_value)
        metadata["state_action_value"] = q.mean()
        return loss_qvalue, metadata

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """IQLLoss's expectile value loss on ``min_i Q'_i(s, a) - V(s)`` (target Q ensemble).

        Returns ``(loss_value, metadata)`` with the detached ``state_value`` (mean ``V(s)``).
        """
        keys = [self.tensor_keys.action, *self._q_observation_keys(), *self.value_network.in_keys]
        self._check_keys(tensordict, keys, "value_loss")
        self._batch_shape(tensordict)
        loss_value, metadata = super().value_loss(tensordict)
        with torch.no_grad(), self.value_network_params.to_module(self.value_network):
            td_v = self.value_network(tensordict.select(*self.value_network.in_keys))
        metadata["state_value"] = td_v.get(self.tensor_keys.value).mean()
        return loss_value, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`actor_loss`, :meth:`qvalue_loss` and :meth:`value_loss` on the same batch, in one TensorDict."""
        loss_actor, metadata = self.actor_loss(tensordict)
        loss_qvalue, metadata_qvalue = self.qvalue_loss(tensordict)
        loss_value, metadata_value = self.value_loss(tensordict)
        td_error = metadata_qvalue.pop("td_error")
        tensordict.set(self.tensor_keys.priority, td_error.detach().max(0).values)
        return TensorDict({"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_value": loss_value,
                           **metadata, **metadata_qvalue, **metadata_value}, batch_size=[])
