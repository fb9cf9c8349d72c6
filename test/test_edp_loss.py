"""EDPLoss and QSelectionActor: TorchRL LossModule conformance, the EDP / Diffusion-QL actor term, the
critic target (ensemble, max-Q backup, value estimators), target networks, training, errors."""
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.objectives import SoftUpdate, ValueEstimators

import torchrl_cdp.objectives.common as common
import torchrl_cdp.objectives.edp as edp
from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.modules import QSelectionActor, QValueMLP, make_qvalue_network
from torchrl_cdp.objectives import EDPLoss


@pytest.fixture(autouse=True)
def _no_target_warning():
    # tests that never step an updater would otherwise warn about target parameters on every call
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*target network.*")
        yield


OBS, ACT = 3, 2
OUT_KEYS = ["loss_actor", "loss_qvalue", "loss_diffusion", "loss_contraction", "q_term", "q_mean",
            "lambda_max", "contraction_violation", "state_action_value", "target_value"]


def make_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("num_steps", 3)
    kwargs.setdefault("denoiser_kwargs", {"hidden_dim": 16})
    kwargs.setdefault("action_low", -1.0)
    kwargs.setdefault("action_high", 1.0)
    return ContractiveDiffusionActor(ACT, OBS, **kwargs)


def make_q(seed=0, **kwargs):
    torch.manual_seed(seed)
    return make_qvalue_network(OBS, ACT, hidden_dim=16, num_layers=2, **kwargs)


def make_loss(seed=0, actor_kwargs=None, q_kwargs=None, **kwargs):
    actor = make_actor(seed, **(actor_kwargs or {}))
    qvalue = make_q(seed + 1, **(q_kwargs or {}))
    torch.manual_seed(seed + 2)  # the ensemble copies are re-initialised from the global generator
    return EDPLoss(actor, qvalue, **kwargs)


def transitions(n=16, seed=0, shape=None):
    """Offline transitions whose reward depends on (s, a), so Q has something to learn."""
    gen = torch.Generator().manual_seed(seed)
    shape = (n,) if shape is None else tuple(shape)
    obs = torch.randn(*shape, OBS, generator=gen)
    act = torch.tanh(obs[..., :ACT] + 0.3 * torch.randn(*shape, ACT, generator=gen))
    reward = -(act - torch.tanh(obs[..., :ACT])).pow(2).sum(-1, keepdim=True) + obs[..., 2:]
    terminated = torch.rand(*shape, 1, generator=gen) < 0.2
    return TensorDict({
        "observation": obs, "action": act,
        "next": {"observation": obs + 0.1 * torch.randn(*shape, OBS, generator=gen), "reward": reward,
                 "done": terminated.clone(), "terminated": terminated},
    }, batch_size=shape)


def q_of(loss, params, obs, action):
    """``[E, B]`` values of the ensemble written out member by member (no vmap)."""
    out = []
    for p in params.unbind(0):
        with p.to_module(loss.qvalue_network):
            out.append(loss.qvalue_network(TensorDict({"observation": obs, "action": action},
                                                      obs.shape[:-1]))["state_action_value"].squeeze(-1))
    return torch.stack(out)


# --- contract --------------------------------------------------------------------------------

def test_output_keys_values_and_in_keys():
    loss_fn = make_loss(eta=0.5, contraction=dict(coef=0.3, type="frobenius_x0"))
    td = transitions()
    keys_before = set(td.keys(True, True))
    out = loss_fn(td)
    assert set(td.keys(True, True)) == keys_before | {"td_error"}  # the input gains the priority only
    assert sorted(out.keys()) == sorted(OUT_KEYS) and loss_fn.out_keys == OUT_KEYS
    assert out.batch_size == torch.Size([])
    for key in OUT_KEYS:
        assert out[key].shape == () and torch.isfinite(out[key]), key
    assert out["loss_actor"].requires_grad and out["loss_qvalue"].requires_grad
    for key in OUT_KEYS[2:]:
        assert not out[key].requires_grad, key
    # loss_actor is the whole actor objective; its parts are logged detached
    expected = out["loss_diffusion"] + 0.5 * out["q_term"] + out["loss_contraction"]
    torch.testing.assert_close(out["loss_actor"].detach(), expected)
    torch.testing.assert_close(out["loss_contraction"], 0.3 * out["contraction_violation"])
    assert set(loss_fn.in_keys) == {"observation", "action", ("next", "observation"), ("next", "reward"),
                                    ("next", "done"), ("next", "terminated")}


