"""DBCLoss: TorchRL LossModule conformance, the coefficient-0 reduction to plain DBC, training, errors."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_cdp.objectives.common as common
from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import CONTRACTION_TYPES




SMALL = {"hidden_dim": 32}
OUT_KEYS = ["loss_diffusion", "loss_contraction", "lambda_max", "contraction_violation"]


def make_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("num_steps", 4)
    kwargs.setdefault("denoiser_kwargs", SMALL)
    return ContractiveDiffusionActor(2, 3, **kwargs)


def batch(n=16, seed=0, obs_key="observation", act_key="action", shape=None):
    gen = torch.Generator().manual_seed(seed)
    shape = (n,) if shape is None else shape
    obs = torch.randn(*shape, 3, generator=gen)
    act = torch.tanh(obs[..., :2] + 0.5 * obs[..., 2:])
    return TensorDict({obs_key: obs, act_key: act}, batch_size=shape)


def plain_diffusion_loss(actor, td, seed):
    """DBC's epsilon MSE written out, drawing t and noise in the loss's order."""
    torch.manual_seed(seed)
    action, obs = td["action"], td["observation"]
    sched = actor.schedule
    t = sched.t_eps + (sched.t_max - sched.t_eps) * torch.rand(action.shape[0])
    noise = torch.randn_like(action)
    alpha, sigma = sched.alpha(t)[:, None], sched.sigma(t)[:, None]
    eps_hat = actor.denoiser(alpha * action + sigma * noise, t, obs)
    return (eps_hat - noise).pow(2).mean(-1)


# --- contract --------------------------------------------------------------------------------

def test_output_keys_and_values():
    loss_fn = DBCLoss(make_actor(), contraction=dict(coef=0.5))
    out = loss_fn(batch())
    assert sorted(out.keys()) == sorted(OUT_KEYS)
    assert loss_fn.out_keys == OUT_KEYS
    assert loss_fn.in_keys == ["observation", "action"]
    assert out.batch_size == torch.Size([])
    for key in OUT_KEYS:
        assert out[key].shape == () and torch.isfinite(out[key]), key
    assert out["loss_diffusion"].requires_grad and out["loss_contraction"].requires_grad
    assert not out["lambda_max"].requires_grad and not out["contraction_violation"].requires_grad


def test_set_keys_renames_what_is_read():
    loss_fn = DBCLoss(make_actor())
    _ = loss_fn.in_keys  # cached before the rename: set_keys must refresh it
    loss_fn.set_keys(action="expert_action", observation=("agent", "obs"))
    assert loss_fn.in_keys == [("agent", "obs"), "expert_action"]
    td = batch()
    renamed = TensorDict({"agent": {"obs": td["observation"]}, "expert_action": td["action"]}, batch_size=[16])
    ref_fn = DBCLoss(make_actor())
    torch.manual_seed(0)
    out = loss_fn(renamed)
    torch.manual_seed(0)
    ref = ref_fn(td)
    torch.testing.assert_close(out["loss_diffusion"], ref["loss_diffusion"])
    with pytest.raises(KeyError, match="expert_action"):
        loss_fn(td)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(reward="r")


def test_dispatch_with_keyword_tensors():
    loss_fn = DBCLoss(make_actor(), contraction=dict(coef=1.0))
    td = batch()
    torch.manual_seed(3)
    out = loss_fn(observation=td["observation"], action=td["action"])
    assert isinstance(out, tuple) and len(out) == 4
    torch.manual_seed(3)
    ref = loss_fn(td)
    for value, key in zip(out, OUT_KEYS):
        torch.testing.assert_close(value, ref[key])
    # and with renamed keys
    loss_fn.set_keys(action="act", observation="obs")
    torch.manual_seed(3)
    renamed = loss_fn(obs=td["observation"], act=td["action"])
    torch.testing.assert_close(renamed[0], ref["loss_diffusion"])


@pytest.mark.parametrize("coef", [0.0, 1.0])
def test_gradients_reach_every_actor_parameter_and_nothing_else(coef):
    actor = make_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=coef, type="frobenius_x0"))
    loss_params = list(loss_fn.parameters())
    actor_params = list(actor.parameters())
    # the loss holds exactly the actor's parameters (shared, not copies)
    assert len(loss_params) == len(actor_params)
    assert all(any(p is q for q in loss_params) for p in actor_params)
    td = batch()
    td["observation"].requires_grad_(True)
    out = loss_fn(td)
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # the observation conditions the denoiser, so it does get a gradient; the dataset action does not
    assert td["observation"].grad is not None
    assert td["action"].grad is None


def test_contraction_gradient_flows_from_the_contraction_term_alone():
    actor = make_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, type="frobenius"))
    out = loss_fn(batch())
    out["loss_contraction"].backward()
    grads = [p.grad for p in actor.denoiser.mlp.parameters()]
    assert grads[0] is not None and grads[0].abs().sum() > 0


# --- coefficient 0 is plain DBC --------------------------------------------------------------

def test_coef_zero_equals_plain_diffusion_loss():
    actor = make_actor()
    td = batch()
    torch.manual_seed(7)
    out = DBCLoss(actor, contraction=dict(coef=0.0))(td)
    expected = plain_diffusion_loss(actor, td, seed=7).mean()
    torch.testing.assert_close(out["loss_diffusion"], expected)
    assert out["loss_contraction"] == 0
    assert torch.isnan(out["lambda_max"]) and torch.isnan(out["contraction_violation"])
    # a positive coefficient leaves the diffusion term unchanged (same draws) and adds a term
    torch.manual_seed(7)
    out_c = DBCLoss(actor, contraction=dict(coef=1.0, type="frobenius"))(td)
    torch.testing.assert_close(out_c["loss_diffusion"], expected)
    assert out_c["loss_contraction"] > 0


def test_coef_zero_computes_no_jacobian(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("contraction computed with contraction_coef=0")

    monkeypatch.setattr(common, "contraction_term", boom)  # DBCLoss calls it through common
    monkeypatch.setattr(common, "contraction_penalty", boom)
    td = batch()
    DBCLoss(make_actor(), contraction=dict(coef=0.0))(td)  # must not raise
    with pytest.raises(AssertionError, match="contraction computed"):
        DBCLoss(make_actor(), contraction=dict(coef=0.1))(td)  # the patch is live


def test_coef_scales_contraction_term():
    actor = make_actor()
    td = batch()
    outs = []
    for coef in (1.0, 2.5):
        torch.manual_seed(0)
        outs.append(DBCLoss(actor, contraction=dict(coef=coef, type="eigen_exact"))(td))
    torch.testing.assert_close(outs[1]["loss_contraction"], 2.5 * outs[0]["loss_contraction"])
    torch.testing.assert_close(outs[1]["contraction_violation"], outs[0]["contraction_violation"])
    torch.testing.assert_close(outs[0]["loss_contraction"], outs[0]["contraction_violation"])


@pytest.mark.parametrize("contraction_type", CONTRACTION_TYPES)
def test_every_contraction_type_through_the_loss(contraction_type):
    actor = make_actor()
    out = DBCLoss(actor, contraction=dict(coef=0.3, type=contraction_type))(batch())
    assert torch.isfinite(out["loss_contraction"]) and torch.isfinite(out["lambda_max"])
    torch.testing.assert_close(out["loss_contraction"], 0.3 * out["contraction_violation"])
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)


def test_contraction_batch_size_and_time_fraction(monkeypatch):
    seen = {}
    original = common.contraction_penalty

    def spy(eps_fn, noisy_action, t, schedule, config, **kwargs):
        seen["shape"], seen["t"] = noisy_action.shape, t
        return original(eps_fn, noisy_action, t, schedule, config, **kwargs)

    monkeypatch.setattr(common, "contraction_penalty", spy)
    actor = make_actor()
    DBCLoss(actor, contraction=dict(coef=1.0, batch_size=5, time_fraction=0.2))(batch(n=32))
    assert seen["shape"] == (5, 2)
    t_eps = actor.schedule.t_eps
    assert (seen["t"] >= t_eps).all() and (seen["t"] <= t_eps + 0.2 * (1 - t_eps) + 1e-6).all()
    DBCLoss(actor, contraction=dict(coef=1.0))(batch(n=32))
    assert seen["shape"] == (32, 2) and seen["t"].max() > 0.5


# --- reduction and masks ---------------------------------------------------------------------

def test_reductions():
    actor = make_actor()
    td = batch(n=12)
    outs = {}
    for reduction in ("mean", "sum", "none"):
        torch.manual_seed(1)
        outs[reduction] = DBCLoss(actor, contraction=dict(coef=0.5), reduction=reduction)(td)
    per_sample = outs["none"]["loss_diffusion"]
    assert per_sample.shape == (12,)
    torch.testing.assert_close(per_sample, plain_diffusion_loss(actor, td, seed=1))
    torch.testing.assert_close(outs["mean"]["loss_diffusion"], per_sample.mean())
    torch.testing.assert_close(outs["sum"]["loss_diffusion"], per_sample.sum())
    torch.testing.assert_close(outs["sum"]["loss_contraction"], 12 * outs["mean"]["loss_contraction"])
    with pytest.raises(ValueError, match="reduction must be 'mean', 'sum' or 'none', got 'max'"):
        DBCLoss(actor, reduction="max")


def test_reduction_none_keeps_batch_shape():
    actor = make_actor()
    out = DBCLoss(actor, reduction="none")(batch(shape=(3, 4)))
    assert out["loss_diffusion"].shape == (3, 4)


@pytest.mark.parametrize("mask_key", [("collector", "mask"), "valid"])
def test_loss_mask_is_honoured(mask_key):
    actor = make_actor()
    td = batch(n=10)
    mask = torch.tensor([True, False] * 5)
    td.set(mask_key, mask.unsqueeze(-1) if mask_key == ("collector", "mask") else mask)
    loss_fn = DBCLoss(actor)
    if mask_key == "valid":
        loss_fn.loss_mask_key = "valid"
    torch.manual_seed(2)
    out = loss_fn(td)
    per_sample = plain_diffusion_loss(actor, td, seed=2)
    torch.testing.assert_close(out["loss_diffusion"], per_sample[mask].mean())
    assert (per_sample[mask].mean() - per_sample.mean()).abs() > 1e-4  # the mask matters
    loss_fn.loss_mask_key = None
    torch.manual_seed(2)
    torch.testing.assert_close(loss_fn(td)["loss_diffusion"], per_sample.mean())


# --- training --------------------------------------------------------------------------------

def _train(contraction_coef, steps=200, seed=0):
    torch.manual_seed(seed)
    data = batch(n=256, seed=seed)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=64)
    rb.extend(data)
    actor = make_actor(seed=seed)
    loss_fn = DBCLoss(actor, contraction=dict(coef=contraction_coef, type="step_map"))
    opt = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)

    def full_loss():
        torch.manual_seed(123)
        with torch.no_grad():
            return DBCLoss(actor)(data)["loss_diffusion"].item()

    before = full_loss()
    for _ in range(steps):
        sample = rb.sample()
        out = loss_fn(sample)
        loss = out["loss_diffusion"] + out["loss_contraction"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return before, full_loss()


@pytest.mark.parametrize("contraction_coef", [0.0, 0.1])
def test_loss_decreases_on_replay_buffer_data(contraction_coef):
    before, after = _train(contraction_coef)
    assert before > 0.5  # an untrained epsilon net is near the noise variance
    assert after < 0.3 * before, (before, after)  # 1.03 -> 0.09 here; 20 steps only reach 0.56


# --- bad input -------------------------------------------------------------------------------

def test_missing_keys_raise_key_error():
    loss_fn = DBCLoss(make_actor())
    td = batch()
    with pytest.raises(KeyError, match="'action'.*set_keys"):
        loss_fn(td.exclude("action"))
    with pytest.raises(KeyError, match="'observation'"):
        loss_fn(td.exclude("observation"))


def test_bad_shapes_raise_value_error():
    loss_fn = DBCLoss(make_actor())
    td = batch()
    bad_action = TensorDict({"observation": td["observation"], "action": torch.zeros(16, 3)}, [16])
    with pytest.raises(ValueError, match=r"action must end with shape \(2,\), got \(16, 3\)"):
        loss_fn(bad_action)
    bad_obs = TensorDict({"observation": torch.zeros(16, 5), "action": td["action"]}, [16])
    with pytest.raises(ValueError, match=r"observation must end with shape \(3,\), got \(16, 5\)"):
        loss_fn(bad_obs)
    with pytest.raises(ValueError, match="does not match action batch"):
        loss_fn(observation=torch.zeros(8, 3), action=torch.zeros(16, 2))


@pytest.mark.parametrize("key", ["action", "observation"])
def test_non_finite_input_raises(key):
    loss_fn = DBCLoss(make_actor())
    td = batch()
    td[key][3, 0] = float("nan")
    with pytest.raises(ValueError, match=f"{key} holds non-finite values"):
        loss_fn(td)
    td = batch()
    td[key][0, 1] = float("inf")
    with pytest.raises(ValueError, match=f"{key} holds non-finite"):
        loss_fn(td)


def test_bad_constructor_arguments():
    actor = make_actor()
    with pytest.raises(ValueError, match="unknown contraction type 'lipschitz'.*'step_map'"):
        DBCLoss(actor, contraction=dict(type="lipschitz"))
    with pytest.raises(ValueError, match="contraction coef must be >= 0, got -1.0"):
        DBCLoss(actor, contraction=dict(coef=-1.0))
    with pytest.raises(ValueError, match="contraction coef"):
        DBCLoss(actor, contraction=dict(coef=float("nan")))
    with pytest.raises(ValueError, match="contraction threshold must be >= 0"):
        DBCLoss(actor, contraction=dict(threshold=-0.5))
    with pytest.raises(ValueError, match="unknown contraction estimator 'svd'"):
        DBCLoss(actor, contraction=dict(estimator="svd"))
    with pytest.raises(ValueError, match="contraction time_fraction must be in"):
        DBCLoss(actor, contraction=dict(time_fraction=0.0))
    with pytest.raises(ValueError, match="contraction batch_size must be >= 1"):
        DBCLoss(actor, contraction=dict(batch_size=0))
    with pytest.raises(ValueError, match="num_power_iterations must be >= 1"):
        DBCLoss(actor, contraction=dict(num_power_iterations=0))
