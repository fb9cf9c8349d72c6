"""The faster code paths of issue 14 give the results of the paths they replace (up to float rounding):
Mish's one-exp kernels and their derivatives, the foreach SoftUpdate, the Q ensemble without vmap,
and the time grid checked once per grid tensor."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate as TorchRLSoftUpdate

from torchrl_cdp import ContractiveDiffusionActor, QSelectionActor
from torchrl_cdp.diffusion import make_schedule, sample_dpmsolver_2m
from torchrl_cdp.modules import make_qvalue_network
from torchrl_cdp.nn import mish
from torchrl_cdp.objectives import EDPLoss
from torchrl_cdp.objectives.utils import SoftUpdate

OBS, ACT = 5, 3

# --- Mish ---------------------------------------------------------------------------------------------


def _wide(n: int, dtype=torch.float64) -> torch.Tensor:
    """``n`` points over [-60, 60] plus large magnitudes and the saturation edge."""
    edge = torch.tensor([-1e4, -200.0, -90.0, -88.0, 19.99, 20.0, 20.01, 40.0, 88.0, 90.0, 200.0, 1e4], dtype=dtype)
    return torch.cat([torch.linspace(-60, 60, n, dtype=dtype), edge])


def _reference_derivatives(x64: torch.Tensor):
    """First and second derivative of mish in float64 from the closed forms (no overflow for |x| <= 1e4)."""
    sp = F.softplus(x64)
    tsp = torch.tanh(sp)
    sig = torch.sigmoid(x64)
    d1 = tsp + x64 * (1 - tsp ** 2) * sig
    # d/dx of d1: (1 - tsp^2) sig [2 - 2 x tsp sig + x (1 - sig)]
    d2 = (1 - tsp ** 2) * sig * (2 - 2 * x64 * tsp * sig + x64 * (1 - sig))
    return d1, d2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [64, 4000])  # below and above the small-tensor threshold
def test_mish_first_and_second_derivatives_at_large_magnitudes(dtype, n):
    x = _wide(n, dtype).requires_grad_()
    (g,) = torch.autograd.grad(mish(x).sum(), x, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), x)
    d1, d2 = _reference_derivatives(x.detach().double())
    tol = dict(atol=2e-6, rtol=2e-5) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-9)
    torch.testing.assert_close(g.double(), d1, **tol)
    torch.testing.assert_close(h.double(), d2, **tol)
    torch.testing.assert_close(mish(x.detach()), F.mish(x.detach()), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("n", [64, 4000])
def test_mish_values_without_a_graph_equal_the_differentiable_ones(n):
    x = _wide(n, torch.float32)
    with torch.no_grad():
        fast = mish(x)
    with torch.inference_mode():
        inference = mish(x)
    graph = mish(x.clone().requires_grad_())
    # bitwise: sampling gives the same actions with and without autograd (test_export relies on it)
    torch.testing.assert_close(fast, graph.detach(), atol=0, rtol=0)
    torch.testing.assert_close(inference, fast, atol=0, rtol=0)


def test_mish_composes_with_torch_func():
    x = torch.randn(6, 700, dtype=torch.float64) * 4  # 4200 elements: the autograd.Function path
    v = torch.randn_like(x)
    _, jv = torch.func.jvp(mish, (x,), (v,))
    _, jv_ref = torch.func.jvp(F.mish, (x,), (v,))
    torch.testing.assert_close(jv, jv_ref)
    _, pullback = torch.func.vjp(mish, x)
    _, pullback_ref = torch.func.vjp(F.mish, x)
    us = torch.randn(3, *x.shape, dtype=x.dtype)  # vmap over cotangents, as the exact Jacobian does
    torch.testing.assert_close(torch.func.vmap(lambda u: pullback(u)[0])(us),
                               torch.func.vmap(lambda u: pullback_ref(u)[0])(us))
    torch.testing.assert_close(torch.func.vmap(mish)(x), F.mish(x))


# --- SoftUpdate -----------------------------------------------------------------------------------------


def _loss(seed: int = 0) -> EDPLoss:
    torch.manual_seed(seed)
    actor = ContractiveDiffusionActor(ACT, OBS, num_steps=3, action_low=-1.0, action_high=1.0,
                                      denoiser_kwargs=dict(hidden_dim=16))
    return EDPLoss(actor, make_qvalue_network(OBS, ACT, hidden_dim=16))


@pytest.mark.parametrize("kwargs", [dict(tau=0.1), dict(eps=0.7)])
def test_foreach_soft_update_equals_torchrl(kwargs):
    ours, theirs = _loss(), _loss()
    theirs.load_state_dict(ours.state_dict())
    updaters = [SoftUpdate(ours, **kwargs), TorchRLSoftUpdate(theirs, **kwargs)]
    assert isinstance(updaters[0], TorchRLSoftUpdate)
    for step in range(3):
        for loss in (ours, theirs):  # move the online parameters the same way
            torch.manual_seed(step)
            with torch.no_grad():
                for p in loss.parameters():
                    if p.requires_grad:
                        p.add_(torch.randn_like(p))
        for u in updaters:
            u.step()
        for key, value in ours.state_dict().items():
            torch.testing.assert_close(value, theirs.state_dict()[key], atol=0, rtol=0, msg=key)
    assert any(k.startswith("target_") for k in ours.state_dict())


# --- Q ensemble without vmap ------------------------------------------------------------------------------


def _member_values(loss, params, obs, action):
    """``[E, *batch]``: the Q network called once per member with its parameters swapped in."""
    out = []
    for member in params.unbind(0):
        with member.to_module(loss.qvalue_network):
            out.append(loss.qvalue_network.module(obs, action).squeeze(-1))
    return torch.stack(out)


@pytest.mark.parametrize("candidates", [None, 4])
def test_ensemble_forward_equals_member_by_member_calls_and_gradients(candidates):
    loss = _loss()
    obs = torch.randn(7, OBS)
    action = torch.randn(7, ACT) if candidates is None else torch.randn(7, candidates, ACT)
    td = TensorDict({"observation": obs}, [7])
    params = loss.qvalue_network_params
    action_a, action_b = action.clone().requires_grad_(), action.clone().requires_grad_()
    fast = loss._q_values(td, action_a, params)
    obs_b = obs if candidates is None else obs.unsqueeze(1)
    slow = _member_values(loss, params, obs_b, action_b)
    torch.testing.assert_close(fast, slow)
    weights = torch.randn_like(fast)
    grads_fast = torch.autograd.grad((fast * weights).sum(), [action_a, *params.values(True, True)])
    grads_slow = torch.autograd.grad((slow * weights).sum(), [action_b, *params.values(True, True)])
    for a, b in zip(grads_fast, grads_slow):
        torch.testing.assert_close(a, b)


def test_q_selection_scores_equal_member_by_member_calls():
    loss = _loss()
    policy = QSelectionActor.from_loss(loss, num_candidates=5)
    td = TensorDict({"observation": torch.randn(4, OBS)}, [4])
    candidates = torch.rand(4, 5, ACT) * 2 - 1
    expected = _member_values(loss, loss.target_qvalue_network_params, td["observation"].unsqueeze(1),
                              candidates).min(0).values
    torch.testing.assert_close(policy.scores(td, candidates), expected)


# --- time grid checked once ---------------------------------------------------------------------------------


def test_grid_values_are_checked_once_per_grid_and_again_after_a_change(monkeypatch):
    from torchrl_cdp.diffusion import samplers
    sched = make_schedule("linear")
    ts = sched.time_grid(4)
    x0_fn = lambda x, t: torch.zeros_like(x)  # noqa: E731
    calls = []
    original = torch.Tensor.item

    def counting_item(self):
        calls.append(1)
        return original(self)

    monkeypatch.setattr(torch.Tensor, "item", counting_item)
    for _ in range(3):
        sample_dpmsolver_2m(x0_fn, torch.randn(2, 1), ts, sched)
    assert len(calls) == 1
    with torch.inference_mode():  # an inference grid has no version counter, and is checked once too
        ts_inf = sched.time_grid(4)
        for _ in range(2):
            sample_dpmsolver_2m(x0_fn, torch.randn(2, 1), ts_inf, sched)
    assert len(calls) == 2
    monkeypatch.setattr(torch.Tensor, "item", original)
    ts[2] = ts[1]  # no longer strictly decreasing: caught although this tensor passed before
    with pytest.raises(ValueError, match="ts must decrease strictly"):
        sample_dpmsolver_2m(x0_fn, torch.randn(2, 1), ts, sched)
    assert id(ts) in samplers._CHECKED_GRIDS
    key = id(ts_inf)
    del ts_inf
    assert key not in samplers._CHECKED_GRIDS  # entries go with their grid