def test_set_keys_renames_what_is_read():
    loss_fn = make_loss(q_kwargs={"in_keys": ["obs", "act"], "out_keys": ["q"]})
    _ = loss_fn.in_keys  # cached before the rename: set_keys must refresh it
    loss_fn.set_keys(observation="obs", action="act", state_action_value="q", reward="r", done="d",
                     terminated="term", priority="prio")
    assert set(loss_fn.in_keys) == {"obs", "act", ("next", "obs"), ("next", "r"), ("next", "d"), ("next", "term")}
    assert loss_fn.value_estimator.tensor_keys.value == "q"
    td = transitions()
    renamed = TensorDict({
        "obs": td["observation"], "act": td["action"],
        "next": {"obs": td["next", "observation"], "r": td["next", "reward"], "d": td["next", "done"],
                 "term": td["next", "terminated"]},
    }, td.batch_size)
    ref_fn = make_loss()
    torch.manual_seed(0)
    out = loss_fn(renamed)
    torch.manual_seed(0)
    ref = ref_fn(td)
    for key in ("loss_actor", "loss_qvalue", "target_value"):
        torch.testing.assert_close(out[key], ref[key])
    torch.testing.assert_close(renamed["prio"], td["td_error"])
    with pytest.raises(KeyError, match="'obs'"):
        loss_fn(td)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(value="v")


def test_dispatch_with_keyword_tensors():
    loss_fn = make_loss()
    td = transitions()
    torch.manual_seed(3)
    out = loss_fn(observation=td["observation"], action=td["action"], next_observation=td["next", "observation"],
                  next_reward=td["next", "reward"], next_done=td["next", "done"],
                  next_terminated=td["next", "terminated"])
    assert isinstance(out, tuple) and len(out) == len(OUT_KEYS)
    torch.manual_seed(3)
    ref = loss_fn(td)
    for value, key in zip(out, OUT_KEYS):
        torch.testing.assert_close(value, ref[key], equal_nan=True)


@pytest.mark.parametrize("action_approximation", [True, False])
def test_actor_loss_reaches_only_the_actor_and_qvalue_loss_only_the_critic(action_approximation):
    loss_fn = make_loss(contraction=dict(coef=0.1, type="frobenius_x0"),
                        action_approximation=action_approximation)
    actor_params = list(loss_fn.actor_network_params.values(True, True))
    q_params = list(loss_fn.qvalue_network_params.values(True, True))
    td = transitions()
    loss_fn.actor_loss(td)[0].backward()
    for name, p in loss_fn.actor_network_params.items(True, True):
        if isinstance(p, torch.nn.Parameter):
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in q_params)  # the critic is frozen in the actor loss
    loss_fn.zero_grad(set_to_none=True)
    loss_fn.qvalue_loss(td)[0].backward()
    assert all(p.grad is None for p in actor_params)  # a' is drawn without gradient
    for name, p in loss_fn.qvalue_network_params.items(True, True):
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # the loss holds exactly the actor's parameters and the expanded ensemble
    assert q_params[0].shape[0] == 2
    assert {id(p) for p in loss_fn.parameters()} == {id(p) for p in actor_params + q_params
                                                     if isinstance(p, torch.nn.Parameter)}


class _EncodedQ(torch.nn.Module):
    def __init__(self, encoder):
        super().__init__()
        self.encoder, self.head = encoder, QValueMLP(encoder.out_features, ACT, hidden_dim=8, num_layers=1)

    def forward(self, observation, action):
        return self.head(self.encoder(observation), action)


