"""ContractiveDiffusionActor and EMA: TorchRL conformance and the diffusion pieces the losses use."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp import EMA, ContractiveDiffusionActor
from torchrl_cdp.diffusion import SAMPLERS, SamplerTrajectory
from torchrl_cdp.modules.actor import PREDICTIONS




SMALL = {"hidden_dim": 32}


def make_actor(action_dim=2, obs_dim=3, seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("num_steps", 4)
    kwargs.setdefault("denoiser_kwargs", SMALL)
    return ContractiveDiffusionActor(action_dim, obs_dim, **kwargs)


def obs_batch(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


# --- TensorDict forward ---------------------------------------------------------------------

@pytest.mark.parametrize("batch", [(5,), (2, 3)])
def test_forward_writes_action(batch):
    actor = make_actor()
    td = TensorDict({"observation": obs_batch(*batch, 3)}, batch_size=batch)
    out = actor(td)
    assert out is td
    assert td["action"].shape == (*batch, 2)
    assert torch.isfinite(td["action"]).all()
    assert actor.in_keys == ["observation"] and actor.out_keys == ["action"]


def test_forward_unbatched_tensordict():
    actor = make_actor()
    td = actor(TensorDict({"observation": obs_batch(3)}, batch_size=[]))
    assert td["action"].shape == (2,)


def test_custom_keys():
    actor = make_actor(in_keys=[("agent", "obs")], out_keys=[("agent", "act")])
    td = TensorDict({"agent": {"obs": obs_batch(4, 3)}}, batch_size=[4])
    actor(td)
    assert td["agent", "act"].shape == (4, 2)
    assert "action" not in td.keys()
    with pytest.raises(ValueError, match="one in_key and one out_key"):
        make_actor(in_keys=["a", "b"])


def test_missing_observation_key_names_it():
    actor = make_actor(in_keys=["state"])
    with pytest.raises(KeyError, match="'state'"):
        actor(TensorDict({"observation": obs_batch(4, 3)}, batch_size=[4]))


def test_wrong_observation_shape():
    actor = make_actor()
    with pytest.raises(ValueError, match=r"observation must end with shape \(3,\), got \(4, 5\)"):
        actor(TensorDict({"observation": obs_batch(4, 5)}, batch_size=[4]))
    with pytest.raises(ValueError, match="floating-point"):
        actor.sample(torch.ones(4, 3, dtype=torch.long))


def test_unconditional_actor_forward():
    actor = make_actor(obs_dim=0)
    td = actor(TensorDict({}, batch_size=[6]))
    assert td["action"].shape == (6, 2)
    assert td["action"].std(0).min() > 0  # six independent draws, not one broadcast
    assert actor.sample(None, num_samples=5).shape == (5, 2)


def test_in_tensordict_sequential():
    actor = make_actor()
    encoder = TensorDictModule(nn.Linear(7, 3), in_keys=["pixels"], out_keys=["observation"])
    policy = TensorDictSequential(encoder, actor)
    td = policy(TensorDict({"pixels": obs_batch(4, 7)}, batch_size=[4]))
    assert td["action"].shape == (4, 2)
    assert td["observation"].shape == (4, 3)


# --- bounds ----------------------------------------------------------------------------------

def test_bounded_spec_clips_actions():
    spec = Bounded(low=-0.2, high=0.3, shape=(2,))
    actor = make_actor(spec=spec)
    assert isinstance(actor.spec, Composite)
    torch.testing.assert_close(actor.action_low, torch.full((2,), -0.2))
    torch.testing.assert_close(actor.action_high, torch.full((2,), 0.3))
    td = actor(TensorDict({"observation": 10 * obs_batch(200, 3)}, batch_size=[200]))
    act = td["action"]
    assert (act >= -0.2).all() and (act <= 0.3).all()
    assert spec.is_in(act[0])
    # the initial noise alone is far outside the box: the bounds are active
    assert (act == -0.2).any() or (act == 0.3).any()


def test_per_dimension_bounds_and_clip_denoised():
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 0.5])
    actor = make_actor(action_low=low, action_high=high)
    cond, _ = actor.encode(obs_batch(64, 3))
    with torch.no_grad():
        act = actor.sample(obs_batch(64, 3), num_samples=4)
        x0 = actor.x0_fn(cond)(3 * torch.randn(64, 2), torch.full((64,), 0.5))
        raw = actor.x0_fn(cond, clip=False)(3 * torch.randn(64, 2), torch.full((64,), 0.5))
    assert (act >= low).all() and (act <= high).all()
    assert (x0 >= low).all() and (x0 <= high).all()
    assert ((raw < low) | (raw > high)).any()
    free = make_actor(action_low=low, action_high=high, clip_denoised=False)
    with torch.no_grad():
        unclipped = free.x0_fn(cond)(3 * torch.randn(64, 2), torch.full((64,), 0.5))
        final = free.sample(obs_batch(64, 3))
    assert ((unclipped < low) | (unclipped > high)).any()
    assert (final >= low).all() and (final <= high).all()  # the returned action is still clamped


# --- exploration ----------------------------------------------------------------------------

@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_deterministic_exploration_is_deterministic(solver):
    actor = make_actor(solver=solver)
    td = TensorDict({"observation": obs_batch(4, 3)}, batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a = actor(td.clone())["action"]
        b = actor(td.clone())["action"]
        zero = actor.sample(td["observation"], noise=torch.zeros(4, 2))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(a, zero, rtol=0, atol=0)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        c = actor(td.clone())["action"]
        d = actor(td.clone())["action"]
    assert (c - d).abs().max() > 1e-4
    assert (c - a).abs().max() > 1e-4


def test_initial_noise_modes_and_temperature():
    actor = make_actor(temperature=0.5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(actor.initial_noise((3, 2)), torch.zeros(3, 2))
    with set_exploration_type(ExplorationType.MODE):
        assert torch.equal(actor.initial_noise((3, 2)), torch.zeros(3, 2))
    big = actor.initial_noise((20000, 2), generator=torch.Generator().manual_seed(0))
    assert abs(big.std().item() - 0.5) < 0.01
    hot = actor.initial_noise((20000, 2), generator=torch.Generator().manual_seed(0), temperature=2.0)
    torch.testing.assert_close(hot, 4 * big)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_generator_makes_sampling_reproducible(solver):
    actor = make_actor(solver=solver)
    obs = obs_batch(4, 3)
    with torch.no_grad():
        a = actor.sample(obs, generator=torch.Generator().manual_seed(1))
        b = actor.sample(obs, generator=torch.Generator().manual_seed(1))
        c = actor.sample(obs, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-4


# --- sampling options -----------------------------------------------------------------------

def test_num_samples_candidates():
    actor = make_actor()
    with torch.no_grad():
        assert actor.sample(obs_batch(3, 3), num_samples=10).shape == (3, 10, 2)
        assert actor.sample(obs_batch(2, 5, 3), num_samples=4).shape == (2, 5, 4, 2)
        cands = actor.sample(obs_batch(1, 3).expand(2, 3), num_samples=50)
    # candidates of one state differ; the noise order is state-major
    assert cands[0].std(0).min() > 1e-3
    noise = torch.randn(2 * 3, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        grouped = actor.sample(obs_batch(2, 3), noise=noise, num_samples=3)
        single = actor.sample(obs_batch(2, 3)[:1], noise=noise[:3], num_samples=3)
    torch.testing.assert_close(grouped[0], single[0])


def test_noise_argument_validation():
    actor = make_actor()
    with pytest.raises(ValueError, match="noise holds 3 latents of size 2, expected 4"):
        actor.sample(obs_batch(4, 3), noise=torch.zeros(3, 2))


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
@pytest.mark.parametrize("schedule", ["linear", "cosine"])
@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_every_solver_schedule_and_prediction_runs(solver, schedule, prediction):
    actor = make_actor(solver=solver, schedule=schedule, prediction=prediction, action_low=-1.0, action_high=1.0)
    with torch.no_grad():
        act, traj = actor.sample(obs_batch(3, 3), return_trajectory=True)
    assert act.shape == (3, 2) and torch.isfinite(act).all()
    assert (act.abs() <= 1).all()
    assert isinstance(traj, SamplerTrajectory) and traj.xs.shape == (5, 3, 2)


@pytest.mark.parametrize("spacing", ["logsnr", "uniform"])
def test_time_spacing_and_num_steps_override(spacing):
    actor = make_actor(time_spacing=spacing)
    with torch.no_grad():
        _, traj = actor.sample(obs_batch(2, 3), num_steps=7, return_trajectory=True)
    torch.testing.assert_close(traj.ts, actor.schedule.time_grid(7, spacing=spacing))


def test_diffusion_x_extra_steps_change_the_result():
    obs, noise = obs_batch(4, 3), torch.randn(4, 2, generator=torch.Generator().manual_seed(0))
    plain, extra = make_actor(), make_actor(num_extra_steps=8)
    with torch.no_grad():
        a, b = plain.sample(obs, noise=noise), extra.sample(obs, noise=noise)
        # Diffusion-X repeats the data prediction at t_end on the solver's output
        x = a.clone()
        cond, _ = plain.encode(obs)
        for _ in range(8):
            x = plain.x0_fn(cond)(x, torch.full((4,), plain.schedule.t_eps))
    assert (a - b).abs().max() > 1e-6
    torch.testing.assert_close(b, x)


def test_constructor_validation():
    with pytest.raises(ValueError, match="prediction must be one of"):
        make_actor(prediction="velocity")
    with pytest.raises(ValueError, match="unknown solver 'rk4'"):
        make_actor(solver="rk4")
    with pytest.raises(ValueError, match="num_steps must be >= 1, got 0"):
        make_actor(num_steps=0)
    with pytest.raises(ValueError, match="action_dim must be a positive int"):
        make_actor(action_dim=0)
    with pytest.raises(ValueError, match="obs_dim is required"):
        ContractiveDiffusionActor(2)
    with pytest.raises(ValueError, match="unknown schedule"):
        make_actor(schedule="sigmoid")


def test_observation_encoder():
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(2, observation_encoder=nn.Linear(6, 5), num_steps=3, denoiser_kwargs=SMALL)
    assert actor.denoiser.cond_dim == 5
    td = actor(TensorDict({"observation": obs_batch(4, 6)}, batch_size=[4]))
    assert td["action"].shape == (4, 2)


# --- the pieces the losses use ---------------------------------------------------------------

def test_add_noise_matches_forward_process():
    actor = make_actor(schedule="cosine")
    gen = torch.Generator().manual_seed(0)
    a, eps = torch.randn(6, 2, generator=gen), torch.randn(6, 2, generator=gen)
    t = torch.rand(6, generator=gen) * 0.9 + 0.05
    noisy, out_eps = actor.add_noise(a, t, eps)
    alpha, sigma = actor.schedule.alpha(t)[:, None], actor.schedule.sigma(t)[:, None]
    torch.testing.assert_close(noisy, alpha * a + sigma * eps)
    assert out_eps is eps
    # scalar time, and fresh noise when none is given
    noisy, drawn = actor.add_noise(a, 0.3)
    ts = torch.tensor(0.3)
    torch.testing.assert_close(noisy, actor.schedule.alpha(ts) * a + actor.schedule.sigma(ts) * drawn)
    assert drawn.std() > 0.3
    # action chunks: one time per sample broadcasts over the chunk
    chunk, chunk_eps = torch.randn(6, 4, 3, generator=gen), torch.randn(6, 4, 3, generator=gen)
    noisy, _ = actor.add_noise(chunk, t, chunk_eps)
    torch.testing.assert_close(noisy, alpha[:, :, None] * chunk + sigma[:, :, None] * chunk_eps)


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_predict_noise_and_denoise_consistent(prediction):
    actor = make_actor(prediction=prediction, schedule="linear")
    gen = torch.Generator().manual_seed(0)
    obs, a_t = obs_batch(5, 3), torch.randn(5, 2, generator=gen)
    t = torch.rand(5, generator=gen) * 0.9 + 0.05
    with torch.no_grad():
        eps = actor.predict_noise(a_t, t, obs)
        x0 = actor.denoise(a_t, t, obs)
        raw = actor.model_output(a_t, t, obs)
    alpha, sigma = actor.schedule.alpha(t)[:, None], actor.schedule.sigma(t)[:, None]
    torch.testing.assert_close(x0, (a_t - sigma * eps) / alpha, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(raw, eps if prediction == "epsilon" else x0)
    # a scalar time means the same time for every sample
    with torch.no_grad():
        torch.testing.assert_close(actor.denoise(a_t, 0.4, obs), actor.denoise(a_t, torch.full((5,), 0.4), obs))


def test_action_chunks():
    spec = Bounded(low=-1.0, high=1.0, shape=(4, 3))
    actor = make_actor(action_dim=(4, 3), spec=spec)
    assert actor.action_shape == (4, 3) and actor.action_numel == 12
    assert actor.denoiser.action_dim == 12
    assert actor.action_low.shape == (12,)
    td = actor(TensorDict({"observation": obs_batch(5, 3)}, batch_size=[5]))
    assert td["action"].shape == (5, 4, 3)
    assert (td["action"].abs() <= 1).all()
    with torch.no_grad():
        assert actor.sample(obs_batch(5, 3), num_samples=2).shape == (5, 2, 4, 3)
        chunk = torch.randn(5, 4, 3)
        assert actor.predict_noise(chunk, torch.full((5,), 0.5), obs_batch(5, 3)).shape == (5, 4, 3)
    with pytest.raises(ValueError, match=r"action must end with shape \(4, 3\), got \(5, 12\)"):
        actor.denoise(torch.randn(5, 12), 0.5, obs_batch(5, 3))


def test_obs_shape_tuple_is_flattened():
    actor = make_actor(obs_dim=(2, 3))
    td = actor(TensorDict({"observation": obs_batch(4, 2, 3)}, batch_size=[4]))
    assert td["action"].shape == (4, 2)
    assert actor.denoiser.cond_dim == 6


# --- EMA -------------------------------------------------------------------------------------

def test_ema_moves_towards_source_with_decay():
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    ema = EMA(net, decay=0.9)
    start = net.weight.detach().clone()
    torch.testing.assert_close(ema.module.weight, start)
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update()
    torch.testing.assert_close(ema.module.weight, start + 0.1)
    ema.update()  # again: 0.9 * (start + 0.1) + 0.1 * (start + 1)
    torch.testing.assert_close(ema.module.weight, start + 0.19)
    assert int(ema.num_updates) == 2
    # the copy is frozen and not the source
    assert all(not p.requires_grad for p in ema.module.parameters())
    assert all(p.requires_grad for p in net.parameters())
    assert ema.module.weight.data_ptr() != net.weight.data_ptr()
    assert not any(p is q for p in ema.parameters() for q in net.parameters())
    x = torch.randn(4, 3)
    torch.testing.assert_close(ema(x), ema.module(x))


def test_ema_update_after_and_every():
    torch.manual_seed(0)
    net = nn.Linear(2, 2, bias=False)
    ema = EMA(net, decay=0.5, update_after_step=2, update_every=2)
    w0 = net.weight.detach().clone()
    for step in range(6):
        with torch.no_grad():
            net.weight.copy_(w0 + step + 1)
        ema.update()
        if step == 1:  # warm-up: follows the source exactly
            torch.testing.assert_close(ema.module.weight, w0 + 2)
    # calls n = 2 (source w0+3) and n = 4 (source w0+5) average; n = 3 and 5 skip
    torch.testing.assert_close(ema.module.weight, w0 + 0.5 * (0.5 * 2 + 0.5 * 3) + 0.5 * 5)
    with pytest.raises(ValueError, match="decay"):
        EMA(net, decay=1.5)
    with pytest.raises(ValueError, match="update_every"):
        EMA(net, update_every=0)


def test_ema_of_actor_acts_and_round_trips_state_dict():
    actor = make_actor()
    ema = EMA(actor, decay=0.995)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.5)
    ema.update()
    for (name, p_ema), p_src in zip(ema.module.named_parameters(), actor.parameters()):
        assert (p_ema - p_src).abs().max() > 0.49, name
    td = ema.module(TensorDict({"observation": obs_batch(3, 3)}, batch_size=[3]))
    assert td["action"].shape == (3, 2)
    state = ema.state_dict()
    assert "num_updates" in state and any(k.startswith("module.") for k in state)
    other = EMA(make_actor(seed=1))
    other.load_state_dict(state)
    for p, q in zip(other.module.parameters(), ema.module.parameters()):
        torch.testing.assert_close(p, q)
    assert int(other.num_updates) == 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_actor_on_cuda():
    actor = make_actor(spec=Bounded(-1.0, 1.0, shape=(2,))).cuda()
    td = TensorDict({"observation": obs_batch(4, 3).cuda()}, batch_size=[4], device="cuda")
    with torch.no_grad():
        act = actor(td)["action"]
        cands = actor.sample(td["observation"], num_samples=8)
    assert act.device.type == "cuda" and act.shape == (4, 2) and (act.abs() <= 1).all()
    assert cands.shape == (4, 8, 2)
