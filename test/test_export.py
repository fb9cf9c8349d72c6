"""Deployed policies: every actor kind the examples train, the file and folder layouts, hostile files."""
import dataclasses
import json
import math
import struct

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp import EMA, ContractiveDiffusionActor
from torchrl_cdp import export as export_module
from torchrl_cdp.checkpoint import CheckpointError, load_checkpoint, load_policy_entry, save_checkpoint
from torchrl_cdp.data import ActionNormalizer, ObservationNormStats
from torchrl_cdp.diffusion.schedules import CosineVPSchedule
from torchrl_cdp.export import (CONFIG_NAME, MODEL_NAME, NORMALIZATION_NAME, POLICY_FORMAT_VERSION, DeployedPolicy,
                                PolicyFileError, export_policy, load_policy, load_policy_config,
                                policy_entry)
from torchrl_cdp.modules.gmm import GaussianMixtureActor, make_gmm_actor
from torchrl_cdp.modules.policy_config import (DiffusionPolicyConfig, GMMPolicyConfig, MLPEncoderConfig, Normalization,
                                               ObservationEncoderConfig, PolicyConfigError, PolicyLimits, build_actor,
                                               build_encoder, policy_config_from_dict, with_normalization)

# --- the actors of the examples, small ------------------------------------------------------------

CAMERAS = ["agentview_image", "robot0_eye_in_hand_image"]
IMAGE = dict(image_size=[16, 16], crop_size=[12, 12], width=0.0625, num_keypoints=4, image_features=8)
DIT = {"d_model": 16, "num_layers": 1, "num_heads": 2}
UNET = {"down_dims": [8, 16], "kernel_size": 3, "n_groups": 4, "step_embed_dim": 8}
KINDS = {
    # offline RL (edp_cdp.py): Diffusion-QL's MLP, flat observation, one action
    "dql_mlp": DiffusionPolicyConfig(action_shape=[3], obs_shape=[5], denoiser_kwargs={"hidden_dim": 16,
                                     "num_layers": 2}, schedule={"name": "linear", "beta_max": 10.0},
                                     prediction="sample", num_steps=4, action_low=-1.0, action_high=1.0),
    # imitation (dbc_cdp.py): DBC's residual MLP over a chunk, observation history, Diffusion-X
    "residual_mlp": DiffusionPolicyConfig(action_shape=[4, 2], obs_shape=[2, 5], denoiser="residual_mlp",
                                          denoiser_kwargs={"hidden_dim": 16, "time_dim": 8}, num_steps=3,
                                          num_extra_steps=2, action_low=-1.0, action_high=1.0, action_steps=2),
    "dit": DiffusionPolicyConfig(action_shape=[4, 2], obs_shape=[2, 5], denoiser="dit", denoiser_kwargs=DIT,
                                 num_steps=3, action_low=-1.0, action_high=1.0, action_steps=2),
    # Diffusion Policy: UNet, cosine schedule, DDPM on a uniform grid
    "unet": DiffusionPolicyConfig(action_shape=[4, 2], obs_shape=[2, 5], denoiser="unet", denoiser_kwargs=UNET,
                                  schedule="cosine", solver="ddpm", time_spacing="uniform", num_steps=3,
                                  action_low=-1.0, action_high=1.0, action_steps=2),
    # obs=image: two cameras + proprioception through the ResNet encoders
    "image_dit": DiffusionPolicyConfig(action_shape=[4, 2], encoder=ObservationEncoderConfig(5, CAMERAS, **IMAGE),
                                       denoiser="dit", denoiser_kwargs=DIT, num_steps=3, action_low=-1.0,
                                       action_high=1.0, action_steps=2),
    # low-dim observation encoders
    "lowdim_encoder": DiffusionPolicyConfig(action_shape=[4, 2], encoder=ObservationEncoderConfig(5, [], obs_steps=2),
                                            denoiser="residual_mlp", denoiser_kwargs={"hidden_dim": 16},
                                            num_steps=3, action_low=-1.0, action_high=1.0),
    "mlp_encoder": DiffusionPolicyConfig(action_shape=[2], encoder=MLPEncoderConfig([2, 5], 8, [16]),
                                         denoiser_kwargs={"hidden_dim": 16}, num_steps=3, solver="ddim",
                                         action_low=-1.0, action_high=1.0),
    # BC-GMM, flat and with cameras
    "gmm": GMMPolicyConfig(action_shape=[3], obs_shape=[5], num_modes=3, hidden_dim=16),
    "image_gmm": GMMPolicyConfig(action_shape=[4, 2], encoder=ObservationEncoderConfig(5, CAMERAS, **IMAGE),
                                 num_modes=3, hidden_dim=16, action_steps=2),
}


def _actor(kind, seed=0):
    torch.manual_seed(seed)
    actor = build_actor(KINDS[kind]).eval()
    with torch.no_grad():  # DiT and UNet start at a zero output: move away from it
        for p in actor.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed)))
    return actor