@pytest.mark.parametrize("separate_losses", [False, True])
def test_separate_losses_keeps_a_shared_encoder_out_of_the_critic_loss(separate_losses):
    from torchrl.modules import ValueOperator

    torch.manual_seed(0)
    encoder = torch.nn.Linear(OBS, 4)
    actor = ContractiveDiffusionActor(ACT, OBS, observation_encoder=encoder, num_steps=2,
                                      denoiser_kwargs={"hidden_dim": 8}, action_low=-1.0, action_high=1.0)
    qvalue = ValueOperator(_EncodedQ(encoder), in_keys=["observation", "action"])
    loss_fn = EDPLoss(actor, qvalue, separate_losses=separate_losses)
    loss_fn.qvalue_loss(transitions())[0].backward()
    shared = loss_fn.qvalue_network_params["module", "encoder", "weight"]
    head = loss_fn.qvalue_network_params["module", "head", "mlp", "0", "weight"]
    assert head.grad is not None
    if separate_losses:  # the critic sees the actor's encoder, detached
        assert not shared.requires_grad and encoder.weight.grad is None
        torch.testing.assert_close(shared[1], encoder.weight.detach())
    else:  # the critic's ensemble has its own, re-initialised encoders
        assert shared.grad is not None


def test_target_parameters_take_no_gradient_and_follow_soft_update():
    loss_fn = make_loss()
    updater = SoftUpdate(loss_fn, tau=0.1)
    targets = {name: getattr(loss_fn, f"target_{name}_network_params") for name in ("actor", "qvalue")}
    assert all(not p.requires_grad for t in targets.values() for p in t.values(True, True))
    before = {name: t.clone() for name, t in targets.items()}
    opt = torch.optim.SGD(loss_fn.parameters(), lr=0.1)
    out = loss_fn(transitions())
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    opt.step()
    for name, t in targets.items():  # an optimiser step leaves the targets alone
        assert (t == before[name]).all(), name
        assert all(p.grad is None for p in t.values(True, True)), name
    updater.step()
    for name, t in targets.items():  # target <- (1 - tau) target + tau online
        online = getattr(loss_fn, f"{name}_network_params")
        expected = before[name].apply(lambda b, o: 0.9 * b + 0.1 * o.data, online)
        assert (t != before[name]).any(), name
        for key, value in t.items(True, True):
            torch.testing.assert_close(value, expected[key], msg=str(key))


def test_state_dict_round_trip():
    loss_fn = make_loss(seed=0)
    SoftUpdate(loss_fn, tau=0.5).step()  # targets differ from a fresh copy
    state = loss_fn.state_dict()
    assert any("target_qvalue" in k for k in state) and any("target_actor" in k for k in state)
    other = make_loss(seed=5)
    other.load_state_dict(state)
    td = transitions()
    outs = []
    for fn in (loss_fn, other):
        torch.manual_seed(4)
        outs.append(fn(td.clone()))
    for key in OUT_KEYS:
        torch.testing.assert_close(outs[0][key], outs[1][key], equal_nan=True)


def test_vmap_ensemble_matches_a_loop():
    looped = make_loss(deactivate_vmap=True)
    vmapped = make_loss(seed=3)
    vmapped.load_state_dict(looped.state_dict())
    td = transitions()
    outs = []
    for fn in (vmapped, looped):
        torch.manual_seed(11)
        outs.append(fn(td.clone()))
    for key in ("loss_actor", "loss_qvalue", "state_action_value", "target_value", "q_mean"):
        torch.testing.assert_close(outs[0][key], outs[1][key])
    # and both equal the ensemble written out member by member
    q = q_of(looped, looped.qvalue_network_params, td["observation"], td["action"])
    torch.testing.assert_close(outs[0]["state_action_value"], q.mean())


# --- critic target ------------------------------------------------------------------------------

def _spy_samples(monkeypatch, actor):
    seen = []
    original = actor.sample

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        seen.append((out.detach().clone(), kwargs.get("num_samples"), exploration_type()))
        return out

    monkeypatch.setattr(actor, "sample", spy)
    return seen


