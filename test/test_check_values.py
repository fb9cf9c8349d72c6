"""``check_values=False`` on the losses: the per-batch NaN / inf checks (a host read per step, a synchronisation
on an accelerator) are skipped, the shape / key / dtype checks stay, and the default still checks."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp import DBCLoss, EDPLoss, make_qvalue_network
from torchrl_cdp.modules import make_value_network
from torchrl_cdp.objectives import IDQLLoss, common

from _bad_input import ACT, NAN, _actor, _dbc_batch, _edp_batch


def _loss(kind, **kwargs):
    if kind == "dbc":
        return DBCLoss(_actor(), **kwargs), _dbc_batch
    q = make_qvalue_network(3, ACT, hidden_dim=8)
    if kind == "edp":
        loss = EDPLoss(_actor(), q, **kwargs)
    else:
        loss = IDQLLoss(_actor(), q, make_value_network(3, hidden_dim=8), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss, _edp_batch


@pytest.mark.parametrize("kind", ["dbc", "edp", "idql"])
def test_check_values_off_skips_the_value_checks_only(monkeypatch, kind):
    calls = []
    original = common._check_finite
    monkeypatch.setattr(common, "_check_finite", lambda *a: calls.append(a[0]) or original(*a))
    for module in ("edp", "idql"):
        monkeypatch.setattr(f"torchrl_cdp.objectives.{module}._check_finite", common._check_finite)

    loss, batch = _loss(kind)
    assert loss.check_values
    loss(batch())
    assert "action" in calls  # the default checks every batch
    with pytest.raises(ValueError, match="action holds non-finite values"):
        loss(batch(action=torch.full((8, ACT), NAN)))

    calls.clear()
    loss, batch = _loss(kind, check_values=False)
    out = loss(batch())
    assert calls == [] and torch.isfinite(out.get(next(k for k in out.keys() if k.startswith("loss_"))))
    out = loss(batch(action=torch.full((8, ACT), NAN)))  # not checked: the NaN reaches the loss
    assert torch.isnan(out["loss_diffusion"] if "loss_diffusion" in out.keys() else out["loss_actor"])
    with pytest.raises(ValueError, match=r"action'? must end with (the actor's action )?shape \(2,\)"):
        loss(batch(action=torch.randn(8, 3)))  # shapes are checked either way
