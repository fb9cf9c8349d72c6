"""``torch.compile``d networks: ``ContractiveDiffusionActor.compile_denoiser`` and ``QValueMLP.compile_ensemble``.

The compiled graphs must give the eager values and gradients (inductor reorders float operations, hence the
tolerances), follow the parameters a loss swaps in (``to_module``) instead of baking them in, leave the
contraction term (double backward, which compiled graphs do not support) on the eager backbone, and not travel
into copies. Speed is measured in ``benchmarks/bench_step.py`` (the ``*_compiled`` cases), not here.
"""
from __future__ import annotations

import copy
import io

import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.modules import make_qvalue_network
from torchrl_cdp.nn.activations import mish

TOL = dict(rtol=1e-4, atol=1e-5)


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _actor(**kwargs):
    torch.manual_seed(0)
    return ContractiveDiffusionActor(3, 5, num_steps=4, prediction="sample", action_low=-1.0, action_high=1.0,
                                     denoiser_kwargs=dict(hidden_dim=32), **kwargs)


def test_mish_inside_torch_compile_equals_the_eager_values_and_gradients():
    x = torch.linspace(-30, 30, 4001, requires_grad=True)
    ref = torch.nn.functional.mish(x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    y = torch.compile(mish, dynamic=False)(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(y, ref, **TOL)
    torch.testing.assert_close(g, g_ref, **TOL)
    assert torch.isfinite(g).all()


def test_compiled_actor_samples_and_trains_like_the_eager_one():
    actor = _actor()
    eager = copy.deepcopy(actor)
    assert actor.compile_denoiser(min_batch=1) is actor and actor.denoiser_compiled and not eager.denoiser_compiled
    obs, noise = torch.randn(6, 5), torch.randn(6, 3)
    with torch.no_grad():
        torch.testing.assert_close(actor.sample(obs, noise=noise), eager.sample(obs, noise=noise), **TOL)
    a, t = torch.rand(6, 3) * 2 - 1, torch.rand(6) * 0.9 + 0.05
    out, ref = actor.denoise(a, t, obs), eager.denoise(a, t, obs)
    torch.testing.assert_close(out, ref, **TOL)
    grads = torch.autograd.grad(out.square().sum(), list(actor.parameters()))
    grads_ref = torch.autograd.grad(ref.square().sum(), list(eager.parameters()))
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, **TOL)
    assert list(actor.state_dict()) == list(eager.state_dict())  # nothing registered by compiling


def test_compiled_actor_follows_parameters_swapped_in_with_to_module():
    actor = _actor().compile_denoiser(min_batch=1)
    obs, noise = torch.randn(4, 5), torch.randn(4, 3)
    with torch.no_grad():
        before = actor.sample(obs, noise=noise)
        params = TensorDict.from_module(actor).clone().apply(lambda p: p + 0.05 * torch.randn_like(p))
        with params.to_module(actor):
            swapped = actor.sample(obs, noise=noise)
            with actor.eager_denoiser():
                swapped_eager = actor.sample(obs, noise=noise)
        after = actor.sample(obs, noise=noise)
    torch.testing.assert_close(swapped, swapped_eager, **TOL)
    assert not torch.allclose(swapped, before)
    torch.testing.assert_close(after, before)


@pytest.mark.parametrize("estimator", ["exact", "matrix_free"])
def test_contraction_term_under_a_compiled_actor_gives_the_eager_loss(estimator):
    """The exact term of the MLP backbones goes through the compiled forward-tangent Jacobian (first order);
    the matrix-free one differentiates the backbone twice, which through a compiled graph raises, so it must run
    the eager backbone. Either way the loss's values and gradients are the eager loss's."""
    batch = TensorDict({"observation": torch.randn(16, 5), "action": torch.rand(16, 3) * 2 - 1}, [16])
    results = []
    for compiled in (False, True):
        actor = _actor()
        if compiled:
            actor.compile_denoiser(min_batch=1)
        loss = DBCLoss(actor, contraction={"coef": 1.0, "estimator": estimator})
        torch.manual_seed(1)
        out = loss(batch)
        total = out["loss_diffusion"] + out["loss_contraction"]
        grads = torch.autograd.grad(total, [p for p in loss.parameters() if p.requires_grad])
        results.append((out["loss_diffusion"].detach(), out["loss_contraction"].detach(), grads))
    (d0, c0, g0), (d1, c1, g1) = results
    assert c0 > 0
    torch.testing.assert_close(d1, d0, **TOL)
    torch.testing.assert_close(c1, c0, **TOL)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


def test_copies_and_pickles_of_a_compiled_actor_are_eager():
    actor = _actor().compile_denoiser(min_batch=1)
    buf = io.BytesIO()
    torch.save(actor, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    for other in (copy.deepcopy(actor), loaded):
        assert not other.denoiser_compiled
        obs = torch.randn(2, 5)
        with torch.no_grad():
            torch.testing.assert_close(other.sample(obs, noise=torch.zeros(2, 3)),
                                       actor.sample(obs, noise=torch.zeros(2, 3)), **TOL)


def test_compiled_q_ensemble_equals_the_eager_one():
    torch.manual_seed(0)
    net = make_qvalue_network(5, 3, hidden_dim=32)
    module = net.module
    params = TensorDict.from_modules(module, copy.deepcopy(module), as_module=False)
    params = params.apply(lambda p: (p + 0.1 * torch.randn_like(p)).requires_grad_())
    obs, act = torch.randn(7, 5), torch.rand(7, 3)
    ref = module.forward_ensemble(params, obs, act)
    g_ref = torch.autograd.grad(ref.sum(), list(params.values(True, True)))
    assert module.compile_ensemble() is module
    out = module.forward_ensemble(params, obs, act)
    g = torch.autograd.grad(out.sum(), list(params.values(True, True)))
    assert out.shape == (2, 7, 1)
    torch.testing.assert_close(out, ref, **TOL)
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, **TOL)
    assert "_compiled_ensemble" not in copy.deepcopy(module).__dict__


def test_calls_below_min_batch_stay_eager():
    actor = _actor().compile_denoiser(min_batch=8, sampler=False)
    calls = []

    def compiled(*args):
        calls.append(args[0].shape[0])
        return actor.denoiser(*args)

    actor.__dict__["_compiled"]["denoiser"] = compiled  # stands in for the compiled graph: records the calls it takes
    with torch.no_grad():
        actor.sample(torch.randn(5), num_samples=4)  # 4 rows: eager
        assert calls == []
        actor.sample(torch.randn(2, 5), num_samples=4)  # 8 rows: compiled, every solver step
        assert calls == [8] * actor.num_steps
        with actor.eager_denoiser():
            actor.sample(torch.randn(2, 5), num_samples=4)
    assert calls == [8] * actor.num_steps


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "16"])
def test_min_batch_must_be_a_positive_int(bad):
    with pytest.raises(ValueError, match="min_batch must be a positive int"):
        _actor().compile_denoiser(min_batch=bad)


