"""IDQLLoss, IDQLSelectionActor and make_value_network: IQL's critic and value reused around a diffusion
actor, behaviour cloning (+ contraction) for the actor, EMA target actor, resampling by advantage weights."""
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.objectives import IQLLoss, SoftUpdate, ValueEstimators

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.modules import QSelectionActor, make_qvalue_network
from torchrl_cdp.modules.idql import (
    IDQLSelectionActor,
    ValueMLP,
    make_value_network,
    selection_probabilities,
)
from torchrl_cdp.objectives.idql import IDQLLoss


@pytest.fixture(autouse=True)
def _no_target_warning():
    # tests that never step an updater would otherwise warn about target parameters on every call
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*target network.*")
        yield


OBS, ACT = 3, 2
OUT_KEYS = ["loss_actor", "loss_qvalue", "loss_value", "loss_diffusion", "loss_contraction", "lambda_max",
            "contraction_violation", "state_action_value", "state_value"]


def make_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("num_steps", 3)
    kwargs.setdefault("denoiser_kwargs", {"hidden_dim": 16})
    kwargs.setdefault("action_low", -1.0)
    kwargs.setdefault("action_high", 1.0)
    return ContractiveDiffusionActor(ACT, OBS, **kwargs)


def make_loss(seed=0, **kwargs):
    actor = make_actor(seed)
    torch.manual_seed(seed + 1)
    qvalue = make_qvalue_network(OBS, ACT, hidden_dim=16, num_layers=2)
    value = make_value_network(OBS, hidden_dim=16)
    torch.manual_seed(seed + 2)  # the ensemble copies are re-initialised from the global generator
    return IDQLLoss(actor, qvalue, value, **kwargs)


