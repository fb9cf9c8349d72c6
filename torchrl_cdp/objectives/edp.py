"""``EDPLoss``: Efficient Diffusion Policy (Kang et al. 2023) and Diffusion-QL with the CDP contraction term.

The TD3-style actor-critic of CleanDiffuser's EDP pipelines (docs/method.md, 'Baseline settings'): twin Q networks
trained on ``r + gamma * min_i Q_i'(s', a')`` with ``a'`` drawn by the target actor, and an actor
trained on ``L_diffusion + eta * q + L_c``, with the Q-term on a one-step approximation of the
clean action (EDP) or on a full sampling chain (Diffusion-QL).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    ValueEstimators,
    _cache_values,
    _vmap_func,
    dispatch_value_estimator,
    distance_loss,
)
from torchrl.objectives.value import ValueEstimatorBase

from ..contraction.config import ContractionConfig
from ..diffusion.training_times import diffusion_options
from .common import ContractionClock, _check_finite, contraction_loss, diffusion_loss

__all__ = ["EDPLoss"]

LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
REDUCTIONS = ("mean", "sum", "none")


def _clip(action: torch.Tensor, low: torch.Tensor | None, high: torch.Tensor | None) -> torch.Tensor:
    if low is None and high is None:
        return action
    return action.clamp(min=low, max=high)


def edp_q_term(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Per-sample ``-Q1(s, a0) / mean|Q2(s, a0)|.detach()``; its mean is EDP's Q-loss (docs/method.md, 'Baseline settings')."""
    return -q1 / q2.abs().mean().detach()