def _raw_observation(policy, batch=(3,), seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for key, (shape, dtype) in policy.observation_spec.items():
        if dtype == "uint8":
            obs[key] = torch.randint(0, 256, (*batch, *shape), generator=g, dtype=torch.uint8)
        else:
            obs[key] = 3 * torch.randn(*batch, *shape, generator=g) + 1
    return obs


def _normalization(config):
    spec = config.observation_spec()
    key, (shape, _) = next((k, v) for k, v in spec.items() if v[1] == "float32")
    g = torch.Generator().manual_seed(1)
    stats = ObservationNormStats(mean=torch.randn(shape[-1], generator=g), std=torch.rand(shape[-1], generator=g) + .5)
    low = -torch.arange(1, 1 + config.action_shape[-1], dtype=torch.float32)
    return Normalization.from_stats(stats, (low, 2.0 - low), obs_key=key)


def _expected(actor, policy, obs, **kwargs):
    """What the actor gives on the normalised observation, mapped to raw actions by hand."""
    norm = policy.normalization
    inputs = {}
    for key, value in obs.items():
        stats = norm.observation.get(key)
        if stats is not None:
            value = (value - torch.tensor(stats.mean)) / (torch.tensor(stats.std) + stats.eps)
        inputs[key] = value
    td = TensorDict(inputs, batch_size=[next(iter(obs.values())).shape[0]])
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # DDPM: no per-step noise either
        if isinstance(actor, GaussianMixtureActor):
            action = actor(td)["action"]
        else:
            action = actor.sample(actor.read_observation(td), **kwargs)
    low, high = torch.tensor(norm.action.low), torch.tensor(norm.action.high)
    return low + (action + 1) / 2 * (high - low)


@pytest.mark.parametrize("layout", ["file", "directory", "checkpoint"])
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_round_trip_every_actor_kind(tmp_path, kind, layout):
    actor = _actor(kind)
    config = dataclasses.replace(KINDS[kind], normalization=_normalization(KINDS[kind]))
    before = DeployedPolicy(actor, normalization=config.normalization)
    if layout == "checkpoint":
        path = save_checkpoint(tmp_path / "ckpt.pt", {"step": 1}, policy=policy_entry(before))
        assert load_policy_config(path) == before.config
    else:
        path = export_policy(before, tmp_path / ("p.safetensors" if layout == "file" else "pretrained"))
    after = load_policy(path)
    assert after.config == before.config == dataclasses.replace(actor.config, normalization=config.normalization)
    assert type(after.actor) is type(actor) and after.kind == before.kind
    assert after.action_steps == config.action_steps and after.observation_spec == before.observation_spec
    for key, value in actor.state_dict().items():
        assert torch.equal(after.actor.state_dict()[key], value), key
    obs = _raw_observation(before)
    single = obs if len(obs) > 1 else next(iter(obs.values()))
    # deterministic mode: the zero latent (diffusion), the most likely mode's mean (GMM)
    got = after(single, deterministic=True)
    assert got.shape == (3, *config.action_shape)
    assert torch.equal(got, before(single, deterministic=True))
    noise = None if kind.endswith("gmm") else torch.zeros(3, math.prod(config.action_shape))
    torch.testing.assert_close(got, _expected(actor, before, obs, **({} if noise is None else {"noise": noise})))
    if noise is not None:  # fixed noise (and fixed per-step noise for DDPM)
        noise = torch.randn(6, math.prod(config.action_shape))
        seeded = lambda: torch.Generator().manual_seed(3)  # noqa: E731
        got = after(single, noise=noise, num_samples=2, generator=seeded())
        assert got.shape == (3, 2, *config.action_shape)
        assert torch.equal(got, before(single, noise=noise, num_samples=2, generator=seeded()))
    else:  # sampled modes with torch's global generator seeded
        torch.manual_seed(5)
        first = after(single, deterministic=False, num_samples=2)
        torch.manual_seed(5)
        assert torch.equal(first, before(single, deterministic=False, num_samples=2))
    # numpy in, float32 numpy out; one observation without a batch axis
    one = {k: v[0].numpy() for k, v in obs.items()}
    one = one if len(one) > 1 else next(iter(one.values()))
    out = after(one, deterministic=True)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == tuple(config.action_shape)
    np.testing.assert_allclose(out, got_first := after(single, deterministic=True)[0].numpy(), rtol=1e-5, atol=1e-5)
    assert got_first.shape == tuple(config.action_shape)


def test_folder_layout_is_lerobot_like(tmp_path):
    actor = _actor("image_dit")
    folder = export_policy(actor, tmp_path / "pretrained_model", **_normalization_kwargs(KINDS["image_dit"]))
    assert sorted(p.name for p in folder.iterdir()) == [CONFIG_NAME, MODEL_NAME, NORMALIZATION_NAME]
    config = json.loads((folder / CONFIG_NAME).read_text())
    assert config["type"] == "torchrl_cdp.diffusion" and config["policy"]["denoiser"] == "dit"
    assert config["policy"]["encoder"]["image_keys"] == CAMERAS
    assert config["policy"]["normalization"]["observation"] == {"observation": {"shape": [5], "eps": 1e-3}}
    assert set(load_file(str(folder / NORMALIZATION_NAME))) == {"observation.mean", "observation.std", "action.min",
                                                                 "action.max"}
    assert set(load_file(str(folder / MODEL_NAME))) == set(actor.state_dict())
    policy = DeployedPolicy.from_pretrained(folder)
    again = policy.save_pretrained(tmp_path / "again")
    assert (again / CONFIG_NAME).read_text() == (folder / CONFIG_NAME).read_text()


def _normalization_kwargs(config):
    norm = _normalization(config)
    return {"obs_stats": ObservationNormStats(mean=torch.tensor(norm.observation["observation"].mean),
                                              std=torch.tensor(norm.observation["observation"].std)),
            "action_scale": (norm.action.low, norm.action.high)}


def test_folder_layout_is_lerobot_like_kwargs(tmp_path):
    folder = export_policy(_actor("dit"), tmp_path / "pretrained_model", **_normalization_kwargs(KINDS["dit"]))
    assert sorted(p.name for p in folder.iterdir()) == [CONFIG_NAME, MODEL_NAME, NORMALIZATION_NAME]
    bare = export_policy(_actor("dit"), tmp_path / "bare")
    assert sorted(p.name for p in bare.iterdir()) == [CONFIG_NAME, MODEL_NAME]
    assert load_policy(bare).normalization.action is None


def test_config_is_the_source_of_truth():
    for kind, config in KINDS.items():
        actor = build_actor(config)
        described = actor.config
        assert described == config.validate(), kind
        assert policy_config_from_dict(json.loads(json.dumps(described.to_dict()))) == described
        assert type(actor).from_config(described.to_dict()).config == described
    # the live sampler settings are part of the description
    actor = build_actor(KINDS["dit"])
    actor.num_steps, actor.temperature = 7, 0.5
    assert (actor.config.num_steps, actor.config.temperature) == (7, 0.5)
    # an EMA copy keeps the description
    assert EMA(actor).module.config == actor.config
    # a constructor-built actor describes itself from its arguments, defaults filled in
    plain = ContractiveDiffusionActor(2, 3)
    assert plain.config.denoiser == "dql_mlp" and plain.config.denoiser_kwargs == {"hidden_dim": 256, "num_layers": 3,
                                                                                   "time_dim": 16}
    gmm = make_gmm_actor((4, 2), obs_dim=5, obs_steps=2, hidden_dim=8)
    assert gmm.config.obs_shape == [2, 5] and gmm.config.hidden_dim == 8 and gmm.config.obs_steps == 2


def test_with_normalization_attaches_statistics_to_a_built_actor(tmp_path):
    encoder = build_encoder(MLPEncoderConfig([2, 5], 8, [16]))
    actor = make_gmm_actor((4, 2), observation_encoder=encoder, hidden_dim=8)
    norm = _normalization(GMMPolicyConfig(action_shape=[4, 2], encoder=MLPEncoderConfig([2, 5], 8, [16])))
    with pytest.raises(PolicyConfigError, match="does not read"):
        with_normalization(actor, Normalization.from_stats(ObservationNormStats(mean=torch.zeros(5),
                                                                                std=torch.ones(5)), obs_key="state"))
    assert actor.config.normalization is None  # a refused call changes nothing
    with_normalization(actor, norm, action_steps=2)
    assert actor.config.normalization == norm and actor.config.action_steps == 2
    policy = load_policy(export_policy(actor, tmp_path / "gmm"))
    assert policy.normalization == norm and policy.action_steps == 2
    obs = torch.randn(3, 2, 5)
    assert torch.equal(policy(obs, deterministic=True), DeployedPolicy(actor.eval())(obs, deterministic=True))


def test_normalisation_applied_both_ways(tmp_path):
    actor = _actor("dql_mlp")
    stats = ObservationNormStats(mean=torch.randn(5), std=torch.rand(5) + 0.5)
    low, high = -torch.arange(1.0, 4.0), torch.full((3,), 3.0)
    policy = load_policy(export_policy(actor, tmp_path / "p.safetensors", obs_stats=stats, action_scale=(low, high)))
    raw_obs = torch.randn(4, 5) * 5 + 2
    noise = torch.randn(4, 3)
    expected = low + (actor.sample((raw_obs - stats.mean) / (stats.std + stats.eps), noise) + 1) / 2 * (high - low)
    torch.testing.assert_close(policy(raw_obs, noise=noise), expected, rtol=1e-6, atol=1e-6)
    actions = policy(raw_obs, num_samples=50)  # clipped to [-1, 1] by the actor, so within the raw bounds
    assert bool(((actions >= low - 1e-5) & (actions <= high + 1e-5)).all())
    torch.testing.assert_close(policy.action_low, low)
    torch.testing.assert_close(policy.action_high, high)


def test_action_normalizer_with_a_constant_dimension(tmp_path):
    actor = _actor("residual_mlp")  # chunks [4, 2]: per-dimension statistics broadcast over the chunk
    normalizer = ActionNormalizer(low=torch.tensor([-2.0, 0.5]), high=torch.tensor([2.0, 0.5]))
    policy = load_policy(export_policy(actor, tmp_path / "p", action_scale=normalizer))
    obs = torch.randn(3, 2, 5)
    noise = torch.randn(3, 8)
    torch.testing.assert_close(policy(obs, noise=noise), normalizer.unnormalize(actor.sample(obs, noise)))


def test_without_normalisation_is_the_actor(tmp_path):
    actor = _actor("dql_mlp")
    policy = load_policy(export_policy(actor, tmp_path / "p.safetensors"))
    obs, noise = torch.randn(3, 5), torch.randn(3, 3)
    assert torch.equal(policy(obs, noise=noise), actor.sample(obs, noise))
    torch.testing.assert_close(policy.action_low, -torch.ones(3))
    unbounded = ContractiveDiffusionActor(3, 5, num_steps=2)
    policy = load_policy(export_policy(unbounded, tmp_path / "u.safetensors"))
    assert policy.action_low is None and policy.actor.action_high is None


def test_multi_key_observations_checked(tmp_path):
    policy = load_policy(export_policy(_actor("image_dit"), tmp_path / "p"))
    assert policy.observation_shape == {"observation": (2, 5), "agentview_image": (2, 16, 16, 3),
                                        "robot0_eye_in_hand_image": (2, 16, 16, 3)}
    assert policy.in_keys == ["observation", *CAMERAS]
    obs = _raw_observation(policy, batch=(2,))
    td = policy(TensorDict(dict(obs), [2]), deterministic=True)
    assert torch.equal(td["action"], policy(obs, deterministic=True))
    with pytest.raises(KeyError, match=r"lacks \['robot0_eye_in_hand_image'\]"):
        policy({k: v for k, v in obs.items() if k != "robot0_eye_in_hand_image"})
    with pytest.raises(TypeError, match="pass a dict of arrays"):
        policy(obs["observation"])
    with pytest.raises(ValueError, match="uint8 images"):
        policy({**obs, "agentview_image": obs["agentview_image"].float()})
    with pytest.raises(ValueError, match="same batch shape"):
        policy({**obs, "agentview_image": obs["agentview_image"][:1]})
    with pytest.raises(ValueError, match=r"observation\['observation'\] holds NaN"):
        policy({**obs, "observation": torch.full((2, 2, 5), float("nan"))})
    assert policy({k: v[:0] for k, v in obs.items()}).shape == (0, 4, 2)


def test_numpy_single_batch_and_samples(tmp_path):
    policy = load_policy(export_policy(_actor("dql_mlp"), tmp_path / "p.safetensors"))
    single = policy(np.zeros(5), deterministic=True)  # float64 numpy in, float32 numpy out
    assert isinstance(single, np.ndarray) and single.shape == (3,) and single.dtype == np.float32
    batch = policy(np.zeros((3, 5), dtype=np.float32), deterministic=True)
    np.testing.assert_allclose(batch, np.broadcast_to(single, (3, 3)), rtol=1e-6, atol=1e-6)
    assert policy([[0.0] * 5] * 2).shape == (2, 3)
    assert policy(torch.zeros(2, 3, 5), num_samples=4).shape == (2, 3, 4, 3)
    with pytest.raises(ValueError, match=r"observation must have shape \(5,\)"):
        policy(np.zeros(4))
    with pytest.raises(ValueError, match="real numbers"):
        policy(np.array(["a"] * 5))


@pytest.mark.parametrize("kind", ["residual_mlp", "image_dit", "unet"])
def test_compiled_sampler_gives_the_eager_actions_for_any_batch_without_compiling_again(tmp_path, kind):
    """The solver loop compiled (residual MLP, image DiT), or the per-step backbone (the UNet's DDPM)."""
    from torch._dynamo.utils import counters

    path = export_policy(_actor(kind), tmp_path / "p.safetensors")
    eager, compiled = load_policy(path), load_policy(path).compile_sampler()  # compiles its graphs here
    assert compiled.sampler_compiled and not eager.sampler_compiled
    graphs = counters["stats"]["unique_graphs"]

    def both(obs, **kwargs):  # DDPM's step noise comes from torch's generator: the same draws for both
        torch.manual_seed(3)
        out = compiled(obs, **kwargs)
        torch.manual_seed(3)
        return out, eager(obs, **kwargs)

    for batch in ((), (1,), (3,), (2, 2), (5, 4)):  # a single state, batches, batch shapes of their own
        obs = _raw_observation(eager, batch=batch, seed=len(batch))
        np.testing.assert_allclose(*both(obs, deterministic=True), atol=1e-4)
        noise = torch.randn(math.prod(batch) * 4, math.prod(eager.action_shape),
                            generator=torch.Generator().manual_seed(1))
        np.testing.assert_allclose(*both(obs, num_samples=4, noise=noise), atol=1e-4)
    assert counters["stats"]["unique_graphs"] == graphs, "a request compiled a new graph after the warm-up"


def test_compile_sampler_leaves_a_gmm_policy_as_it_is(tmp_path):
    policy = load_policy(export_policy(_actor("gmm"), tmp_path / "p.safetensors"))
    assert policy.compile_sampler() is policy and not policy.sampler_compiled


def test_deterministic_modes(tmp_path):
    path = export_policy(_actor("dql_mlp"), tmp_path / "p.safetensors")
    policy = load_policy(path)
    obs = torch.randn(2, 5)
    first = policy(obs, deterministic=True)
    assert torch.equal(first, policy(obs, deterministic=True))
    assert not torch.equal(policy(obs, deterministic=False), policy(obs, deterministic=False))
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # None follows TorchRL's exploration type
        assert torch.equal(policy(obs), first)
    assert torch.equal(load_policy(path, deterministic=True)(obs), first)
    gmm = load_policy(export_policy(_actor("gmm"), tmp_path / "g"))
    with pytest.raises(ValueError, match="torch.manual_seed"):
        gmm(obs, noise=torch.zeros(2, 3))


def test_tensordict_module_and_metadata(tmp_path):
    path = export_policy(_actor("dql_mlp"), tmp_path / "p.safetensors", metadata={"task": "hopper", "step": 3})
    policy = load_policy(path, deterministic=True, device="cpu")
    assert policy.in_keys == ["observation"] and policy.out_keys == ["action"]
    obs = torch.randn(4, 5)
    assert torch.equal(policy(TensorDict({"observation": obs}, [4]))["action"], policy(obs))
    with pytest.raises(KeyError, match="observation"):
        policy(TensorDict({"obs": obs}, [4]))
    assert policy.metadata == {"task": "hopper", "step": 3}
    assert policy.format_version == POLICY_FORMAT_VERSION and policy.library_version == "0.1.0"
    assert policy.observation_shape == (5,) and policy.action_shape == (3,)
    assert "observation_shape=(5,)" in repr(policy)


def test_export_variants(tmp_path):
    actor = _actor("dql_mlp")
    ema = EMA(actor)
    obs, noise = torch.randn(2, 5), torch.randn(2, 3)
    from_ema = load_policy(export_policy(ema, tmp_path / "ema.safetensors"))
    assert torch.equal(from_ema(obs, noise=noise), ema.module.sample(obs, noise))
    stats = ObservationNormStats(mean=torch.randn(5), std=torch.rand(5) + 0.5)
    deployed = DeployedPolicy(actor, obs_stats=stats, action_scale=Bounded(-2.0, 2.0, shape=(3,)), deterministic=True,
                              metadata={"a": 1})
    again = load_policy(export_policy(deployed, tmp_path / "d.safetensors"))
    assert again.deterministic is True and again.metadata == {"a": 1} and again.obs_stats == deployed.obs_stats
    assert torch.equal(again(obs), deployed(obs))
    from_dict = load_policy(export_policy(actor, tmp_path / "s.safetensors", obs_stats=stats.state_dict(),
                                          action_scale={"low": -2.0, "high": [2.0] * 3}))
    assert torch.equal(from_dict(obs, deterministic=True), again(obs))
    double = load_policy(export_policy(_actor("dql_mlp").double(), tmp_path / "f64.safetensors"))
    assert next(double.parameters()).dtype == torch.float64 and double(obs).dtype == torch.float32
    cosine = _actor("dql_mlp")
    cosine.schedule = CosineVPSchedule(s=0.01)
    cosine.schedule.t_eps = 2e-3
    rebuilt = load_policy(export_policy(cosine, tmp_path / "c.safetensors")).actor.schedule
    assert (rebuilt.s, rebuilt.t_eps, rebuilt.t_max) == (0.01, 2e-3, cosine.schedule.t_max)


class _CustomDenoiser(nn.Module):
    def forward(self, x, t, cond):
        return x


@pytest.mark.parametrize("make, match", [
    (lambda: ContractiveDiffusionActor(2, 3, denoiser=_CustomDenoiser()),
     r"_CustomDenoiser module.*built-in backbones"),
    (lambda: ContractiveDiffusionActor(2, 0), "unconditional"),
    (lambda: ContractiveDiffusionActor(2, observation_encoder=MLPEncoderConfig([3], 4).build()),
     "observation_encoder .*has no config: build it with .*build_encoder"),
    (lambda: nn.Linear(2, 2), "expected a ContractiveDiffusionActor or a GaussianMixtureActor"),
])
def test_unsupported_actors_refused_at_export(tmp_path, make, match):
    with pytest.raises(PolicyFileError, match=match):
        export_policy(make(), tmp_path / "p.safetensors")
    assert not list(tmp_path.iterdir())


def test_encoder_built_from_its_config_is_exported(tmp_path):
    encoder = build_encoder(MLPEncoderConfig([3], 4, []))
    actor = ContractiveDiffusionActor(2, observation_encoder=encoder, num_steps=2)
    assert actor.config.encoder == MLPEncoderConfig([3], 4, [])
    policy = load_policy(export_policy(actor, tmp_path / "p.safetensors"))
    assert torch.equal(policy(torch.ones(3), deterministic=True), DeployedPolicy(actor)(torch.ones(3),
                                                                                     deterministic=True))


def test_modified_backbone_refused(tmp_path):
    actor = _actor("dql_mlp")
    actor.denoiser.mlp[2] = nn.Linear(16, 16, bias=False)
    with pytest.raises(PolicyFileError, match=r"missing tensors \['denoiser.mlp.2.bias'\].*layers changed"):
        export_policy(actor, tmp_path / "p.safetensors")


@pytest.mark.parametrize("kwargs, match", [
    (dict(obs_stats=ObservationNormStats(mean=torch.zeros(4), std=torch.ones(4))), r"expected 5 entries"),
    (dict(obs_stats="mean"), "ObservationNormStats"),
    (dict(action_scale=(1.0, -1.0)), "low < high"),
    (dict(action_scale=([0.0] * 2, [1.0] * 2)), "broadcast"),
    (dict(action_scale=3.0), r"\(low, high\)"),
    (dict(metadata={"x": object()}), "JSON-compatible"),
    (dict(metadata={"x": float("nan")}), "JSON-compatible"),
    (dict(action_steps=2), r"action_steps must be an int in \[1, 1\]"),
])
def test_bad_export_arguments(tmp_path, kwargs, match):
    with pytest.raises(PolicyFileError, match=match):
        export_policy(_actor("dql_mlp"), tmp_path / "p.safetensors", **kwargs)
    assert not list(tmp_path.iterdir())


# --- hostile and damaged files ------------------------------------------------------------------------

@pytest.fixture
def exported(tmp_path):
    actor = _actor("dql_mlp")
    stats = ObservationNormStats(mean=torch.randn(5), std=torch.rand(5) + 0.5)
    return export_policy(actor, tmp_path / "policy.safetensors", obs_stats=stats, action_scale=(-2.0, 2.0))


def _rewrite_document(path, out, edit, tensors=None):
    """Copy a policy file with its JSON document (NaN allowed, as a hostile writer would) changed by ``edit``."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    document = json.loads(meta["torchrl_cdp.policy"])
    edit(document)
    tensors = load_file(str(path)) if tensors is None else tensors
    save_file(tensors, str(out), metadata={"torchrl_cdp.policy": json.dumps(document)})
    return out


@pytest.fixture
def no_real_build(monkeypatch):
    """Fails a test in which load_policy builds the actor for real (allocates its weights)."""
    real = export_module.build_actor

    def build_on_meta_only(config, limits=None):
        assert torch.empty(1).device.type == "meta", "the actor was allocated"
        return real(config, limits)

    monkeypatch.setattr(export_module, "build_actor", build_on_meta_only)


def _widen(document, width):
    document["policy"]["denoiser_kwargs"]["hidden_dim"] = width


def test_huge_hidden_dim_refused_before_allocating(exported, tmp_path, no_real_build):
    edited = _rewrite_document(exported, tmp_path / "wide.safetensors", lambda d: _widen(d, 16384))
    with pytest.raises(PolicyFileError, match=r"wide.safetensors: .*hidden_dim must be an int in \[1, 4096\], "
                                              r"got 16384"):
        load_policy(edited)
    # with the cap raised, the shapes are compared (on the meta device) before anything is allocated
    with pytest.raises(PolicyFileError, match=r"tensors do not match its policy config: tensors of other shapes: "
                                              r"denoiser.mlp.0.bias \[16\] \(expected \[16384\]\)"):
        load_policy(edited, limits=PolicyLimits(max_width=1 << 15))
    with pytest.raises(PolicyFileError, match=r"describes \d+ parameters, more than the limit 1000"):
        load_policy(exported, limits=PolicyLimits(max_parameters=1000))


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["policy"].update(num_steps=10 ** 6), r"num_steps must be an int in \[1, 1000\], got 1000000"),
    (lambda d: d["policy"].update(num_steps=10 ** 9), r"num_steps must be an int in \[1, 1000\], got 1000000000"),
    (lambda d: d["policy"].update(num_steps=2.5), r"num_steps must be an int"),
    (lambda d: d["policy"].update(num_extra_steps=10 ** 6), r"num_extra_steps must be an int in \[0, 100\]"),
    (lambda d: d["policy"].update(temperature=float("nan")), r"temperature must be a finite number, got nan"),
    (lambda d: d["policy"].update(temperature=float("inf")), r"temperature must be a finite number, got inf"),
    (lambda d: d["policy"]["schedule"].update(beta_max=float("nan")), r"schedule.beta_max must be a finite number"),
    (lambda d: d["policy"].update(action_low=[float("nan")] * 3), r"action_low entries must be a finite number"),
    (lambda d: d["policy"]["normalization"]["observation"]["observation"].update(eps=float("nan")),
     r"eps must be a finite number"),
    (lambda d: d["policy"].update(hidden=3), r"unknown key\(s\) \['hidden'\]"),
    (lambda d: d["policy"]["denoiser_kwargs"].update(width=3), r"denoiser_kwargs has unknown key\(s\) \['width'\]"),
    (lambda d: d.update(extra=1), r"policy document has unknown key\(s\) \['extra'\]"),
    (lambda d: d["policy"]["normalization"].update(scale=1), r"normalization has unknown key\(s\) \['scale'\]"),
    (lambda d: d["policy"].pop("action_shape"), r"missing key\(s\) \['action_shape'\]"),
    (lambda d: d["policy"].update(action_shape=[10 ** 9]), r"action_shape entries must be an int in \[1, 65536\]"),
    (lambda d: d["policy"].update(kind="transformer"), r"kind must be one of \['diffusion', 'gmm'\]"),
    (lambda d: d["policy"].update(denoiser="transformer"), r"denoiser must be one of"),
    (lambda d: d["policy"].update(solver="rk45"), r"solver must be one of"),
    (lambda d: d["policy"].update(dtype="load"), "floating-point torch dtype"),
    (lambda d: d["policy"]["denoiser_kwargs"].update(hidden_dim=128), r"tensors do not match its policy config"),
    (lambda d: d["policy"]["normalization"]["observation"]["observation"].update(shape=[4]),
     r"the statistic 'observation.mean' has shape \[5\], its config declares \[4\]"),
    (lambda d: d["policy"].update(action_low=[0.5] * 3), r"action_low tensor differs from its config"),
    (lambda d: d.update(format_version=POLICY_FORMAT_VERSION + 1), "format version 3 .* upgrade torchrl_cdp"),
    (lambda d: d.update(format_version=1), r"version-1 policy document has unknown key\(s\) \['policy', 'type'\]"),
    (lambda d: d.update(format_version="2"), "not a positive int"),
    (lambda d: d.update(format="other"), "lacks format"),
    (lambda d: d.update(deterministic="yes"), "deterministic must be true, false or null"),
])
def test_hostile_or_damaged_descriptions_refused(exported, tmp_path, edit, match):
    with pytest.raises(PolicyFileError, match=match) as info:
        load_policy(_rewrite_document(exported, tmp_path / "edited.safetensors", edit))
    assert isinstance(info.value, CheckpointError) and "edited.safetensors" in str(info.value)


def _write_version_1(path, actor, stats, low, high):
    """A policy file as torchrl_cdp wrote it before policy descriptions (format version 1, MLPs only)."""
    spec = actor.config
    document = {
        "format": "torchrl_cdp.policy", "format_version": 1, "torchrl_cdp_version": "0.1.0", "torch_version": "2",
        "actor": {"action_shape": spec.action_shape, "obs_shape": spec.obs_shape, "in_keys": ["observation"],
                  "out_keys": ["action"], "denoiser_type": spec.denoiser,
                  "denoiser_kwargs": {k: spec.denoiser_kwargs[k] for k in ("hidden_dim", "num_layers", "time_dim")},
                  "schedule": spec.schedule, "prediction": spec.prediction, "solver": spec.solver,
                  "num_steps": spec.num_steps, "time_spacing": spec.time_spacing,
                  "clip_denoised": spec.clip_denoised, "num_extra_steps": spec.num_extra_steps,
                  "temperature": spec.temperature, "has_action_low": True, "has_action_high": True,
                  "dtype": "float32"},
        "observation_norm": {"eps": stats.eps}, "action_scale": True, "deterministic": None, "metadata": {"v": 1},
    }
    tensors = {f"actor.{k}": v.contiguous() for k, v in actor.state_dict().items()}
    tensors.update({"observation_norm.mean": stats.mean.reshape(spec.obs_shape).contiguous(),
                    "observation_norm.std": stats.std.reshape(spec.obs_shape).contiguous(),
                    "action_scale.low": low.expand(spec.action_shape).contiguous(),
                    "action_scale.high": high.expand(spec.action_shape).contiguous()})
    save_file(tensors, str(path), metadata={"torchrl_cdp.policy": json.dumps(document)})
    return path


def test_version_1_files_still_load(tmp_path):
    actor = _actor("residual_mlp")
    stats = ObservationNormStats(mean=torch.randn(2, 5), std=torch.rand(2, 5) + 0.5)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
    policy = load_policy(_write_version_1(tmp_path / "v1.safetensors", actor, stats, low, high))
    assert policy.format_version == 1 and policy.metadata == {"v": 1}
    assert policy.config == dataclasses.replace(actor.config, normalization=policy.normalization, action_steps=None)
    expected = DeployedPolicy(actor, obs_stats=stats, action_scale=(low.expand(4, 2), high.expand(4, 2)))
    obs, noise = torch.randn(3, 2, 5), torch.randn(3, 8)
    assert torch.equal(policy(obs, noise=noise), expected(obs, noise=noise))


def test_hostile_tensors_refused(exported, tmp_path):
    tensors = load_file(str(exported))
    nan = {**tensors, "actor.denoiser.mlp.0.weight": torch.full_like(tensors["actor.denoiser.mlp.0.weight"],
                                                                      float("nan"))}
    with pytest.raises(PolicyFileError, match=r"tensors \['denoiser.mlp.0.weight'\] hold NaN or inf"):
        load_policy(_rewrite_document(exported, tmp_path / "nan.safetensors", lambda d: None, nan))
    extra = {**tensors, "actor.extra": torch.zeros(2), "payload": torch.zeros(1)}
    with pytest.raises(PolicyFileError, match=r"unexpected tensors \['payload'\]"):
        load_policy(_rewrite_document(exported, tmp_path / "extra.safetensors", lambda d: None, extra))
    del extra["payload"]
    with pytest.raises(PolicyFileError, match=r"unexpected tensors \['extra'\]"):
        load_policy(_rewrite_document(exported, tmp_path / "extra.safetensors", lambda d: None, extra))
    stats = {k: v for k, v in tensors.items() if k != "normalization.observation.std"}
    with pytest.raises(PolicyFileError, match=r"'observation.std' its config declares is missing"):
        load_policy(_rewrite_document(exported, tmp_path / "stats.safetensors", lambda d: None, stats))
    negative = {**tensors, "normalization.observation.std": -tensors["normalization.observation.std"]}
    with pytest.raises(PolicyFileError, match=r"std must be >= 0"):
        load_policy(_rewrite_document(exported, tmp_path / "neg.safetensors", lambda d: None, negative))


def test_hostile_folder(tmp_path):
    folder = export_policy(_actor("dit"), tmp_path / "p", **_normalization_kwargs(KINDS["dit"]))
    config = json.loads((folder / CONFIG_NAME).read_text())
    config["policy"]["num_steps"] = 10 ** 9
    (folder / CONFIG_NAME).write_text(json.dumps(config))
    with pytest.raises(PolicyFileError, match=r"config.json: .*num_steps must be an int in \[1, 1000\]"):
        load_policy(folder)
    (folder / CONFIG_NAME).write_text(" " * (2 << 20))
    with pytest.raises(PolicyFileError, match="more than 1048576"):
        load_policy(folder)
    (folder / CONFIG_NAME).unlink()
    with pytest.raises(PolicyFileError, match="has no config.json"):
        load_policy(folder)


def test_bad_files(exported, tmp_path):
    data = exported.read_bytes()
    header_len = struct.unpack("<Q", data[:8])[0]
    cases = {
        "missing.safetensors": (None, "does not exist"),
        "empty.safetensors": (b"", "empty"),
        "tiny.safetensors": (b"abc", "too short"),
        "random.safetensors": (np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
                               "not a safetensors file"),
        "cut_header.safetensors": (data[: 8 + header_len // 2], "truncated"),
        "cut_tensors.safetensors": (data[: len(data) - 100], "truncated"),
        "bad_header.safetensors": (data[:8] + b"{" + b"x" * (header_len - 1) + data[8 + header_len:], "not JSON"),
        "deep_header.safetensors": (struct.pack("<Q", 200_000) + b'{"a":' + b"[" * 199_995, "not JSON"),
    }
    for name, (content, match) in cases.items():
        target = tmp_path / name
        if content is not None:
            target.write_bytes(content)
        with pytest.raises(PolicyFileError, match=match):
            load_policy(target)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(PolicyFileError, match="safetensors file but not a torchrl_cdp policy"):
        load_policy(foreign)
    checkpoint = save_checkpoint(tmp_path / "ckpt.pt", {"w": torch.zeros(2)})
    with pytest.raises(PolicyFileError, match="training checkpoint.*without a policy.*export_policy"):
        load_policy(checkpoint)
    assert load_policy_entry(checkpoint) is None


def test_checkpoint_carries_the_policy_and_its_state_is_unchanged(tmp_path):
    actor = _actor("unet")
    path = save_checkpoint(tmp_path / "ckpt.pt", {"step": 3, "w": torch.ones(2)},
                           policy=policy_entry(EMA(actor)))
    assert load_checkpoint(path)["step"] == 3  # the training state reads as before
    assert load_policy_config(path) == actor.config
    rebuilt = build_actor(load_policy_config(path))  # a run rebuilds its actor from the checkpoint's config
    assert rebuilt.config == actor.config
    policy = load_policy(path)
    obs = torch.randn(2, 2, 5)
    assert torch.equal(policy(obs, deterministic=True), DeployedPolicy(actor)(obs, deterministic=True))


def test_export_is_atomic_and_overwrites(tmp_path, exported):
    export_policy(_actor("dql_mlp", seed=5), exported)
    assert sorted(p.name for p in exported.parent.iterdir()) == ["policy.safetensors"]
    policy = load_policy(exported)
    assert policy.obs_stats is None and policy.metadata == {}


def test_config_errors_name_the_key():
    with pytest.raises(PolicyConfigError, match=r"unknown key\(s\) \['widht'\]"):
        DiffusionPolicyConfig.from_dict({"action_shape": [2], "obs_shape": [3], "widht": 4})
    with pytest.raises(PolicyConfigError, match="obs_shape is required without an encoder"):
        DiffusionPolicyConfig(action_shape=[2]).validate()
    with pytest.raises(PolicyConfigError, match=r"horizon that is a multiple of 2"):
        DiffusionPolicyConfig(action_shape=[3, 2], obs_shape=[3], denoiser="unet", denoiser_kwargs=UNET).validate()
    with pytest.raises(PolicyConfigError, match=r"crop_size \[20, 20\] is larger than image_size \[16, 16\]"):
        ObservationEncoderConfig(5, CAMERAS, image_size=[16, 16], crop_size=[20, 20]).validate()
    with pytest.raises(PolicyConfigError, match="action_low < action_high"):
        GMMPolicyConfig(action_shape=[2], obs_shape=[3], action_low=1.0, action_high=1.0).validate()


def test_docstring_examples():
    import doctest

    import torchrl_cdp.export
    import torchrl_cdp.modules.policy_config

    for module in (torchrl_cdp.export, torchrl_cdp.modules.policy_config):
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_docs_examples_run(capsys):
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "export.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 4
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "docs/export.md", "exec"), namespace)  # noqa: S102 - our own docs
    printed = capsys.readouterr().out
    assert "['config.json', 'model.safetensors', 'normalization.safetensors']" in printed
    assert "num_steps must be an int in [1, 2], got 3" in printed