def transitions(n=16, seed=0):
    """Offline transitions whose reward depends on (s, a), so Q has something to learn."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=gen)
    act = torch.tanh(obs[:, :ACT] + 0.3 * torch.randn(n, ACT, generator=gen))
    reward = -(act - torch.tanh(obs[:, :ACT])).pow(2).sum(-1, keepdim=True) + obs[:, 2:]
    terminated = torch.rand(n, 1, generator=gen) < 0.2
    return TensorDict({
        "observation": obs, "action": act,
        "next": {"observation": obs + 0.1 * torch.randn(n, OBS, generator=gen), "reward": reward,
                 "done": terminated.clone(), "terminated": terminated},
    }, batch_size=[n])


def q_of(loss, params, obs, action):
    """``[E, *B]`` values of the ensemble written out member by member (no vmap)."""
    out = []
    for p in params.unbind(0):
        with p.to_module(loss.qvalue_network):
            out.append(loss.qvalue_network(TensorDict({"observation": obs, "action": action},
                                                      obs.shape[:-1]))["state_action_value"].squeeze(-1))
    return torch.stack(out)


def v_of(loss, obs):
    with loss.value_network_params.to_module(loss.value_network):
        return loss.value_network(TensorDict({"observation": obs}, obs.shape[:-1]))["state_value"].squeeze(-1)


def _spy_samples(monkeypatch, actor):
    seen = []
    original = actor.sample

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        seen.append((out.detach().clone(), kwargs.get("num_samples"), exploration_type()))
        return out

    monkeypatch.setattr(actor, "sample", spy)
    return seen


# --- the loss: contract ----------------------------------------------------------------------


def test_forward_keys_finite_values_and_no_iql_actor_path(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("IQLLoss.actor_loss (log_prob / entropy) must not run")

    monkeypatch.setattr(IQLLoss, "actor_loss", forbidden)
    loss_fn = make_loss()
    td = transitions()
    keys_before = set(td.keys(True, True))
    out = loss_fn(td)
    assert sorted(out.keys()) == sorted(OUT_KEYS) and loss_fn.out_keys == OUT_KEYS
    assert set(td.keys(True, True)) == keys_before | {"td_error"}  # no "_log_prob", only the priority
    assert td["td_error"].shape == (16,) and (td["td_error"] >= 0).all()
    for key in OUT_KEYS:
        assert out[key].shape == (), key
        if key in ("lambda_max", "contraction_violation"):
            assert torch.isnan(out[key]), key  # coefficient 0: no contraction term
        else:
            assert torch.isfinite(out[key]), key
    for key in ("loss_actor", "loss_qvalue", "loss_value"):
        assert out[key].requires_grad, key
    for key in OUT_KEYS[3:]:
        assert not out[key].requires_grad, key
    assert out["loss_contraction"] == 0
    torch.testing.assert_close(out["loss_actor"].detach(), out["loss_diffusion"])
    assert set(loss_fn.in_keys) == {"observation", "action", ("next", "observation"), ("next", "reward"),
                                    ("next", "done"), ("next", "terminated")}
    assert not hasattr(loss_fn, "temperature")  # IQL's AWR temperature has no meaning here


def test_value_loss_is_the_expectile_regression_and_qvalue_loss_the_iql_td_error():
    loss_fn = make_loss(expectile=0.8)
    loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    td = transitions()
    with torch.no_grad():  # targets differ from the online critic
        for p in loss_fn.target_qvalue_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    loss_v, meta_v = loss_fn.value_loss(td.clone())
    u = q_of(loss_fn, loss_fn.target_qvalue_network_params, td["observation"], td["action"]).min(0).values \
        - v_of(loss_fn, td["observation"])
    assert (u > 0).any() and (u < 0).any()  # both branches of the asymmetric weight are exercised
    expected = (torch.abs(0.8 - (u < 0).float()) * u.pow(2)).mean()
    torch.testing.assert_close(loss_v, expected)
    torch.testing.assert_close(meta_v["state_value"], v_of(loss_fn, td["observation"]).mean())
    # critic: y = r + gamma (1 - terminated) V(s'), summed over the ensemble, MSE
    loss_q, meta_q = loss_fn.qvalue_loss(td.clone())
    not_term = (~td["next", "terminated"]).float().squeeze(-1)
    y = td["next", "reward"].squeeze(-1) + 0.9 * not_term * v_of(loss_fn, td["next", "observation"])
    q = q_of(loss_fn, loss_fn.qvalue_network_params, td["observation"], td["action"])
    torch.testing.assert_close(loss_q, (q - y).pow(2).sum(0).mean())
    torch.testing.assert_close(meta_q["td_error"], (q - y).pow(2))
    torch.testing.assert_close(meta_q["state_action_value"], q.mean())


def test_each_loss_reaches_only_its_own_network():
    loss_fn = make_loss(contraction=dict(coef=0.1, type="frobenius"))
    out = loss_fn(transitions())
    groups = {"actor": loss_fn.actor_network_params, "qvalue": loss_fn.qvalue_network_params,
              "value": loss_fn.value_network_params}
    params = {name: [p for p in g.values(True, True) if p.requires_grad] for name, g in groups.items()}
    for loss_name, own in (("loss_actor", "actor"), ("loss_qvalue", "qvalue"), ("loss_value", "value")):
        for name, plist in params.items():
            grads = torch.autograd.grad(out[loss_name], plist, retain_graph=True, allow_unused=True)
            reached = any(g is not None and g.abs().sum() > 0 for g in grads)
            assert reached == (name == own), (loss_name, name)
    for target in (loss_fn.target_actor_network_params, loss_fn.target_qvalue_network_params):
        assert not any(p.requires_grad for p in target.values(True, True))


def test_actor_loss_is_dbc_with_the_same_draws(monkeypatch):
    loss_fn = make_loss(contraction=dict(coef=0.5, type="frobenius", batch_size=8))
    dbc = DBCLoss(loss_fn.actor_network, contraction=dict(coef=0.5, type="frobenius", batch_size=8))
    td = transitions()
    torch.manual_seed(7)
    out = loss_fn(td.clone())
    torch.manual_seed(7)
    ref = dbc(td.clone())
    torch.testing.assert_close(out["loss_diffusion"], ref["loss_diffusion"])
    torch.testing.assert_close(out["loss_contraction"], ref["loss_contraction"])
    torch.testing.assert_close(out["lambda_max"], ref["lambda_max"])
    torch.testing.assert_close(out["loss_actor"], ref["loss_diffusion"] + ref["loss_contraction"])
    assert out["loss_contraction"] > 0 and torch.isfinite(out["lambda_max"])


def test_contraction_term_runs_only_when_the_coefficient_is_positive(monkeypatch):
    import torchrl_cdp.objectives.common as common  # where IDQLLoss's actor loss looks it up

    calls = []
    original = common.contraction_term

    def spy(*args, **kwargs):
        calls.append(args[-1].coef)
        return original(*args, **kwargs)

    monkeypatch.setattr(common, "contraction_term", spy)
    td = transitions()
    out0 = make_loss(contraction=dict(coef=0.0))(td.clone())
    assert calls == [] and torch.isnan(out0["lambda_max"]) and out0["loss_contraction"] == 0
    out1 = make_loss(contraction=dict(coef=0.2))(td.clone())  # default contraction type
    assert calls == [0.2] and torch.isfinite(out1["lambda_max"]) and torch.isfinite(out1["contraction_violation"])
    torch.testing.assert_close(out1["loss_contraction"], 0.2 * out1["contraction_violation"])


def test_soft_update_moves_the_ema_actor_and_the_target_critic_only():
    loss_fn = make_loss()
    assert "target_value_network_params" not in dict(loss_fn.named_children())  # IQL: no target V
    updater = SoftUpdate(loss_fn, tau=0.25)
    pairs = {"actor": (loss_fn.actor_network_params, loss_fn.target_actor_network_params),
             "qvalue": (loss_fn.qvalue_network_params, loss_fn.target_qvalue_network_params)}
    old_targets = {name: target.clone() for name, (_, target) in pairs.items()}
    with torch.no_grad():
        for source, _ in pairs.values():
            for p in source.values(True, True):
                if p.requires_grad:
                    p.add_(1.0)
    updater.step()
    for name, (source, target) in pairs.items():
        for key, p in source.items(True, True):
            if p.requires_grad:
                expected = 0.75 * old_targets[name].get(key) + 0.25 * p.detach()
                torch.testing.assert_close(target.get(key), expected, msg=f"{name} {key}")
    # the loss state (EMA actor included) survives a state_dict round trip
    other = make_loss(seed=5)
    other.load_state_dict(loss_fn.state_dict())
    for key, value in loss_fn.target_actor_network_params.items(True, True):
        torch.testing.assert_close(other.target_actor_network_params.get(key), value)


def test_reductions_priority_key_and_keyword_dispatch():
    td = transitions()
    torch.manual_seed(1)
    mean = make_loss()(td.clone())
    torch.manual_seed(1)
    none = make_loss(reduction="none")(td.clone())
    torch.manual_seed(1)
    total = make_loss(reduction="sum")(td.clone())
    for key in ("loss_actor", "loss_qvalue", "loss_value"):
        assert none[key].shape == (16,), key
        torch.testing.assert_close(none[key].mean(), mean[key])
        torch.testing.assert_close(total[key], 16 * mean[key])
    loss_fn = make_loss()
    loss_fn.set_keys(priority="prio")
    loss_fn(td)
    assert td["prio"].shape == (16,) and "td_error" not in td.keys()
    ref_fn = make_loss()
    torch.manual_seed(3)
    out = ref_fn(observation=td["observation"], action=td["action"], next_observation=td["next", "observation"],
                 next_reward=td["next", "reward"], next_done=td["next", "done"],
                 next_terminated=td["next", "terminated"])
    assert isinstance(out, tuple) and len(out) == len(OUT_KEYS)
    torch.manual_seed(3)
    ref = ref_fn(td.clone())
    for value, key in zip(out, OUT_KEYS):
        torch.testing.assert_close(value, ref[key], equal_nan=True)


def test_seeded_training_lowers_the_diffusion_and_value_losses():
    torch.manual_seed(0)
    data = transitions(n=256, seed=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=64)
    rb.extend(data)
    loss_fn = make_loss(expectile=0.7)
    loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=0.5)
    updater = SoftUpdate(loss_fn, tau=0.05)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    value_params = loss_fn.value_network_params
    initial_value = value_params.data.clone()

    def full_losses():
        torch.manual_seed(123)
        with torch.no_grad():
            out = loss_fn(data.clone())
        return out["loss_diffusion"].item(), out["loss_value"].item()

    diff_before, _ = full_losses()
    for _ in range(150):
        out = loss_fn(rb.sample())
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]).backward()
        optim.step()
        updater.step()
    diff_after, value_after = full_losses()
    # the value loss of the initial V against the same (final) target critic: V has fitted its expectile
    trained_value = value_params.data.clone()
    value_params.data.update_(initial_value)
    _, value_before = full_losses()
    value_params.data.update_(trained_value)
    print(f"diffusion {diff_before:.4f} -> {diff_after:.4f}, value {value_before:.4f} -> {value_after:.4f}")
    assert diff_after < 0.5 * diff_before, (diff_before, diff_after)
    assert value_after < 0.1 * value_before, (value_before, value_after)


# --- the loss: bad input ---------------------------------------------------------------------


def test_bad_constructor_arguments():
    actor = make_actor()
    q = make_qvalue_network(OBS, ACT, hidden_dim=8)
    v = make_value_network(OBS, hidden_dim=8)
    for expectile in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=re.escape(f"expectile must be in (0, 1), got {expectile}")):
            IDQLLoss(actor, q, v, expectile=expectile)
    with pytest.raises(TypeError, match="actor_network must be a ContractiveDiffusionActor .*Linear"):
        IDQLLoss(torch.nn.Linear(3, 2), q, v)
    with pytest.raises(TypeError, match="needs a value_network"):
        IDQLLoss(actor, q, None)
    with pytest.raises(ValueError, match="loss_function must be one of"):
        IDQLLoss(actor, q, v, loss_function="huber")
    with pytest.raises(ValueError, match="reduction must be one of"):
        IDQLLoss(actor, q, v, reduction="max")
    with pytest.raises(ValueError, match="num_qvalue_nets must be an int >= 1, got 0"):
        IDQLLoss(actor, q, v, num_qvalue_nets=0)
    with pytest.raises(ValueError, match=r"qvalue_network takes actions of size 3 but the actor's .* shape \(2,\)"):
        IDQLLoss(actor, make_qvalue_network(OBS, ACT + 1, hidden_dim=8), v)
    with pytest.raises(ValueError, match="contraction coef must be >= 0"):
        IDQLLoss(actor, q, v, contraction=dict(coef=-1.0))
    with pytest.raises(ValueError, match="unknown contraction type 'lipschitz'"):
        IDQLLoss(actor, q, v, contraction=dict(type="lipschitz"))


def test_set_keys_renames_the_action_and_a_critic_reading_other_keys_is_refused():
    actor = make_actor()
    torch.manual_seed(1)
    loss_fn = IDQLLoss(actor, make_qvalue_network(OBS, ACT, hidden_dim=8, in_keys=["observation", "act"]),
                       make_value_network(OBS, hidden_dim=8))
    loss_fn.set_keys(action="act")
    td = transitions()
    td.rename_key_("action", "act")
    out = loss_fn(td)
    assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    other = IDQLLoss(actor, make_qvalue_network(OBS, ACT, hidden_dim=8, in_keys=["obs", "action"]),
                     make_value_network(OBS, hidden_dim=8))
    td = transitions()
    td["obs"] = td["observation"]
    with pytest.raises(ValueError, match=r"qvalue_network reads \['obs'\], which the actor"):
        other(td)


@pytest.mark.parametrize("key", ["observation", "action", ("next", "observation"), ("next", "reward"),
                                 ("next", "done"), ("next", "terminated")])
def test_missing_keys_raise_key_error_naming_them(key):
    with pytest.raises(KeyError, match=re.escape(f"expected key {key!r}")):
        make_loss()(transitions().exclude(key))


def test_bad_transitions_raise_value_errors():
    td = transitions()
    bad = td.clone()
    bad["action"] = torch.zeros(16, ACT + 1)
    with pytest.raises(ValueError, match=r"'action' must end with the actor's action shape \(2,\), got \(16, 3\)"):
        make_loss()(bad)
    bad = td.clone()
    bad["next", "reward"] = torch.zeros(16)
    with pytest.raises(ValueError, match=r"reward'\) must have shape \[16, 1\]"):
        make_loss().qvalue_loss(bad)
    bad = td.clone()
    bad["next", "terminated"] = torch.zeros(16, 1)
    with pytest.raises(ValueError, match="must be torch.bool"):
        make_loss().qvalue_loss(bad)
    bad = td.clone()
    bad["next", "reward"][0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        make_loss().qvalue_loss(bad)


# --- value network ---------------------------------------------------------------------------


def test_make_value_network_is_the_iql_relu_mlp():
    v = make_value_network(OBS)
    assert v.in_keys == ["observation"] and v.out_keys == ["state_value"]
    linears = [m for m in v.module.mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(OBS, 256), (256, 256), (256, 1)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in v.module.mlp) == 2
    assert v(TensorDict({"observation": torch.randn(4, 5, OBS)}, [4, 5]))["state_value"].shape == (4, 5, 1)
    with pytest.raises(ValueError, match=r"observation must end with shape \(3,\), got \(4, 2\)"):
        v(TensorDict({"observation": torch.randn(4, 2)}, [4]))
    for bad in ({"obs_dim": 0}, {"obs_dim": 3, "num_layers": 0}, {"obs_dim": 3, "hidden_dim": 0}):
        with pytest.raises(ValueError, match="must be"):
            ValueMLP(**bad)


# --- selection actor -------------------------------------------------------------------------


def test_selection_probabilities_on_a_crafted_case():
    adv = torch.tensor([[1.0, -2.0, 0.0, -1e-3], [-1.0, -1.0, -1.0, 3.0]])
    w = torch.tensor([[0.8, 0.2, 0.8, 0.2], [0.2, 0.2, 0.2, 0.8]])  # |tau - 1(A < 0)|, tau = 0.8
    torch.testing.assert_close(selection_probabilities(adv, "expectile", expectile=0.8), w / w.sum(-1, keepdim=True))
    e = torch.exp(2.0 * adv)
    torch.testing.assert_close(selection_probabilities(adv, "softmax", temperature=2.0), e / e.sum(-1, keepdim=True))
    torch.testing.assert_close(selection_probabilities(adv, "greedy"),
                               torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="weighting must be one of"):
        selection_probabilities(adv, "boltzmann")


def test_selection_actor_from_loss_shapes_bounds_and_parameters():
    loss_fn = make_loss(expectile=0.9)
    SoftUpdate(loss_fn, tau=0.5).step()
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=8)
    assert isinstance(policy, QSelectionActor)
    assert policy.actor_params is loss_fn.target_actor_network_params
    assert policy.qvalue_params is loss_fn.target_qvalue_network_params
    assert policy.value_params is loss_fn.value_network_params
    assert policy.expectile == 0.9 and policy.weighting == "expectile"
    online = IDQLSelectionActor.from_loss(loss_fn, use_target=False, expectile=0.6)
    assert online.actor_params is loss_fn.actor_network_params and online.expectile == 0.6
    assert policy.in_keys == ["observation"] and policy.out_keys == ["action"]
    for shape in ((6,), (2, 3), ()):
        td = TensorDict({"observation": 3 * torch.randn(*shape, OBS)}, shape)
        action = policy(td)["action"]
        assert action.shape == (*shape, ACT) and (action.abs() <= 1.0).all() and torch.isfinite(action).all()
    with pytest.raises(KeyError, match="expected key 'observation'"):
        policy(TensorDict({"obs": torch.randn(6, OBS)}, [6]))


@pytest.mark.parametrize("weighting,mode", [("greedy", ExplorationType.RANDOM),
                                            ("expectile", ExplorationType.DETERMINISTIC),
                                            ("softmax", ExplorationType.MODE)])
def test_greedy_choice_is_the_argmax_of_min_q(monkeypatch, weighting, mode):
    loss_fn = make_loss()
    SoftUpdate(loss_fn, tau=0.5).step()
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=8, weighting=weighting)
    seen = _spy_samples(monkeypatch, policy.actor)
    obs = torch.randn(6, OBS)
    with set_exploration_type(mode):
        out = policy(TensorDict({"observation": obs}, [6]))
    (candidates, num_samples, sample_mode), = seen
    assert num_samples == 8 and sample_mode == ExplorationType.RANDOM  # candidates always from random latents
    q = q_of(loss_fn, loss_fn.target_qvalue_network_params, obs.unsqueeze(1).expand(6, 8, OBS), candidates)
    best = candidates[torch.arange(6), q.min(0).values.argmax(-1)]
    torch.testing.assert_close(out["action"], best)


@pytest.mark.parametrize("weighting", ["expectile", "softmax"])
def test_random_choice_follows_the_advantage_weights(monkeypatch, weighting):
    """Many copies of one state, crafted advantages: the picks' frequencies match the weights."""
    loss_fn = make_loss()
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=4, weighting=weighting, expectile=0.8,
                                          temperature=1.5)
    n, values = 6000, torch.tensor([-0.3, -0.1, 0.1, 0.3])  # candidate k is the action (values[k], values[k])
    monkeypatch.setattr(policy.actor, "sample", lambda obs, num_samples: values.view(1, 4, 1).expand(n, 4, ACT))
    crafted = torch.tensor([0.5, -1.0, 2.0, -0.2])
    monkeypatch.setattr(policy, "advantages", lambda td, cand: (crafted.expand(cand.shape[:-1]),
                                                                crafted.expand(cand.shape[:-1])))
    torch.manual_seed(0)
    out = policy(TensorDict({"observation": torch.zeros(n, OBS)}, [n]))["action"]
    picked = (out[:, :1] - values).abs().argmin(-1)
    freq = torch.bincount(picked, minlength=4).float() / n
    expected = selection_probabilities(crafted, weighting, expectile=0.8, temperature=1.5)
    assert (freq - expected).abs().max() < 0.03, (freq, expected)