@pytest.mark.parametrize("max_q_backup", [False, True])
def test_td_target_is_min_over_the_ensemble_of_target_q_at_target_actor_actions(monkeypatch, max_q_backup):
    loss_fn = make_loss(max_q_backup=max_q_backup, num_target_actions=4 if max_q_backup else None,
                        reduction="none")
    loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    SoftUpdate(loss_fn, tau=0.5).step()  # make target and online parameters differ
    td = transitions()
    seen = _spy_samples(monkeypatch, loss_fn.actor_network)
    loss_q, meta = loss_fn.qvalue_loss(td)
    (next_action, num_samples, mode), = seen
    assert num_samples == (4 if max_q_backup else 1)
    assert mode == ExplorationType.RANDOM  # set explicitly: LossModule runs under DETERMINISTIC
    assert next_action.shape == (16, num_samples, ACT)
    if max_q_backup:  # distinct a' per next state
        assert (next_action[:, 0] - next_action[:, 1]).abs().max() > 1e-3
    next_obs = td["next", "observation"].unsqueeze(1).expand(16, num_samples, OBS)
    q_next = q_of(loss_fn, loss_fn.target_qvalue_network_params, next_obs, next_action)  # [E, B, N]
    v_next = q_next.max(-1).values.min(0).values  # per network max over a', then ensemble min
    not_term = (~td["next", "terminated"]).float().squeeze(-1)
    target = td["next", "reward"].squeeze(-1) + 0.9 * not_term * v_next
    current = q_of(loss_fn, loss_fn.qvalue_network_params, td["observation"], td["action"])
    torch.testing.assert_close(loss_q, (current - target).pow(2).sum(0))
    torch.testing.assert_close(meta["td_error"], (current - target).abs().max(0).values.detach())
    torch.testing.assert_close(td["td_error"], meta["td_error"])
    torch.testing.assert_close(meta["target_value"], target.mean())


def test_target_actor_samples_with_the_target_parameters(monkeypatch):
    loss_fn = make_loss()
    with torch.no_grad():  # make the target actor visibly different from the online one
        for p in loss_fn.target_actor_network_params.values(True, True):
            p.mul_(0.5)
    td = transitions()
    seen = _spy_samples(monkeypatch, loss_fn.actor_network)
    torch.manual_seed(0)
    loss_fn.qvalue_loss(td)  # the target actor's latents are the first draw of qvalue_loss
    monkeypatch.undo()
    actor = loss_fn.actor_network
    with set_exploration_type(ExplorationType.RANDOM):
        with loss_fn.target_actor_network_params.to_module(actor):
            torch.manual_seed(0)
            expected = actor.sample(td["next", "observation"], num_samples=1)
        torch.manual_seed(0)
        online = actor.sample(td["next", "observation"], num_samples=1)
    torch.testing.assert_close(seen[0][0], expected)
    assert (seen[0][0] - online).abs().max() > 1e-3


@pytest.mark.parametrize("value_type", EDPLoss.SUPPORTED_VALUE_ESTIMATORS)
def test_every_supported_value_estimator(value_type):
    td = transitions()
    td["next", "done"] = torch.ones_like(td["next", "done"])  # every transition ends its own trajectory
    losses = {}
    for vt in (ValueEstimators.TD0, value_type):
        loss_fn = make_loss()
        loss_fn.make_value_estimator(vt, gamma=0.8)
        assert loss_fn.value_type == vt
        torch.manual_seed(2)
        losses[vt] = loss_fn(td.clone())
        losses[vt]["loss_qvalue"].backward()
    # with one-step trajectories TD(1) and TD(lambda) reduce to TD(0)
    torch.testing.assert_close(losses[value_type]["target_value"], losses[ValueEstimators.TD0]["target_value"])
    torch.testing.assert_close(losses[value_type]["loss_qvalue"], losses[ValueEstimators.TD0]["loss_qvalue"])


