"""BC-GMM (robomimic's Gaussian-mixture BC baseline): the actor, its mixture and TorchRL's BCLoss on it."""
import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import BCLoss

from torchrl_cdp import EMA
from torchrl_cdp.modules.gmm import LOW_NOISE_SCALE, GaussianMixture, make_gmm_actor
from torchrl_cdp.nn import MLPEncoder, ObservationEncoder

pytestmark = pytest.mark.filterwarnings("ignore:The name target_actor_network_params:UserWarning")


def gmm(action_shape=2, obs_dim=3, seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("hidden_dim", 32)
    return make_gmm_actor(action_shape, obs_dim, **kwargs)


def randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


# --- shapes and TorchRL conformance -----------------------------------------------------------

@pytest.mark.parametrize("action_shape, obs_kwargs, obs_shape", [
    ((2,), {"obs_dim": 3}, (3,)),                                  # one action, one step
    ((16, 7), {"obs_dim": 9, "obs_steps": 2}, (2, 9)),             # chunk, observation history
    ((4, 2), {"obs_dim": (1, 5)}, (1, 5)),                         # imitation buffer layout with one step
])
@pytest.mark.parametrize("batch", [(5,), (2, 3)])
@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_shapes(action_shape, obs_kwargs, obs_shape, batch, mode):
    actor = gmm(action_shape, **obs_kwargs)
    assert isinstance(actor, ProbabilisticActor)
    assert actor.in_keys == ["observation"]
    assert set(actor.out_keys) == {"logits", "loc", "scale", "action"}
    td = TensorDict({"observation": randn(*batch, *obs_shape)}, batch_size=batch)
    with set_exploration_type(mode):
        out = actor(td)
    assert out is td
    assert td["action"].shape == (*batch, *action_shape)
    assert td["logits"].shape == (*batch, 5)
    assert td["loc"].shape == td["scale"].shape == (*batch, 5, *action_shape)
    assert (td["scale"] >= 1e-4).all()
    dist = actor.get_dist(td)
    assert isinstance(dist, GaussianMixture)
    assert dist.batch_shape == batch and dist.event_shape == action_shape
    assert dist.log_prob(td["action"]).shape == batch      # one log-likelihood per whole chunk


def test_defaults_match_robomimic():
    actor = make_gmm_actor((16, 7), obs_dim=9, obs_steps=2)
    linears = [m for m in actor.head.mlp if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [1024, 1024, 5 * (2 * 16 * 7 + 1)]
    assert linears[0].in_features == 2 * 9
    assert actor.num_modes == 5 and actor.head.min_std == 1e-4 and actor.low_noise_eval
    spec = actor.spec["action"]
    assert isinstance(spec, Bounded) and spec.shape == (16, 7)
    assert (spec.space.low == -1).all() and (spec.space.high == 1).all()


def test_deterministic_is_mean_of_most_likely_component():
    actor = gmm((3, 2), obs_dim=4)
    td = TensorDict({"observation": randn(6, 4)}, [6])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(td)["action"]
    best = td["logits"].argmax(-1)
    assert torch.equal(action, td["loc"][torch.arange(6), best])
    # repeated calls agree; no exploration type set falls back on the same (TorchRL's default)
    assert torch.equal(actor(td.select("observation"))["action"], action)


# --- the mixture log-likelihood ---------------------------------------------------------------

def test_log_prob_matches_hand_computation():
    # 2 components over a (2, 2) chunk, batch of 3
    logits = torch.tensor([[0.3, -1.2], [2.0, 0.0], [-0.5, -0.5]])
    loc = randn(3, 2, 2, 2, seed=1).tanh()
    scale = torch.rand(3, 2, 2, 2, generator=torch.Generator().manual_seed(2)) + 0.2
    a = randn(3, 2, 2, seed=3) * 0.5
    dist = GaussianMixture(logits, loc, scale)
    expected = []
    for b in range(3):
        weights = [math.exp(v) for v in logits[b].tolist()]
        total = 0.0
        for k in range(2):
            density = 1.0
            for i in range(2):
                for j in range(2):
                    mu, s, x = loc[b, k, i, j].item(), scale[b, k, i, j].item(), a[b, i, j].item()
                    density *= math.exp(-0.5 * ((x - mu) / s) ** 2) / (s * math.sqrt(2 * math.pi))
            total += weights[k] / sum(weights) * density
        expected.append(math.log(total))
    torch.testing.assert_close(dist.log_prob(a), torch.tensor(expected), rtol=1e-5, atol=1e-5)


def test_one_mode_is_a_diagonal_gaussian():
    loc, scale, a = randn(4, 1, 3, seed=0), torch.full((4, 1, 3), 0.3), randn(4, 3, seed=1)
    dist = GaussianMixture(torch.zeros(4, 1), loc, scale)
    expected = torch.distributions.Normal(loc[:, 0], scale[:, 0]).log_prob(a).sum(-1)
    torch.testing.assert_close(dist.log_prob(a), expected)


def test_low_noise_sampling_keeps_log_prob():
    logits, loc, scale = torch.zeros(2, 3), randn(2, 3, 4, seed=0), torch.full((2, 3, 4), 0.5)
    plain, low = GaussianMixture(logits, loc, scale), GaussianMixture(logits, loc, scale, sample_scale=1e-4)
    a = randn(2, 4, seed=1)
    torch.testing.assert_close(low.log_prob(a), plain.log_prob(a))
    draws = low.sample((200,))                                     # [200, 2, 4]
    gap = (draws.unsqueeze(-2) - loc).abs().amax(-1).amin(-1)      # distance to the nearest mean
    assert draws.shape == (200, 2, 4) and gap.max() < 1e-3
    assert (plain.sample((200,)).unsqueeze(-2) - loc).abs().amax(-1).amin(-1).median() > 0.1


# --- BCLoss trains it by likelihood -----------------------------------------------------------

def test_bcloss_is_mean_nll_and_backpropagates():
    actor = gmm((4, 2), obs_dim=3, obs_steps=2)
    batch = TensorDict({"observation": randn(16, 2, 3), "action": torch.rand(16, 4, 2) * 2 - 1}, [16])
    loss_fn = BCLoss(actor)
    loss = loss_fn(batch.clone())["loss_bc"]
    nll = -actor.get_dist(batch.clone()).log_prob(batch["action"])
    torch.testing.assert_close(loss, nll.mean())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mse = ((actor(batch.exclude("action"))["action"] - batch["action"]) ** 2).mean()
    assert not torch.allclose(loss, mse)                           # the NLL path, not BCLoss's MSE fallback
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in loss_fn.parameters()]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def bimodal_batch(n, generator):
    """Observation-independent actions from two clusters, (0.6, 0.6) and (-0.6, -0.6), std 0.05."""
    obs = torch.randn(n, 3, generator=generator)
    sign = torch.where(torch.rand(n, 1, generator=generator) < 0.5, -1.0, 1.0)
    action = 0.6 * sign + 0.05 * torch.randn(n, 2, generator=generator)
    return TensorDict({"observation": obs, "action": action}, [n])


def train(actor, steps=250, seed=0):
    generator = torch.Generator().manual_seed(seed)
    loss_fn = BCLoss(actor)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss = loss_fn(bimodal_batch(256, generator))["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(loss.item())
    return losses


def test_bimodal_data_gets_both_modes():
    mixture = gmm(2, obs_dim=3, hidden_dim=64, num_layers=1)
    unimodal = gmm(2, obs_dim=3, hidden_dim=64, num_layers=1, num_modes=1)
    mix_losses, uni_losses = train(mixture), train(unimodal)
    first, last = sum(mix_losses[:10]) / 10, sum(mix_losses[-10:]) / 10
    assert last < first - 1.0
    # the unimodal Gaussian cannot fit two clusters: its NLL stays far above the mixture's
    assert sum(uni_losses[-10:]) / 10 > last + 1.0

    obs = TensorDict({"observation": randn(64, 3, seed=7)}, [64])
    td = mixture.train()(obs.clone())
    weights = td["logits"].softmax(-1)                             # [64, 5]
    near_pos = ((td["loc"] - 0.6).abs().amax(-1) < 0.15).float()
    near_neg = ((td["loc"] + 0.6).abs().amax(-1) < 0.15).float()
    assert ((weights * near_pos).sum(-1) > 0.3).all() and ((weights * near_neg).sum(-1) > 0.3).all()
    with set_exploration_type(ExplorationType.RANDOM):
        draws = torch.stack([mixture(obs.clone())["action"] for _ in range(8)]).reshape(-1, 2)
    pos = ((draws - 0.6).abs().amax(-1) < 0.2).float().mean()
    neg = ((draws + 0.6).abs().amax(-1) < 0.2).float().mean()
    assert 0.3 < pos < 0.7 and 0.3 < neg < 0.7 and pos + neg > 0.9
    # the unimodal policy's action falls between the clusters, where there is no data
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert unimodal(obs.clone())["action"].abs().max() < 0.3


# --- bounds, low-noise evaluation, train / eval -----------------------------------------------

@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
@pytest.mark.parametrize("training", [True, False])
def test_actions_in_bounds(mode, training):
    low, high = torch.tensor([-2.0, 0.0, -0.1]), torch.tensor([0.5, 3.0, 0.1])
    actor = gmm((4, 3), obs_dim=3, action_low=low, action_high=high, min_std=1.0).train(training)
    td = TensorDict({"observation": 3 * randn(256, 3)}, [256])
    with set_exploration_type(mode):
        action = actor(td)["action"]
    assert ((action >= low) & (action <= high)).all()
    assert ((td["loc"] >= low) & (td["loc"] <= high)).all()
    if mode is ExplorationType.RANDOM and training:                # the raw mixture does leave the box
        raw = actor.get_dist(td).sample()
        assert ((raw < low) | (raw > high)).any()


def test_low_noise_eval_follows_train_mode():
    td = TensorDict({"observation": randn(128, 3)}, [128])

    def gap(policy):  # distance of each RANDOM action to its nearest component mean
        with set_exploration_type(ExplorationType.RANDOM):
            out = policy(td.clone())
        return (out["action"].unsqueeze(-2) - out["loc"]).abs().amax(-1).amin(-1)

    actor = gmm(2, obs_dim=3, min_std=0.5)
    assert gap(actor).median() > 0.1                               # training: the learnt stds
    actor.eval()
    assert gap(actor).max() < 6 * LOW_NOISE_SCALE                  # eval: one component's mean
    ema = EMA(actor)                                               # a deep copy keeps the mode
    assert gap(ema.module).max() < 6 * LOW_NOISE_SCALE
    actor.train()
    assert gap(actor).median() > 0.1
    assert gap(ema.module.train()).median() > 0.1
    assert gap(gmm(2, obs_dim=3, min_std=0.5, low_noise_eval=False).eval()).median() > 0.1


def test_copy_and_state_dict_round_trip():
    actor = gmm((3, 2), obs_dim=4)
    clone = gmm((3, 2), obs_dim=4, seed=1)
    clone.load_state_dict(copy.deepcopy(actor.state_dict()))
    td = TensorDict({"observation": randn(5, 4)}, [5])
    assert torch.equal(actor(td.clone())["action"], clone(td.clone())["action"])


# --- observation encoders -----------------------------------------------------------------------

def test_lowdim_observation_encoder():
    torch.manual_seed(0)
    encoder = ObservationEncoder(5, (), obs_steps=2)
    actor = make_gmm_actor((4, 2), observation_encoder=encoder, obs_steps=2, hidden_dim=32)
    assert actor.in_keys == ["observation"]
    batch = TensorDict({"observation": randn(8, 2, 5), "action": torch.rand(8, 4, 2) * 2 - 1}, [8])
    assert actor(batch.exclude("action"))["action"].shape == (8, 4, 2)
    loss = BCLoss(actor)(batch)["loss_bc"]
    assert torch.isfinite(loss)


def test_mlp_encoder_gets_gradients():
    torch.manual_seed(0)
    encoder = MLPEncoder((2, 5), 16, hidden_dims=(32,))
    actor = make_gmm_actor(3, observation_encoder=encoder, hidden_dim=32)
    batch = TensorDict({"observation": randn(8, 2, 5), "action": torch.rand(8, 3) * 2 - 1}, [8])
    BCLoss(actor)(batch)["loss_bc"].backward()
    assert encoder.mlp[0].weight.grad is not None and encoder.mlp[0].weight.grad.abs().sum() > 0


def test_image_observation_encoder_reads_every_key():
    torch.manual_seed(0)
    encoder = ObservationEncoder(4, ("agentview_image",), obs_steps=2, image_size=32, crop_size=None,
                                 width=0.0625, image_features=8)
    actor = make_gmm_actor((2, 3), observation_encoder=encoder, hidden_dim=16).eval()
    assert actor.in_keys == ["observation", "agentview_image"]
    td = TensorDict({"observation": randn(3, 2, 4),
                     "agentview_image": torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8)}, [3])
    assert actor(td)["action"].shape == (3, 2, 3)
    with pytest.raises(KeyError, match="agentview_image"):
        actor(td.exclude("agentview_image"))


# --- evaluation env -----------------------------------------------------------------------------

def test_runs_in_a_torchrl_env():
    from torchrl.envs import GymEnv
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    actor = gmm(1, obs_dim=3, action_low=-2.0, action_high=2.0).eval()
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(5, actor)
    assert rollout["action"].shape == (5, 1)
    assert env.action_spec.is_in(rollout["action"])
    env.close()


# --- bad arguments ------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"num_modes": 0}, "num_modes"),
    ({"num_modes": 2.5}, "num_modes"),
    ({"min_std": 0.0}, "min_std"),
    ({"min_std": -1e-3}, "min_std"),
    ({"min_std": float("nan")}, "min_std"),
    ({"num_layers": -1}, "num_layers"),
    ({"obs_steps": 0}, "obs_steps"),
    ({"obs_dim": None}, "obs_dim is required"),
    ({"obs_dim": (3, 4), "obs_steps": 2}, "obs_steps"),
    ({"action_low": 1.0, "action_high": -1.0}, "action_low"),
    ({"action_low": -float("inf")}, "finite"),
    ({"action_low": torch.zeros(3)}, "broadcast"),
    ({"observation_encoder": MLPEncoder(3, 8)}, "not both"),
    ({"in_keys": ["observation", "goal"]}, "one observation key"),
])
def test_bad_arguments(kwargs, match):
    kwargs = {"obs_dim": 3, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_gmm_actor(2, **kwargs)


def test_encoder_obs_steps_mismatch():
    with pytest.raises(ValueError, match="obs_steps"):
        make_gmm_actor(2, observation_encoder=ObservationEncoder(5, (), obs_steps=2), obs_steps=3)


@pytest.mark.parametrize("observation, error, match", [
    (torch.randn(4, 5), ValueError, r"\[\*batch, 2, 3\]"),
    (torch.randn(4, 3), ValueError, r"\[\*batch, 2, 3\]"),
    (torch.randn(4, 2, 3, dtype=torch.float64), ValueError, "float64"),
    (torch.ones(4, 2, 3, dtype=torch.long), ValueError, "floating-point"),
])
def test_bad_observation_at_call_time(observation, error, match):
    actor = gmm(2, obs_dim=3, obs_steps=2)
    with pytest.raises(error, match=match):
        actor(TensorDict({"observation": observation}, [4]))


def test_missing_observation_key():
    actor = gmm(2, obs_dim=3)
    with pytest.raises(KeyError, match="observation"):
        actor(TensorDict({"obs": torch.randn(4, 3)}, [4]))


def test_bad_mixture_parameters():
    with pytest.raises(ValueError, match="same shape"):
        GaussianMixture(torch.zeros(2, 3), torch.zeros(2, 3, 4), torch.ones(2, 3, 5))
    with pytest.raises(ValueError, match="at least one event dim"):
        GaussianMixture(torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(2, 3))
    with pytest.raises(ValueError, match="sample_scale"):
        GaussianMixture(torch.zeros(2, 3), torch.zeros(2, 3, 1), torch.ones(2, 3, 1), sample_scale=0.0)


def test_docstring_examples():
    import doctest

    import torchrl_cdp.modules.gmm as module
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