def test_advantage_is_min_q_minus_state_value():
    loss_fn = make_loss()
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=5)
    obs = torch.randn(4, OBS)
    candidates = torch.rand(4, 5, ACT) * 2 - 1
    q, adv = policy.advantages(TensorDict({"observation": obs}, [4]), candidates)
    q_ref = q_of(loss_fn, loss_fn.target_qvalue_network_params, obs.unsqueeze(1).expand(4, 5, OBS), candidates)
    torch.testing.assert_close(q, q_ref.min(0).values)
    torch.testing.assert_close(adv, q - v_of(loss_fn, obs).unsqueeze(-1))


def test_single_q_network_loss_and_policy():
    loss_fn = make_loss(num_qvalue_nets=1)
    out = loss_fn(transitions())
    assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_value"])
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=4)
    assert policy.qvalue_params.batch_size == (1,)  # an ensemble of one that still follows the loss
    key = next(iter(loss_fn.target_qvalue_network_params.keys(True, True)))
    with torch.no_grad():
        loss_fn.target_qvalue_network_params.get(key).add_(1.0)
    torch.testing.assert_close(policy.qvalue_params.get(key)[0], loss_fn.target_qvalue_network_params.get(key))
    assert policy(TensorDict({"observation": torch.randn(3, OBS)}, [3]))["action"].shape == (3, ACT)


