"""``DBCLoss``: diffusion behaviour cloning (Pearce et al. 2023) with the CDP contraction term."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from ..contraction.config import ContractionConfig
from ..diffusion.training_times import diffusion_options
from .common import ContractionClock, behaviour_cloning_terms

__all__ = ["DBCLoss"]


class DBCLoss(LossModule):
    """Denoising loss plus ``gamma * L_c`` (paper eq. 8) for a :class:`ContractiveDiffusionActor`.

    Args:
        actor_network: the :class:`~torchrl_cdp.ContractiveDiffusionActor` to train.

    Keyword Args:
        contraction: the contraction term, a :class:`~torchrl_cdp.contraction.ContractionConfig` or a
            mapping of its fields (``None``, the default, or ``coef = 0``: plain DBC, no Jacobian computed).
        time_distribution: training times of the denoising loss, ``"uniform"`` (default), ``"power:k"``,
            ``"logsnr"`` or ``"lognormal:m,s"`` (:mod:`torchrl_cdp.diffusion.training_times`, docs/recipe.md).
        loss_weighting: per-sample weight of the denoising loss, ``"none"`` (default) or ``"min_snr:g"``.
        check_values: check every batch for NaN / inf values (default ``True``); ``False`` skips those checks
            (each reads a value on the host, a synchronisation per step on an accelerator), for data checked
            once at load time (the D4RL and Minari loaders check every value; the Robomimic loader only the
            actions). Shapes and keys are checked either way.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``; masks in the input are honoured
            as in every TorchRL loss (:attr:`loss_mask_key`).

    An actor that reads several keys (an ``observation_encoder`` over cameras and low-dim state, see
    :class:`~torchrl_cdp.nn.ObservationEncoder`) is conditioned on ``tensordict.select(*actor.in_keys)``:
    the loss then reads the actor's ``in_keys`` (rename them on the actor) instead of
    ``tensor_keys.observation``, and :attr:`in_keys` lists them.

    Returns (``forward``): a TensorDict with ``loss_diffusion``, ``loss_contraction`` (already
    multiplied by ``contraction.coef``) and detached diagnostics ``lambda_max`` (mean of the
    penalised operator's ``lambda_max``; NaN when the coefficient is 0) and
    ``contraction_violation`` (mean unweighted penalty).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
        >>> actor = ContractiveDiffusionActor(action_dim=2, obs_dim=3)
        >>> loss_fn = DBCLoss(actor, contraction={"coef": 1.0})
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2)}, [8])
        >>> out = loss_fn(batch)
        >>> (out["loss_diffusion"] + out["loss_contraction"]).backward()
        >>> sorted(out.keys())
        ['contraction_violation', 'lambda_max', 'loss_contraction', 'loss_diffusion']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss.

        Attributes:
            action: the clean (dataset) action. Defaults to ``"action"``.
            observation: the conditioning observation. Defaults to ``"observation"``.
        """

        action: NestedKey = "action"
        observation: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: torch.nn.Module
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    out_keys = ["loss_diffusion", "loss_contraction", "lambda_max", "contraction_violation"]

    def __init__(self, actor_network, *, contraction: ContractionConfig | dict | None = None, reduction: str = "mean",
                 time_distribution: str = "uniform", loss_weighting: str = "none",
                 check_values: bool = True):
        self._in_keys = None
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self.contraction = ContractionConfig.coerce(contraction)
        self.diffusion_options = diffusion_options(time_distribution, loss_weighting, check_values)
        self.check_values = self.diffusion_options["check_values"]
        self.convert_to_functional(actor_network, "actor_network")
        # contraction.every > 1: which calls compute the term (and, amortise='reuse', its last gradient)
        self._contraction_clock = ContractionClock(self.actor_network_params)
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # no value estimator; refresh in_keys so dispatch reads the renamed keys
        self._set_in_keys()

    def _observation_keys(self) -> list:
        """What the actor is conditioned on: its ``in_keys`` if it reads several, else ``tensor_keys.observation``."""
        actor_keys = list(getattr(getattr(self, "actor_network", None), "in_keys", None) or [])
        return actor_keys if len(actor_keys) > 1 else [self.tensor_keys.observation]

    def _set_in_keys(self):
        self._in_keys = [*self._observation_keys(), self.tensor_keys.action]

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        conditioned = getattr(self.actor_network, "obs_shape", None) != (0,)
        obs_keys = self._observation_keys() if conditioned else []
        for key in (self.tensor_keys.action, *obs_keys):
            if key not in tensordict.keys(True):
                raise KeyError(f"DBCLoss expected key {key!r} in the input tensordict, found "
                               f"{sorted(map(str, tensordict.keys(True, True)))}; use loss.set_keys(...) to rename")
        action = tensordict.get(self.tensor_keys.action)
        if len(obs_keys) > 1:
            observation = tensordict.select(*obs_keys)
        else:
            observation = tensordict.get(obs_keys[0]) if obs_keys else None
        with self.actor_network_params.to_module(self.actor_network):
            loss_diff, loss_contr, lam_mean, violation = behaviour_cloning_terms(
                self.actor_network, action, observation, self.contraction, self._contraction_clock,
                **self.diffusion_options)
        num_samples = loss_diff.numel()
        loss_diff = self._reduce_loss(loss_diff, tensordict)
        if self.reduction == "sum":
            loss_contr = loss_contr * num_samples
        return TensorDict({
            "loss_diffusion": loss_diff,
            "loss_contraction": loss_contr,
            "lambda_max": lam_mean.detach(),
            "contraction_violation": violation.detach(),
        }, batch_size=[])