def test_sampling_without_grad_runs_the_whole_solver_loop_compiled():
    """sampler=True: one compiled call per sample() without grad, for one state too, with the eager actions;
    DDPM, trajectories and calls with grad take the per-call path."""
    actor = _actor(num_extra_steps=2)
    eager = copy.deepcopy(actor)
    actor.compile_denoiser(min_batch=1000)  # no per-call graphs: every compiled call below is the loop's
    solve = actor.__dict__["_compiled"]["solve"]
    calls = []

    def recording(cond, x, ts, solver):
        calls.append((x.shape[0], solver))
        return solve(cond, x, ts, solver)

    actor.__dict__["_compiled"]["solve"] = recording
    obs = torch.randn(5)
    for solver in ("dpmsolver++_2m", "ddim", "euler"):
        noise = torch.randn(1, 3)
        with torch.no_grad():
            torch.testing.assert_close(actor.sample(obs, noise=noise, solver=solver),
                                       eager.sample(obs, noise=noise, solver=solver), **TOL)
    assert calls == [(1, "dpmsolver++_2m"), (1, "ddim"), (1, "euler")]
    with torch.no_grad():
        actor.sample(obs, solver="ddpm")
        actor.sample(obs, return_trajectory=True)
    actor.sample(obs)  # grad enabled
    assert len(calls) == 3


def test_compiled_sampler_does_not_compile_again_for_views_of_other_layouts():
    """An observation that is a view (a slice of a larger buffer, a history reshaped) and a caller's noise view
    reach the compiled solver loop as plain tensors: other bases of the same shape reuse the graph."""
    from torch._dynamo.utils import counters

    actor = _actor()
    eager = copy.deepcopy(actor)
    actor.compile_denoiser()
    buffers = [torch.randn(4, 5), torch.randn(8, 10)[::2, 3:8], torch.randn(2, 4, 5)[1], torch.randn(20).reshape(4, 5)]
    noise_bases = [torch.randn(4, 3), torch.randn(12)[None].reshape(4, 3), torch.randn(4, 6)[:, ::2]]
    with torch.no_grad():
        actor.sample(buffers[0], noise=noise_bases[0])
        graphs = counters["stats"]["unique_graphs"]
        for obs in buffers:
            for noise in noise_bases:
                torch.testing.assert_close(actor.sample(obs, noise=noise), eager.sample(obs, noise=noise), **TOL)
    assert counters["stats"]["unique_graphs"] == graphs
