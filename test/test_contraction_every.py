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


# --- amortise="reuse": the penalty's gradient computed once in k calls, added on each of them -----------------

def _grads(loss_fn, out_key="loss_contraction", td=None):
    loss_fn.zero_grad()
    out = loss_fn(_batch() if td is None else td)
    out[out_key].backward()
    return out, [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in loss_fn.parameters()]


def test_bad_amortise_is_named():
    with pytest.raises(ValueError, match=r"unknown contraction amortise 'lazy'; expected one of \['weight', 'reuse'\]"):
        ContractionConfig.from_dict({"amortise": "lazy", "every": 2})


def test_reuse_due_call_is_the_eager_term_and_skipped_calls_add_its_gradient_again(monkeypatch):
    calls = _counting(monkeypatch)
    reuse = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, every=3, amortise="reuse"))
    eager = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5))
    torch.manual_seed(0)
    out0, g0 = _grads(reuse)
    torch.manual_seed(0)
    ref, g_ref = _grads(eager)
    n = len(calls)  # the two losses' due calls
    # the due call: weight coef (not k * coef), the same value and gradient as the term on every call
    torch.testing.assert_close(out0["loss_contraction"], ref["loss_contraction"])
    for a, b in zip(g0, g_ref):
        torch.testing.assert_close(a, b)
    assert any(g.abs().sum() > 0 for g in g0)
    # move the parameters: a skipped call still returns the cached gradient and value, not a fresh one
    with torch.no_grad():
        for p in reuse.parameters():
            p.add_(0.05 * torch.randn_like(p))
    for _ in range(2):
        torch.manual_seed(7)
        out, g = _grads(reuse)
        torch.testing.assert_close(out["loss_contraction"], out0["loss_contraction"])
        torch.testing.assert_close(out["lambda_max"], out0["lambda_max"])
        for a, b in zip(g, g0):
            torch.testing.assert_close(a, b)
    assert len(calls) == n == 2
    torch.manual_seed(7)
    out3, g3 = _grads(reuse)  # call 3 is due again: a fresh gradient at the moved parameters
    assert len(calls) == 3
    assert any(not torch.allclose(a, b) for a, b in zip(g3, g0))


def test_reuse_total_gradient_is_diffusion_plus_cached_term():
    reuse = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, every=2, amortise="reuse"))
    plain = DBCLoss(_actor(), contraction=None)
    torch.manual_seed(0)
    _, g_term = _grads(reuse)  # due call; its contraction gradient is what the next call reuses
    torch.manual_seed(1)
    reuse.zero_grad()
    out = reuse(_batch())
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    total = [p.grad.clone() for p in reuse.parameters()]
    torch.manual_seed(1)
    _, g_diff = _grads(plain, "loss_diffusion")
    for t, a, b in zip(total, g_diff, g_term):
        torch.testing.assert_close(t, a + b)


def test_reuse_without_grad_computes_the_term_and_keeps_the_cache(monkeypatch):
    calls = _counting(monkeypatch)
    reuse = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, every=4, amortise="reuse"))
    torch.manual_seed(0)
    _grads(reuse)
    cached = [None if g is None else g.clone() for g in reuse._contraction_clock.grads]
    with torch.no_grad():
        out = reuse(_batch())
    assert len(calls) == 2 and not out["loss_contraction"].requires_grad
    assert all((a is None and b is None) or torch.equal(a, b) for a, b in zip(cached, reuse._contraction_clock.grads))


def test_reuse_needs_the_parameters():
    clock, cfg = ContractionClock(), ContractionConfig(coef=1.0, every=2, amortise="reuse")
    flat = torch.randn(4, 2)
    with pytest.raises(ValueError, match="amortise='reuse' needs the actor's parameters"):
        common.contraction_loss(_actor(), cfg, flat, torch.randn(4, 2), torch.rand(4) * 0.9 + 0.05,
                                torch.randn(4, 3), clock)


def _offline(make, contraction):
    torch.manual_seed(0)
    q = make_qvalue_network(3, 2, hidden_dim=8)
    actor = _actor()
    if make == "edp":
        loss = EDPLoss(actor, q, contraction=contraction)
    else:
        loss = IDQLLoss(actor, q, make_value_network(3, hidden_dim=8), contraction=contraction)
    return loss.make_value_estimator(gamma=0.99) or loss


@pytest.mark.parametrize("make", ["edp", "idql"])
def test_offline_losses_reuse_the_gradient(monkeypatch, make):
    calls = _counting(monkeypatch)
    reuse = _offline(make, ContractionConfig(coef=0.1, every=2, amortise="reuse"))
    plain = _offline(make, None)
    td = _batch()
    torch.manual_seed(0)
    reuse.actor_loss(td.clone())  # the due call: computes and caches the penalty's gradient
    cached = reuse._contraction_clock.grads
    assert len(calls) == 1 and any(g is not None and g.abs().sum() > 0 for g in cached)
    grads = []
    for loss in (reuse, plain):  # the skipped call against no term, same parameters and random draws
        torch.manual_seed(1)
        params = loss._contraction_clock.leaves()  # the actor parameters that take a gradient
        grads.append(torch.autograd.grad(loss.actor_loss(td.clone())[0], params, allow_unused=True,
                                         materialize_grads=True))
    assert len(calls) == 1
    for r, p, c in zip(*grads, cached):
        torch.testing.assert_close(r - p, torch.zeros_like(r) if c is None else c)


def test_reuse_with_a_frozen_actor_adds_nothing():
    loss = DBCLoss(_actor(), contraction=ContractionConfig(coef=0.5, every=2, amortise="reuse"))
    for p in loss.parameters():
        p.requires_grad_(False)
    outs = [loss(_batch()) for _ in range(3)]
    assert all(not o["loss_contraction"].requires_grad for o in outs)
    torch.testing.assert_close(outs[1]["loss_contraction"], outs[0]["loss_contraction"])  # the cached value