def test_gamma_and_unsupported_value_estimators():
    td = transitions()
    targets = []
    for gamma in (0.0, 0.5):
        loss_fn = make_loss()
        loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        torch.manual_seed(0)
        targets.append(loss_fn(td)["target_value"])
    torch.testing.assert_close(targets[0], td["next", "reward"].mean())
    assert targets[1] != targets[0]
    with pytest.raises(NotImplementedError, match="EDPLoss.*Supported value types"):
        make_loss().make_value_estimator(ValueEstimators.GAE)


# --- actor term --------------------------------------------------------------------------------

def test_edp_q_term_is_the_one_step_approximation_written_out():
    loss_fn = make_loss(eta=2.0, reduction="none")
    td = transitions()
    torch.manual_seed(5)
    loss, meta = loss_fn.actor_loss(td)
    actor = loss_fn.actor_network
    sched = actor.schedule
    torch.manual_seed(5)
    t = sched.t_eps + (sched.t_max - sched.t_eps) * torch.rand(16)
    noise = torch.randn(16, ACT)
    a, s = td["action"], td["observation"]
    eps_hat = actor.denoiser(sched.alpha(t)[:, None] * a + sched.sigma(t)[:, None] * noise, t, s)
    diff = (eps_hat - noise).pow(2).mean(-1)
    t_q = sched.t_eps + (sched.t_max - sched.t_eps) * torch.rand(16)
    noise_q = torch.randn(16, ACT)
    a0 = actor.denoise(sched.alpha(t_q)[:, None] * a + sched.sigma(t_q)[:, None] * noise_q, t_q, s).clamp(-1, 1)
    q = q_of(loss_fn, loss_fn.qvalue_network_params, s, a0)
    q_term = -q[0] / q[1].abs().mean()
    torch.testing.assert_close(loss, diff + 2.0 * q_term)
    torch.testing.assert_close(meta["q_term"], q_term.mean())
    torch.testing.assert_close(meta["q_mean"], q[0].mean())


def test_coef_zero_computes_no_jacobian(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("contraction computed with contraction_coef=0")

    monkeypatch.setattr(common, "contraction_term", boom)
    monkeypatch.setattr(common, "contraction_penalty", boom)
    td = transitions()
    out = make_loss(contraction=dict(coef=0.0))(td)  # must not raise
    assert out["loss_contraction"] == 0 and torch.isnan(out["lambda_max"])
    with pytest.raises(AssertionError, match="contraction computed"):
        make_loss(contraction=dict(coef=0.1))(td)  # the patch is live


@pytest.mark.parametrize("action_approximation", [True, False])
def test_contraction_on_the_q_branch_inputs_within_the_time_window(monkeypatch, action_approximation):
    seen = {}
    original = common.contraction_penalty

    def spy(eps_fn, noisy_action, t, schedule, config, **kwargs):
        seen["shape"], seen["t"] = noisy_action.shape, t
        return original(eps_fn, noisy_action, t, schedule, config, **kwargs)

    monkeypatch.setattr(common, "contraction_penalty", spy)
    loss_fn = make_loss(contraction=dict(coef=1.0, batch_size=5, time_fraction=0.1),
                        action_approximation=action_approximation)
    out = loss_fn(transitions(n=32))
    assert seen["shape"] == (5, ACT)
    t_eps = loss_fn.actor_network.schedule.t_eps
    assert (seen["t"] >= t_eps).all() and (seen["t"] <= t_eps + 0.1 * (1 - t_eps) + 1e-6).all()  # the authors' 10%
    assert torch.isfinite(out["lambda_max"])
    make_loss(contraction=dict(coef=1.0, time_fraction=1.0))(transitions(n=32))
    assert seen["shape"] == (32, ACT) and seen["t"].max() > 0.5


@pytest.mark.parametrize("action_approximation", [True, False])
def test_q_term_gradient_path(monkeypatch, action_approximation):
    """EDP calls the denoiser once for a0; Diffusion-QL backpropagates through every solver step."""
    # no bounds: an untrained net's samples lie out of bounds, where clipping kills the gradient
    loss_fn = make_loss(action_approximation=action_approximation,
                        actor_kwargs={"action_low": None, "action_high": None})
    denoiser = loss_fn.actor_network.denoiser
    calls = []
    original = denoiser.forward

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out.requires_grad)
        return out

    monkeypatch.setattr(denoiser, "forward", spy)
    # isolate the Q-term: the diffusion loss keeps its graph but contributes no gradient
    original_diffusion_loss = edp.diffusion_loss
    monkeypatch.setattr(edp, "diffusion_loss",
                        lambda *a, **k: (lambda out: (out[0] * 0,) + out[1:])(original_diffusion_loss(*a, **k)))
    loss, _ = loss_fn.actor_loss(transitions())
    num_steps = loss_fn.actor_network.num_steps
    assert len(calls) == (2 if action_approximation else 1 + num_steps)
    assert all(calls)
    loss.backward()
    first = next(denoiser.parameters())
    assert first.grad is not None and first.grad.abs().sum() > 0