def test_selection_actor_bad_arguments():
    actor = make_actor()
    q = make_qvalue_network(OBS, ACT, hidden_dim=8)
    v = make_value_network(OBS, hidden_dim=8)
    with pytest.raises(ValueError, match=r"weighting must be one of \['expectile', 'softmax', 'greedy'\]"):
        IDQLSelectionActor(actor, q, v, weighting="awr")
    with pytest.raises(ValueError, match="expectile must be in"):
        IDQLSelectionActor(actor, q, v, expectile=1.0)
    for temperature in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
            IDQLSelectionActor(actor, q, v, temperature=temperature)
    with pytest.raises(ValueError, match="num_candidates must be >= 1"):
        IDQLSelectionActor(actor, q, v, num_candidates=0)
    with pytest.raises(TypeError, match="value_network must be a TensorDict module"):
        IDQLSelectionActor(actor, q, torch.nn.Linear(OBS, 1))


def test_selection_actor_in_env_rollout():
    pytest.importorskip("gymnasium")
    from torchrl.envs import GymEnv

    try:
        env = GymEnv("Pendulum-v1")
    except Exception as err:  # pragma: no cover - depends on the gymnasium install
        pytest.skip(f"Pendulum-v1 unavailable: {err}")
    env.set_seed(0)
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(1, 3, num_steps=2, spec=env.action_spec, denoiser_kwargs={"hidden_dim": 8})
    loss_fn = IDQLLoss(actor, make_qvalue_network(3, 1, hidden_dim=8), make_value_network(3, hidden_dim=8))
    policy = IDQLSelectionActor.from_loss(loss_fn, num_candidates=4)
    rollout = env.rollout(5, policy=policy)
    assert rollout["action"].shape == (5, 1) and (rollout["action"].abs() <= 2.0).all()
    env.close()


@pytest.mark.parametrize("module", ["torchrl_cdp.objectives.idql", "torchrl_cdp.modules.idql"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