class EDPLoss(LossModule):
    """EDP / Diffusion-QL actor-critic loss for a :class:`~torchrl_cdp.ContractiveDiffusionActor`, with the
    CDP contraction term (paper eq. 8) added to the actor objective.

    Actor (:meth:`actor_loss`), per sample, Q networks frozen::

        L_actor = L_diffusion + eta * (-Q1(s, a0) / mean|Q2(s, a0)|.detach()) + gamma * L_c

    With ``action_approximation=True`` (EDP), ``a0 = clip(actor.denoise(a_t, t, s))`` with ``a_t`` a
    freshly noised dataset action (one network call, no chain), and ``L_c`` is taken on those same
    ``(a, noise, t)`` with ``t`` in the late ``contraction.time_fraction`` of diffusion time (the
    authors penalise ``t < 10%`` on these q-branch inputs: pass ``time_fraction=0.1``). With ``False`` (Diffusion-QL), ``a0`` comes
    from the actor's full sampling chain under ``ExplorationType.RANDOM``, with the gradient through
    every solver step, and ``L_c`` is taken on the diffusion-loss inputs.

    Critic (:meth:`qvalue_loss`): ``sum_i dist(Q_i(s, a), y)`` with ``y`` the value estimator's target
    (TD0: ``r + gamma (1 - terminated) V'``) and ``V' = min_i Q_i'(s', a')``, ``a'`` from the *target*
    actor (the EMA actor of EDP; DPM-Solver++ under ``ExplorationType.RANDOM``). With
    ``max_q_backup=True`` (AntMaze) ``num_target_actions`` ``a'`` are drawn per next state and
    ``V' = min_i max_n Q_i'(s', a'_n)`` (maximum per network, then the ensemble minimum, as
    Diffusion-QL and CleanDiffuser do); without it several ``a'`` are averaged. The Q networks are
    one vmapped ensemble (``deactivate_vmap=True`` replaces vmap by a loop). Target parameters of both
    networks move only through an updater: ``SoftUpdate(loss, tau=0.005)`` is EDP's EMA rate 0.995.

    Args:
        actor_network: the :class:`~torchrl_cdp.ContractiveDiffusionActor` to train.
        qvalue_network: a Q module reading the observation and ``action`` and writing
            ``state_action_value`` (see :func:`~torchrl_cdp.modules.make_qvalue_network`); it is
            expanded into ``num_qvalue_nets`` independently re-initialised copies, as in TorchRL.

    Keyword Args:
        num_qvalue_nets: ensemble size (2 = twin Q). With 1, ``Q2`` in the actor term is ``Q1``.
        eta: weight of the Q-term (docs/method.md, 'Baseline settings': MuJoCo 1, AntMaze 2-4.5, Kitchen 0.005).
        action_approximation: ``True`` for EDP's one-step ``a0``, ``False`` for Diffusion-QL's chain.
        contraction: the contraction term, a :class:`~torchrl_cdp.contraction.ContractionConfig` or a
            mapping of its fields (``None``, the default, or ``coef = 0``: plain EDP, no Jacobian computed).
            The authors' offline-RL setting penalises the late 10% of diffusion time
            (``time_fraction=0.1``; the examples' offline presets set it).
        time_distribution: training times of the denoising loss, ``"uniform"`` (default), ``"power:k"``,
            ``"logsnr"`` or ``"lognormal:m,s"`` (:mod:`torchrl_cdp.diffusion.training_times`, docs/recipe.md).
        loss_weighting: per-sample weight of the denoising loss, ``"none"`` (default) or ``"min_snr:g"``.
        check_values: check every batch for NaN / inf values (default ``True``); ``False`` skips those checks
            (each reads a value on the host, a synchronisation per step on an accelerator), for data checked
            once at load time (the D4RL and Minari loaders check every value; the Robomimic loader only the
            actions). Shapes and keys are checked either way.
        max_q_backup: take the maximum over ``num_target_actions`` next actions (AntMaze).
        num_target_actions: ``a'`` drawn per next state; default 10 with ``max_q_backup``, else 1.
        loss_function: critic distance, ``"l2"`` (default, EDP's MSE), ``"l1"`` or ``"smooth_l1"``.
        priority_key: where :meth:`qvalue_loss` writes ``td_error`` (deprecated alias of
            ``set_keys(priority=...)``).
        separate_losses: parameters the Q network shares with the actor are trained by the actor
            loss only.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``; masks (:attr:`loss_mask_key`) and
            prioritized-replay weights (``priority_weight``) are honoured as in every TorchRL loss.
        deactivate_vmap: evaluate the Q ensemble with a Python loop instead of :func:`torch.vmap`.
        use_prioritized_weights: ``"auto"`` (default), ``True`` or ``False``, as in TorchRL.

    The discount is the value estimator's: ``loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)``
    (default TD0, gamma 0.99). TD1 and TD(lambda) are accepted as in TD3+BC; they read the last batch
    dimension as time, so feed them ``[B, T]`` slices of consecutive transitions.

    Returns (``forward``): a TensorDict with the differentiable ``loss_actor`` (the whole actor objective
    above) and ``loss_qvalue``, and detached diagnostics: ``loss_diffusion`` and ``loss_contraction``
    (the reduced parts of ``loss_actor``, for logging; they carry no gradient, so summing every
    ``loss_*`` entry gives the same gradient as ``loss_actor + loss_qvalue``), ``q_term`` (mean of
    ``-Q1/mean|Q2|``, before ``eta``), ``q_mean`` (mean ``Q1(s, a0)``), ``state_action_value`` (mean
    predicted Q of the dataset actions), ``target_value`` (mean TD target), ``lambda_max`` and
    ``contraction_violation`` (NaN when the coefficient is 0). :meth:`qvalue_loss` also writes the
    per-sample ``|Q_i - y|`` maximum over the ensemble at ``tensor_keys.priority`` of the input, for
    prioritized replay buffers.

    Random draws, in order: ``actor_loss`` (diffusion ``t`` and noise, then the q-branch ``t`` and noise
    or the chain's latents), then ``qvalue_loss`` (the target actor's latents).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_cdp import ContractiveDiffusionActor
        >>> from torchrl_cdp.modules import make_qvalue_network
        >>> from torchrl_cdp.objectives import EDPLoss
        >>> actor = ContractiveDiffusionActor(2, 3, num_steps=3, action_low=-1.0, action_high=1.0)
        >>> loss_fn = EDPLoss(actor, make_qvalue_network(3, 2, hidden_dim=32),
        ...                   contraction={"coef": 0.1, "time_fraction": 0.1})
        >>> updater = SoftUpdate(loss_fn, tau=0.005)
        >>> n = 8
        >>> batch = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
        ...              "done": torch.zeros(n, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)},
        ... }, [n])
        >>> out = loss_fn(batch)
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()
        >>> updater.step()
        >>> batch["td_error"].shape
        torch.Size([8])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written by the loss.

        Attributes:
            action: the dataset action, also the Q network's action input. Defaults to ``"action"``.
            observation: the actor's conditioning observation (and ``("next", observation)`` the
                target actor's). Defaults to ``"observation"``.
            state_action_value: the Q network's output. Defaults to ``"state_action_value"``.
            priority: where the TD error is written. Defaults to ``"td_error"``.
            reward / done / terminated: read under ``"next"`` by the value estimator.
            priority_weight: prioritized-replay importance weights. Defaults to ``"priority_weight"``.
        """

        action: NestedKey = "action"
        observation: NestedKey = "observation"
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = [
        "loss_actor", "loss_qvalue", "loss_diffusion", "loss_contraction", "q_term", "q_mean",
        "lambda_max", "contraction_violation", "state_action_value", "target_value",
    ]

    actor_network: torch.nn.Module
    qvalue_network: torch.nn.Module
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(self, actor_network, qvalue_network, *, num_qvalue_nets: int = 2, eta: float = 1.0,
                 action_approximation: bool = True, contraction: ContractionConfig | dict | None = None,
                 max_q_backup: bool = False, num_target_actions: int | None = None,
                 loss_function: str = "l2", priority_key: str | None = None, separate_losses: bool = False,
                 reduction: str = "mean", deactivate_vmap: bool = False,
                 use_prioritized_weights: str | bool = "auto", time_distribution: str = "uniform",
                 loss_weighting: str = "none", check_values: bool = True):
        self._in_keys = None
        super().__init__()
        for attr in ("sample", "x0_from_condition", "action_shape", "schedule"):
            if not hasattr(actor_network, attr):
                raise TypeError(f"actor_network must be a ContractiveDiffusionActor (missing {attr!r}), "
                                f"got {type(actor_network).__name__}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {list(LOSS_FUNCTIONS)}, got {loss_function!r}")
        if int(num_qvalue_nets) < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        if not (eta >= 0 and eta != float("inf")):
            raise ValueError(f"eta must be a finite number >= 0, got {eta}")
        if num_target_actions is None:
            num_target_actions = 10 if max_q_backup else 1
        if int(num_target_actions) < 1:
            raise ValueError(f"num_target_actions must be >= 1, got {num_target_actions}")
        q_action_dim = getattr(getattr(qvalue_network, "module", qvalue_network), "action_numel", None)
        if q_action_dim is not None and q_action_dim != actor_network.action_numel:
            raise ValueError(f"qvalue_network takes actions of size {q_action_dim} but the actor's actions have "
                             f"shape {actor_network.action_shape} (size {actor_network.action_numel})")
        self.contraction = ContractionConfig.coerce(contraction)
        self.diffusion_options = diffusion_options(time_distribution, loss_weighting, check_values)
        self.check_values = self.diffusion_options["check_values"]  # also the transition checks of the loss
        self._set_deprecated_ctor_keys(priority=priority_key)
        self.use_prioritized_weights = use_prioritized_weights
        self.deactivate_vmap = deactivate_vmap
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        # contraction.every > 1: which calls compute the term (and, amortise='reuse', its last gradient)
        self._contraction_clock = ContractionClock(self.actor_network_params)
        # with separate_losses, parameters shared with the actor enter the critic as detached copies
        policy_params = list(actor_network.parameters()) if separate_losses else None
        self.convert_to_functional(qvalue_network, "qvalue_network", expand_dim=int(num_qvalue_nets),
                                   create_target_params=True, compare_against=policy_params)
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.eta = float(eta)
        self.action_approximation = bool(action_approximation)
        self.max_q_backup = bool(max_q_backup)
        self.num_target_actions = int(num_target_actions)
        self.loss_function = loss_function
        self.reduction = reduction
        self._make_vmap()

    # --- TorchRL plumbing ----------------------------------------------------------------------

    def _make_vmap(self):
        self._vmap_qvalue_network00 = _vmap_func(self.qvalue_network, randomness=self.vmap_randomness,
                                                 pseudo_vmap=self.deactivate_vmap)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(value=self.tensor_keys.state_action_value, reward=self.tensor_keys.reward,
                                           done=self.tensor_keys.done, terminated=self.tensor_keys.terminated)
        self._set_in_keys()

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
                isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)):
            return LossModule.make_value_estimator(self, value_type, **hyperparams)
        # no value network: the next-state value is written into the input by qvalue_loss
        dispatch_value_estimator(
            self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={"value": self.tensor_keys.state_action_value, "reward": self.tensor_keys.reward,
                         "done": self.tensor_keys.done, "terminated": self.tensor_keys.terminated},
            value_network=None, **hyperparams,
        )
        return self

    def _q_observation_keys(self) -> list:
        return [k for k in self.qvalue_network.in_keys if k != self.tensor_keys.action]

    def _actor_keys(self) -> list:
        return _unique([self.tensor_keys.observation, self.tensor_keys.action, *self._q_observation_keys()])

    def _qvalue_keys(self) -> list:
        keys = self._q_observation_keys()
        return _unique([
            self.tensor_keys.action, *keys, ("next", self.tensor_keys.observation),
            *[("next", k) for k in keys],
            ("next", self.tensor_keys.reward), ("next", self.tensor_keys.done), ("next", self.tensor_keys.terminated),
        ])

    def _set_in_keys(self):
        self._in_keys = _unique([*self._actor_keys(), *self._qvalue_keys()])

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    @_cache_values
    def _cached_detach_qvalue_network_params(self):
        return self.qvalue_network_params.detach()

    # --- pieces --------------------------------------------------------------------------------

    def _check_input(self, tensordict: TensorDictBase, keys) -> None:
        if self.tensor_keys.action not in self.qvalue_network.in_keys:
            raise KeyError(f"the qvalue_network reads {self.qvalue_network.in_keys}, which lacks the action key "
                           f"{self.tensor_keys.action!r}; build it with that key or rename with set_keys(action=...)")
        if self.tensor_keys.state_action_value not in self.qvalue_network.out_keys:
            raise KeyError(f"the qvalue_network writes {self.qvalue_network.out_keys}, not "
                           f"{self.tensor_keys.state_action_value!r}; use set_keys(state_action_value=...)")
        present = set(tensordict.keys(True))
        for key in keys:
            if key not in present:
                found = ", ".join(sorted(map(repr, tensordict.keys(True, True))))
                raise KeyError(f"EDPLoss expected key {key!r} in the input tensordict, found [{found}]; "
                               f"use loss.set_keys(...) to rename")
        action = tensordict.get(self.tensor_keys.action)
        shape = tuple(self.actor_network.action_shape)
        if tuple(action.shape[action.ndim - len(shape):]) != shape:
            raise ValueError(f"action must end with the actor's action shape {shape}, got {tuple(action.shape)}")

    def _check_transitions(self, tensordict: TensorDictBase) -> None:
        """ValueError naming a reward / done entry of the wrong shape or dtype, or a non-finite one."""
        action = tensordict.get(self.tensor_keys.action)
        batch = tuple(action.shape[: action.ndim - len(self.actor_network.action_shape)])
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
            for key in (("next", keys.reward), ("next", keys.observation)):
                _check_finite(str(key), tensordict.get(key))

    def _q_values(self, tensordict: TensorDictBase, action: torch.Tensor, params) -> torch.Tensor:
        """``[E, *batch]`` values of every ensemble member at the observations of ``tensordict`` and ``action``."""
        n = len(self.actor_network.action_shape)
        batch = action.shape[: action.ndim - n]
        ensemble_forward = self._ensemble_forward()
        if ensemble_forward is not None:  # QValueMLP: all members at once, no vmap nor parameter swaps
            obs_key = self._q_observation_keys()[0]
            obs = tensordict.get(obs_key)
            for _ in range(len(batch) - (obs.ndim - 1)):  # candidate actions: one observation for all
                obs = obs.unsqueeze(-2)
            out = ensemble_forward(params.get("module"), obs, action)
            return out.squeeze(-1) if out.shape[-1:] == (1,) and out.ndim > len(batch) + 1 else out
        td = tensordict.select(*self._q_observation_keys(), strict=False)
        if td.batch_size != batch:  # candidate actions: repeat the observations along the extra dims
            extra = len(batch) - td.batch_dims
            for _ in range(extra):
                td = td.unsqueeze(-1)
            td = td.expand(batch)
        td.set(self.tensor_keys.action, action)
        td = td.expand(self.num_qvalue_nets, *td.batch_size)
        out = self._vmap_qvalue_network00(td, params).get(self.tensor_keys.state_action_value)
        return out.squeeze(-1) if out.shape[-1:] == (1,) and out.ndim > len(batch) + 1 else out

    def _ensemble_forward(self):
        """:meth:`QValueMLP.forward_ensemble <torchrl_cdp.modules.QValueMLP.forward_ensemble>` when the Q
        network is a :func:`~torchrl_cdp.modules.make_qvalue_network` critic reading ``[observation,
        action]`` (equal to the vmapped call up to float rounding, and cheaper: no vmap, no parameter
        swaps); ``None`` otherwise, and with ``deactivate_vmap=True``. Looked up by the method (critics
        arrive as arguments: ``objectives`` does not import ``modules``)."""
        net = self.qvalue_network
        module = getattr(net, "module", None)
        if (self.deactivate_vmap or not callable(getattr(module, "forward_ensemble", None)) or len(net.in_keys) != 2
                or net.in_keys[1] != self.tensor_keys.action or len(net.out_keys) != 1):
            return None
        return module.forward_ensemble

    def _batched(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` with the batch size of its dataset actions (keyword calls arrive unbatched)."""
        action = tensordict.get(self.tensor_keys.action)
        batch = action.shape[: action.ndim - len(self.actor_network.action_shape)]
        if tensordict.batch_size == batch:
            return tensordict
        out = tensordict.clone(False)
        out.batch_size = batch
        return out

    # --- losses --------------------------------------------------------------------------------

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The actor objective ``L_diffusion + eta * q + gamma * L_c`` (Q networks frozen).

        Returns ``(loss_actor, metadata)`` with the detached ``loss_diffusion``, ``loss_contraction``,
        ``q_term``, ``q_mean``, ``lambda_max`` and ``contraction_violation``.
        """
        self._check_input(tensordict, self._actor_keys())
        tensordict = self._batched(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        action = tensordict.get(self.tensor_keys.action)
        observation = tensordict.get(self.tensor_keys.observation)
        with self.actor_network_params.to_module(self.actor_network):
            actor = self.actor_network
            loss_diff, flat, noise, t, cond = diffusion_loss(actor, action, observation, **self.diffusion_options)
            if self.action_approximation:
                # EDP: a freshly noised dataset action mapped back to a0 by one network call
                sched = actor.schedule
                t_q = sched.t_eps + (sched.t_max - sched.t_eps) * torch.rand_like(t)
                noise_q = torch.randn_like(flat)
                noisy, _ = actor.add_noise(flat, t_q, noise_q)
                a0 = _clip(actor.x0_from_condition(noisy, t_q, cond), actor.action_low, actor.action_high)
                contraction_inputs = (flat, noise_q, t_q)
            else:
                # Diffusion-QL: the whole solver chain, differentiated through every step
                with set_exploration_type(ExplorationType.RANDOM):
                    a0 = actor.sample(observation)
                contraction_inputs = (flat, noise, t)
            loss_contr, lam_mean, violation = contraction_loss(actor, self.contraction, *contraction_inputs, cond,
                                                                self._contraction_clock)
        a0 = a0.reshape(*loss_diff.shape, *actor.action_shape)
        q = self._q_values(tensordict, a0, self._cached_detach_qvalue_network_params)
        q1, q2 = q[0], q[min(1, self.num_qvalue_nets - 1)]
        q_term = edp_q_term(q1, q2).reshape(loss_diff.shape)
        per_sample = loss_diff + self.eta * q_term + loss_contr
        loss_actor = self._reduce_loss(per_sample, tensordict, weights=weights)
        with torch.no_grad():
            metadata = {
                "loss_diffusion": self._reduce_loss(loss_diff, tensordict, weights=weights).detach(),
                "loss_contraction": self._reduce_loss(loss_contr.expand_as(loss_diff), tensordict,
                                                      weights=weights).detach(),
                "q_term": q_term.mean().detach(),
                "q_mean": q1.mean().detach(),
                "lambda_max": lam_mean,
                "contraction_violation": violation,
            }
        return loss_actor, metadata

    def _next_state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``min_i Q_i'(s', a')`` with ``a'`` from the target actor (max over ``a'`` per network with max-Q backup)."""
        next_td = tensordict.get("next")
        with self.target_actor_network_params.to_module(self.actor_network), \
                set_exploration_type(ExplorationType.RANDOM):
            next_action = self.actor_network.sample(next_td.get(self.tensor_keys.observation),
                                                    num_samples=self.num_target_actions)
        q_next = self._q_values(next_td, next_action, self.target_qvalue_network_params)  # [E, *batch, N]
        q_next = q_next.max(-1).values if self.max_q_backup else q_next.mean(-1)
        return q_next.min(0).values

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The critic loss ``sum_i dist(Q_i(s, a), y)``, ``y`` the value estimator's target; writes the TD
        error at ``tensor_keys.priority`` of ``tensordict``.

        Returns ``(loss_qvalue, metadata)`` with the per-sample ``td_error`` and the detached means
        ``state_action_value`` and ``target_value``.
        """
        self._check_input(tensordict, self._qvalue_keys())
        self._check_transitions(tensordict)
        source = tensordict
        tensordict = self._batched(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        td = tensordict.clone(False)
        with torch.no_grad():
            next_value = self._next_state_value(td)
            td.set(("next", self.tensor_keys.state_action_value), next_value.unsqueeze(-1))
            target_value = self.value_estimator.value_estimate(td).squeeze(-1)
        action = td.get(self.tensor_keys.action)
        current = self._q_values(td, action, self.qvalue_network_params)  # [E, *batch]
        target_value = target_value.reshape(current.shape[1:])
        loss_q = distance_loss(current, target_value.expand_as(current), loss_function=self.loss_function).sum(0)
        td_error = (current.detach() - target_value).abs().max(0).values
        if source.batch_size == td_error.shape:
            source.set(self.tensor_keys.priority, td_error)
        loss_q = self._reduce_loss(loss_q, tensordict, weights=weights)
        metadata = {
            "td_error": td_error,
            "state_action_value": current.detach().mean(),
            "target_value": target_value.mean(),
        }
        return loss_q, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`actor_loss` then :meth:`qvalue_loss` on the same batch, in one TensorDict."""
        loss_actor, metadata_actor = self.actor_loss(tensordict)
        loss_qvalue, metadata_qvalue = self.qvalue_loss(tensordict)
        metadata_qvalue.pop("td_error")
        return TensorDict({"loss_actor": loss_actor, "loss_qvalue": loss_qvalue,
                           **metadata_actor, **metadata_qvalue}, batch_size=[])


def _unique(keys: list) -> list:
    out = []
    for key in keys:
        if key not in out:
            out.append(key)
    return out