# --- reductions, masks, priorities -------------------------------------------------------------------

def test_reductions_and_masks():
    td = transitions(n=12)
    outs = {}
    for reduction in ("mean", "sum", "none"):
        torch.manual_seed(1)
        outs[reduction] = make_loss(reduction=reduction, contraction=dict(coef=0.2))(td.clone())
    for key in ("loss_actor", "loss_qvalue", "loss_diffusion", "loss_contraction"):
        assert outs["none"][key].shape == (12,), key
        torch.testing.assert_close(outs["mean"][key], outs["none"][key].mean())
        torch.testing.assert_close(outs["sum"][key], outs["none"][key].sum())
    with pytest.raises(ValueError, match="reduction must be 'mean', 'sum' or 'none', got 'max'"):
        make_loss(reduction="max")
    mask = torch.tensor([True, False] * 6)
    masked = td.clone()
    masked["collector", "mask"] = mask.unsqueeze(-1)
    torch.manual_seed(1)
    out = make_loss(contraction=dict(coef=0.2))(masked)
    torch.testing.assert_close(out["loss_qvalue"], outs["none"]["loss_qvalue"][mask].mean())
    torch.testing.assert_close(out["loss_actor"], outs["none"]["loss_actor"][mask].mean())


def test_batch_of_trajectories_keeps_its_shape():
    out = make_loss(reduction="none", max_q_backup=True, num_target_actions=2)(transitions(shape=(2, 5)))
    assert out["loss_actor"].shape == (2, 5) and out["loss_qvalue"].shape == (2, 5)


def test_priorities_are_written_and_priority_weights_used():
    # TorchRL's prioritized sampler needs its C++ extension, absent from some installs: feed what it would
    data = transitions(n=64)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    rb.extend(data)
    sample = rb.sample()
    loss_fn = make_loss(reduction="none")
    torch.manual_seed(0)
    per_sample = loss_fn(sample)
    assert sample["td_error"].shape == (16,) and (sample["td_error"] >= 0).all()
    weights = torch.rand(16) + 0.5
    weighted = sample.clone()
    weighted["priority_weight"] = weights
    loss_fn = make_loss()
    torch.manual_seed(0)
    out = loss_fn(weighted)
    for key in ("loss_qvalue", "loss_actor"):
        torch.testing.assert_close(out[key], (per_sample[key] * weights).sum() / weights.sum())
    loss_fn.use_prioritized_weights = False
    torch.manual_seed(0)
    torch.testing.assert_close(loss_fn(weighted)["loss_qvalue"], per_sample["loss_qvalue"].mean())


# --- training --------------------------------------------------------------------------------

def test_seeded_training_lowers_the_q_loss():
    torch.manual_seed(0)
    data = transitions(n=256, seed=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=64)
    rb.extend(data)
    loss_fn = make_loss(contraction=dict(coef=0.01, type="frobenius_x0"))
    loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    updater = SoftUpdate(loss_fn, tau=0.005)
    actor_opt = torch.optim.Adam(loss_fn.actor_network_params.values(True, True), lr=1e-3)
    critic_opt = torch.optim.Adam(loss_fn.qvalue_network_params.values(True, True), lr=3e-3)

    def full_q_loss():
        torch.manual_seed(123)
        with torch.no_grad():
            return loss_fn.qvalue_loss(data.clone())[0].item()

    before = full_q_loss()
    for _ in range(200):
        out = loss_fn(rb.sample())
        critic_opt.zero_grad()
        actor_opt.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        critic_opt.step()
        actor_opt.step()
        updater.step()
    after = full_q_loss()
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["lambda_max"])
    print(f"full-data Q loss {before:.4f} -> {after:.4f}")
    assert after < 0.3 * before, (before, after)


