"""ContractionConfig.every: the amortised (lazy) contraction term, computed on one training call in k, weighted k."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

import torchrl_cdp.objectives.common as common
from torchrl_cdp import ContractionConfig, ContractiveDiffusionActor, DBCLoss, EDPLoss, IDQLLoss, make_qvalue_network
from torchrl_cdp.modules.idql import make_value_network
from torchrl_cdp.objectives.common import ContractionClock


def _actor(seed=0):
    torch.manual_seed(seed)
    return ContractiveDiffusionActor(2, 3, num_steps=3, denoiser_kwargs={"hidden_dim": 16})


def _batch(n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    return TensorDict({"observation": obs, "action": torch.tanh(obs[:, :2]),
                       "next": {"observation": torch.randn(n, 3, generator=g), "reward": torch.randn(n, 1, generator=g),
                                "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def _counting(monkeypatch):
    calls = []
    real = common.contraction_term

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(common, "contraction_term", spy)
    return calls


def test_clock_schedule_and_no_grad_calls_do_not_advance_it():
    clock, cfg = ContractionClock(), ContractionConfig(coef=1.0, every=4)
    assert [clock.due(cfg) for _ in range(8)] == [True, False, False, False] * 2
    with torch.no_grad():
        assert all(clock.due(cfg) for _ in range(3))
    assert clock.calls == 8
    assert all(ContractionClock().due(ContractionConfig(coef=1.0)) for _ in range(3))  # every=1: always


@pytest.mark.parametrize("bad, match", [({"every": 0}, "contraction every must be >= 1, got 0"),
                                        ({"every": 2.5}, "contraction every must be an integer, got 2.5")])
def test_bad_every_is_named(bad, match):
    with pytest.raises(ValueError, match=match):
        ContractionConfig.from_dict(bad)


def test_dbc_every_3_computes_one_call_in_three_weighted_three(monkeypatch):
    calls = _counting(monkeypatch)
    td = _batch()
    lazy = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, type="frobenius_x0", every=3))
    eager = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, type="frobenius_x0"))
    outs = []
    for i in range(6):
        torch.manual_seed(i)
        outs.append(lazy(td))
    assert len(calls) == 2  # calls 0 and 3
    torch.manual_seed(0)
    ref = eager(td)
    torch.testing.assert_close(outs[0]["loss_contraction"], 3 * ref["loss_contraction"])
    for i in (1, 2, 4, 5):
        assert outs[i]["loss_contraction"].item() == 0.0
        # a skipped call logs the last computed statistics, not NaN
        torch.testing.assert_close(outs[i]["lambda_max"], outs[0 if i < 3 else 3]["lambda_max"])
    # a skipped call's term is a constant: the actor's gradient comes from the diffusion loss alone
    assert outs[0]["loss_contraction"].requires_grad and not outs[1]["loss_contraction"].requires_grad


def test_evaluation_without_grad_always_computes_the_term_at_weight_coef(monkeypatch):
    calls = _counting(monkeypatch)
    td = _batch()
    lazy = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, every=5))
    eager = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5))
    with torch.no_grad():
        torch.manual_seed(0)
        a = lazy(td)["loss_contraction"]
        torch.manual_seed(0)
        b = lazy(td)["loss_contraction"]
        torch.manual_seed(0)
        ref = eager(td)["loss_contraction"]
    assert len(calls) == 3 and lazy._contraction_clock.calls == 0
    torch.testing.assert_close(a, ref)
    torch.testing.assert_close(b, ref)


def test_first_skipped_call_before_any_term_logs_nan():
    clock, cfg = ContractionClock(), ContractionConfig(coef=1.0, every=2)
    clock.due(cfg)  # call 0 was spent elsewhere (e.g. a resumed clock)
    flat = torch.zeros(4, 2)
    loss, lam, viol = common.contraction_loss(_actor(), cfg, flat, flat, torch.rand(4), torch.zeros(4, 3), clock)
    assert loss.item() == 0.0 and math.isnan(lam.item()) and math.isnan(viol.item())


@pytest.mark.parametrize("make", ["edp", "idql"])
def test_offline_losses_amortise_too(monkeypatch, make):
    calls = _counting(monkeypatch)
    cfg = ContractionConfig(coef=0.1, every=2)
    q = make_qvalue_network(3, 2, hidden_dim=8)
    if make == "edp":
        loss = EDPLoss(_actor(), q, contraction=cfg)
    else:
        loss = IDQLLoss(_actor(), q, make_value_network(3, hidden_dim=8), contraction=cfg)
    loss.make_value_estimator(gamma=0.99)
    td = _batch()
    outs = [loss(td.clone()) for _ in range(4)]
    assert len(calls) == 2
    contr = [o["loss_contraction"].item() for o in outs]
    assert contr[1] == 0.0 and contr[3] == 0.0 and contr[0] != 0.0 and contr[2] != 0.0