# --- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("key", ["observation", "action", ("next", "observation"), ("next", "reward"),
                                 ("next", "done"), ("next", "terminated")])
def test_missing_keys_raise_key_error_naming_them(key):
    td = transitions().exclude(key)
    with pytest.raises(KeyError, match=re.escape(f"expected key {key!r}") + ".*set_keys"):
        make_loss()(td)


def test_mismatched_action_dims_raise_value_error():
    td = transitions()
    bad = td.clone()
    bad["action"] = torch.zeros(16, ACT + 1)
    with pytest.raises(ValueError, match=r"action must end with the actor's action shape \(2,\), got \(16, 3\)"):
        make_loss()(bad)
    with pytest.raises(ValueError, match=r"action must end with the actor's action shape"):
        make_loss().qvalue_loss(bad)
    with pytest.raises(ValueError, match=r"qvalue_network takes actions of size 3 but the actor's .* shape \(2,\)"):
        EDPLoss(make_actor(), make_qvalue_network(OBS, ACT + 1, hidden_dim=8))


def test_bad_constructor_arguments():
    actor, q = make_actor(), make_q()
    with pytest.raises(ValueError, match="unknown contraction type 'lipschitz'"):
        EDPLoss(actor, q, contraction=dict(type="lipschitz"))
    with pytest.raises(ValueError, match="contraction coef must be >= 0"):
        EDPLoss(actor, q, contraction=dict(coef=-1.0))
    with pytest.raises(ValueError, match="eta must be a finite number >= 0, got -1"):
        EDPLoss(actor, q, eta=-1.0)
    with pytest.raises(ValueError, match="loss_function must be one of"):
        EDPLoss(actor, q, loss_function="huber")
    with pytest.raises(ValueError, match="num_target_actions must be >= 1"):
        EDPLoss(actor, q, num_target_actions=0)
    with pytest.raises(ValueError, match="num_qvalue_nets must be >= 1"):
        EDPLoss(actor, q, num_qvalue_nets=0)
    with pytest.raises(TypeError, match="ContractiveDiffusionActor"):
        EDPLoss(torch.nn.Linear(3, 2), q)
    assert EDPLoss(actor, q, max_q_backup=True).num_target_actions == 10


# --- the critic helper and the evaluation actor ------------------------------------------------

def test_make_qvalue_network_is_the_layernorm_mish_mlp():
    q = make_qvalue_network(OBS, ACT)
    assert q.in_keys == ["observation", "action"] and q.out_keys == ["state_action_value"]
    mlp = q.module.mlp
    assert [type(m).__name__ for m in mlp] == ["Linear", "LayerNorm", "Mish"] * 3 + ["Linear"]
    assert mlp[0].in_features == OBS + ACT and mlp[0].out_features == 256
    out = q(TensorDict({"observation": torch.randn(4, OBS), "action": torch.randn(4, ACT)}, [4]))
    assert out["state_action_value"].shape == (4, 1)
    chunk = QValueMLP(OBS, (5, ACT), hidden_dim=8)
    assert chunk(torch.randn(4, OBS), torch.randn(4, 5, ACT)).shape == (4, 1)
    with pytest.raises(ValueError, match=r"action must end with shape \(2,\), got \(4, 3\)"):
        q.module(torch.randn(4, OBS), torch.randn(4, 3))


class _TargetQ(torch.nn.Module):
    """``Q(s, a) = -|a - c|^2``: the best candidate is the one closest to ``c``."""

    def __init__(self, c):
        super().__init__()
        self.c = torch.nn.Parameter(torch.as_tensor(c))

    def forward(self, observation, action):
        return -(action - self.c).pow(2).sum(-1, keepdim=True)


def _selection(temperature=None, num_candidates=32, c=(0.5, -0.5)):
    from torchrl.modules import ValueOperator

    q = ValueOperator(_TargetQ(c), in_keys=["observation", "action"])
    return QSelectionActor(make_actor(), q, num_candidates=num_candidates, temperature=temperature)


@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_q_selection_picks_the_best_candidate_without_temperature(monkeypatch, mode):
    policy = _selection(temperature=None)
    seen = _spy_samples(monkeypatch, policy.actor)
    td = TensorDict({"observation": torch.randn(5, OBS)}, [5])
    with set_exploration_type(mode):
        out = policy(td)
    (candidates, num_samples, sample_mode), = seen
    assert num_samples == 32 and sample_mode == ExplorationType.RANDOM  # distinct candidates in every mode
    assert candidates.shape == (5, 32, ACT) and candidates[0].std(0).min() > 0
    best = candidates[torch.arange(5), (candidates - torch.tensor([0.5, -0.5])).pow(2).sum(-1).argmin(-1)]
    torch.testing.assert_close(out["action"], best)
    assert not out["action"].requires_grad


def test_q_selection_softmax_sampling_follows_the_temperature(monkeypatch):
    td = TensorDict({"observation": torch.randn(200, OBS)}, [200])
    hot, cold = _selection(temperature=1e4), _selection(temperature=0.0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.manual_seed(0)
        deterministic = hot(td.clone())["action"]
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        sharp = hot(td.clone())["action"]
        torch.manual_seed(0)
        flat = cold(td.clone())["action"]
    torch.testing.assert_close(sharp, deterministic, atol=1e-2, rtol=0)  # a very high temperature: the argmax
    c = torch.tensor([0.5, -0.5])
    assert (flat - c).pow(2).sum(-1).mean() > 2 * (sharp - c).pow(2).sum(-1).mean()  # zero = uniform pick


def test_q_selection_from_loss_uses_the_target_ensemble(monkeypatch):
    loss_fn = make_loss()
    SoftUpdate(loss_fn, tau=0.5).step()
    policy = QSelectionActor.from_loss(loss_fn, num_candidates=8)
    assert policy.actor_params is loss_fn.target_actor_network_params
    assert policy.qvalue_params is loss_fn.target_qvalue_network_params
    seen = _spy_samples(monkeypatch, policy.actor)
    obs = torch.randn(6, OBS)
    out = policy(TensorDict({"observation": obs}, [6]))
    candidates = seen[0][0]
    q = q_of(loss_fn, loss_fn.target_qvalue_network_params, obs.unsqueeze(1).expand(6, 8, OBS), candidates)
    best = candidates[torch.arange(6), q.min(0).values.argmax(-1)]
    torch.testing.assert_close(out["action"], best)
    assert QSelectionActor.from_loss(loss_fn, use_target=False).qvalue_params is loss_fn.qvalue_network_params
    with pytest.raises(KeyError, match="expected key 'observation'"):
        policy(TensorDict({"obs": obs}, [6]))


def test_q_selection_in_env_rollout():
    gym = pytest.importorskip("gymnasium")
    from torchrl.envs import GymEnv

    try:
        env = GymEnv("Pendulum-v1")
    except Exception as err:  # pragma: no cover - depends on the gymnasium install
        pytest.skip(f"Pendulum-v1 unavailable: {err}")
    del gym
    env.set_seed(0)
    actor = ContractiveDiffusionActor(1, 3, num_steps=2, spec=env.action_spec, denoiser_kwargs={"hidden_dim": 8})
    policy = QSelectionActor(actor, make_qvalue_network(3, 1, hidden_dim=8), num_candidates=4, temperature=1.0)
    rollout = env.rollout(5, policy=policy)
    assert rollout["action"].shape == (5, 1) and (rollout["action"].abs() <= 2.0).all()
    env.close()
