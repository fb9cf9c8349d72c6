import json
import struct

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp import EMA, ContractiveDiffusionActor
from torchrl_cdp.checkpoint import CheckpointError, save_checkpoint
from torchrl_cdp.data import ObservationNormStats
from torchrl_cdp.diffusion.schedules import CosineVPSchedule
from torchrl_cdp.export import (POLICY_FORMAT_VERSION, DeployedPolicy, PolicyFileError, export_policy,
                                load_policy)

CONFIGS = {
    "default": dict(action_dim=6, obs_dim=17),
    "residual_chunk": dict(action_dim=(2, 3), obs_dim=(2, 4), denoiser_type="residual_mlp",
                           denoiser_kwargs=dict(hidden_dim=32, num_layers=2, time_dim=8), schedule="cosine",
                           prediction="sample", solver="ddim", num_steps=4, time_spacing="uniform",
                           clip_denoised=False, num_extra_steps=2, temperature=0.5),
    "dql_small_ddpm": dict(action_dim=3, obs_dim=5, denoiser_kwargs=dict(hidden_dim=16, num_layers=1, time_dim=4),
                           solver="ddpm", num_steps=3),
}
ATTRIBUTES = ("action_shape", "obs_shape", "prediction", "solver", "num_steps", "time_spacing", "clip_denoised",
              "num_extra_steps", "temperature", "in_keys", "out_keys")


def _actor(name="default", bounds=True, seed=0):
    torch.manual_seed(seed)
    kwargs = dict(CONFIGS[name], action_low=-1.0, action_high=1.0) if bounds else dict(CONFIGS[name])
    return ContractiveDiffusionActor(**kwargs)


def _stats(obs_shape, seed=1):
    g = torch.Generator().manual_seed(seed)
    return ObservationNormStats(mean=torch.randn(obs_shape, generator=g), std=torch.rand(obs_shape, generator=g) + 0.5)


def _scale(action_shape):
    low = -torch.arange(1, 1 + int(np.prod(action_shape)), dtype=torch.float32).reshape(action_shape)
    return low, 3.0 * torch.ones(action_shape)


@pytest.fixture
def exported(tmp_path):
    actor = _actor()
    stats, scale = _stats((17,)), _scale((6,))
    path = export_policy(actor, tmp_path / "policy.safetensors", obs_stats=stats, action_scale=scale,
                         metadata={"task": "hopper", "step": 3})
    return actor, stats, scale, path


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_round_trip_same_actions_on_fixed_noise(tmp_path, name):
    actor = _actor(name)
    stats, scale = _stats(actor.obs_shape), _scale(actor.action_shape)
    before = DeployedPolicy(actor, obs_stats=stats, action_scale=scale)
    after = load_policy(export_policy(actor, tmp_path / "p.safetensors", obs_stats=stats, action_scale=scale))
    for attribute in ATTRIBUTES:
        assert getattr(after.actor, attribute) == getattr(actor, attribute), attribute
    assert type(after.actor.schedule) is type(actor.schedule)
    assert type(after.actor.denoiser) is type(actor.denoiser)
    for key, value in actor.state_dict().items():
        assert torch.equal(after.actor.state_dict()[key], value), key
    obs = torch.randn(5, *actor.obs_shape) * 3
    noise = torch.randn(5, actor.action_numel)
    seeded = lambda: torch.Generator().manual_seed(3)  # noqa: E731 - DDPM also draws noise at every step
    assert torch.equal(before(obs, noise=noise, generator=seeded()), after(obs, noise=noise, generator=seeded()))
    assert torch.equal(before(obs, deterministic=True), after(obs, deterministic=True))
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert torch.equal(before(obs, generator=g1, num_samples=3), after(obs, generator=g2, num_samples=3))


def test_normalisation_applied_both_ways(exported):
    actor, stats, (low, high), path = exported
    policy = load_policy(path)
    raw_obs = torch.randn(4, 17) * 5 + 2
    noise = torch.randn(4, 6)
    expected_normalised = actor.sample((raw_obs - stats.mean) / (stats.std + stats.eps), noise)
    expected_raw = low + (expected_normalised + 1) / 2 * (high - low)
    torch.testing.assert_close(policy(raw_obs, noise=noise), expected_raw, rtol=1e-6, atol=1e-6)
    actions = policy(raw_obs, num_samples=50)  # clipped to [-1, 1] by the actor, so within the raw bounds
    assert bool(((actions >= low - 1e-5) & (actions <= high + 1e-5)).all())
    torch.testing.assert_close(policy.action_low, low)
    torch.testing.assert_close(policy.action_high, high)
    torch.testing.assert_close(policy.denormalize_action(-torch.ones(6)), low)


def test_without_normalisation_is_the_actor(tmp_path):
    actor = _actor()
    policy = load_policy(export_policy(actor, tmp_path / "p.safetensors"))
    obs, noise = torch.randn(3, 17), torch.randn(3, 6)
    assert torch.equal(policy(obs, noise=noise), actor.sample(obs, noise))
    torch.testing.assert_close(policy.action_low, -torch.ones(6))
    unbounded = load_policy(export_policy(_actor(bounds=False), tmp_path / "u.safetensors"))
    assert unbounded.action_low is None and unbounded.actor.action_high is None


def test_numpy_single_batch_and_samples(exported):
    *_, path = exported
    policy = load_policy(path)
    single = policy(np.zeros(17), deterministic=True)  # float64 numpy in, float32 numpy out
    assert isinstance(single, np.ndarray) and single.shape == (6,) and single.dtype == np.float32
    batch = policy(np.zeros((3, 17), dtype=np.float32), deterministic=True)
    np.testing.assert_allclose(batch, np.broadcast_to(single, (3, 6)), rtol=1e-6, atol=1e-6)
    assert policy([[0.0] * 17] * 2).shape == (2, 6)
    assert policy(torch.zeros(2, 3, 17), num_samples=4).shape == (2, 3, 4, 6)
    with pytest.raises(ValueError, match=r"observation must have shape \(17,\)"):
        policy(np.zeros(16))
    with pytest.raises(ValueError, match="real numbers"):
        policy(np.array(["a"] * 17))


def test_deterministic_modes(exported):
    *_, path = exported
    policy = load_policy(path)
    obs = torch.randn(2, 17)
    first = policy(obs, deterministic=True)
    assert torch.equal(first, policy(obs, deterministic=True))
    assert not torch.equal(policy(obs, deterministic=False), policy(obs, deterministic=False))
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # None follows TorchRL's exploration type
        assert torch.equal(policy(obs), first)
    assert torch.equal(load_policy(path, deterministic=True)(obs), first)


def test_tensordict_module(exported):
    *_, path = exported
    policy = load_policy(path, deterministic=True)
    assert policy.in_keys == ["observation"] and policy.out_keys == ["action"]
    obs = torch.randn(4, 17)
    td = policy(TensorDict({"observation": obs}, [4]))
    assert torch.equal(td["action"], policy(obs))
    with pytest.raises(KeyError, match="observation"):
        policy(TensorDict({"obs": obs}, [4]))


def test_metadata_versions_and_device(exported):
    *_, path = exported
    policy = load_policy(path, device="cpu")
    assert policy.metadata == {"task": "hopper", "step": 3}
    assert policy.format_version == POLICY_FORMAT_VERSION
    assert policy.library_version == "0.1.0"
    assert policy.observation_shape == (17,) and policy.action_shape == (6,)
    assert next(policy.parameters()).device.type == "cpu"
    assert "observation_shape=(17,)" in repr(policy)


def test_export_variants(tmp_path):
    actor = _actor()
    ema = EMA(actor)
    obs, noise = torch.randn(2, 17), torch.randn(2, 6)
    from_ema = load_policy(export_policy(ema, tmp_path / "ema.safetensors"))
    assert torch.equal(from_ema(obs, noise=noise), ema.module.sample(obs, noise))
    stats = _stats((17,))
    deployed = DeployedPolicy(actor, obs_stats=stats, action_scale=Bounded(-2.0, 2.0, shape=(6,)), deterministic=True,
                              metadata={"a": 1})
    again = load_policy(export_policy(deployed, tmp_path / "d.safetensors"))
    assert again.deterministic is True and again.metadata == {"a": 1} and again.obs_stats == deployed.obs_stats
    assert torch.equal(again(obs), deployed(obs))
    from_dict = load_policy(export_policy(actor, tmp_path / "s.safetensors", obs_stats=stats.state_dict(),
                                          action_scale={"low": -2.0, "high": [2.0] * 6}))
    assert torch.equal(from_dict(obs, deterministic=True), again(obs))
    double = load_policy(export_policy(_actor().double(), tmp_path / "f64.safetensors"))
    assert next(double.parameters()).dtype == torch.float64 and double(obs).dtype == torch.float32
    cosine = _actor()
    cosine.schedule = CosineVPSchedule(s=0.01)
    cosine.schedule.t_eps = 2e-3
    rebuilt = load_policy(export_policy(cosine, tmp_path / "c.safetensors")).actor.schedule
    assert (rebuilt.s, rebuilt.t_eps, rebuilt.t_max) == (0.01, 2e-3, cosine.schedule.t_max)


class _CustomDenoiser(nn.Module):
    def forward(self, x, t, cond):
        return x


@pytest.mark.parametrize("make, match", [
    (lambda: ContractiveDiffusionActor(2, 3, denoiser=_CustomDenoiser()),
     r"_CustomDenoiser denoiser.*\['dql_mlp', 'residual_mlp'\]"),
    (lambda: ContractiveDiffusionActor(2, 0), "obs_dim"),
    (lambda: ContractiveDiffusionActor(2, 3, observation_encoder=nn.Linear(3, 3)), "observation_encoder"),
    (lambda: nn.Linear(2, 2), "expected a ContractiveDiffusionActor"),
])
def test_unsupported_actors_refused_at_export(tmp_path, make, match):
    with pytest.raises(PolicyFileError, match=match):
        export_policy(make(), tmp_path / "p.safetensors")
    assert not list(tmp_path.iterdir())


def test_modified_backbone_refused(tmp_path):
    actor = _actor()
    actor.denoiser.mlp[2] = nn.Linear(256, 256, bias=False)
    with pytest.raises(PolicyFileError, match="does not rebuild it"):
        export_policy(actor, tmp_path / "p.safetensors")


@pytest.mark.parametrize("kwargs, match", [
    (dict(obs_stats=ObservationNormStats(mean=torch.zeros(4), std=torch.ones(4))), "expected 17 entries"),
    (dict(obs_stats="mean"), "ObservationNormStats"),
    (dict(action_scale=(1.0, -1.0)), "low < high"),
    (dict(action_scale=([0.0] * 5, [1.0] * 5)), "broadcast"),
    (dict(action_scale=3.0), r"\(low, high\)"),
    (dict(metadata={"x": object()}), "JSON-compatible"),
    (dict(metadata={"x": float("nan")}), "JSON-compatible"),
])
def test_bad_export_arguments(tmp_path, kwargs, match):
    with pytest.raises(PolicyFileError, match=match):
        export_policy(_actor(), tmp_path / "p.safetensors", **kwargs)
    assert not list(tmp_path.iterdir())


def _rewrite_document(path, out, edit):
    """Copy a policy file with its JSON document changed by ``edit`` (tensors kept)."""
    from safetensors.torch import load_file
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    document = json.loads(meta["torchrl_cdp.policy"])
    edit(document)
    save_file(load_file(str(path)), str(out), metadata={"torchrl_cdp.policy": json.dumps(document)})
    return out


def test_bad_files(exported, tmp_path):
    *_, path = exported
    data = path.read_bytes()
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
    with pytest.raises(PolicyFileError, match="training checkpoint.*export_policy"):
        load_policy(checkpoint)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(format_version=POLICY_FORMAT_VERSION + 1), "format version 2 .* upgrade torchrl_cdp"),
    (lambda d: d.update(format_version="1"), "not a positive int"),
    (lambda d: d.update(format="other"), "lacks format"),
    (lambda d: d["actor"].update(denoiser_type="transformer"), "unknown denoiser"),
    (lambda d: d["actor"]["denoiser_kwargs"].update(hidden_dim=128), "does not rebuild the actor"),
    (lambda d: d["actor"].update(dtype="load"), "floating-point torch dtype"),
    (lambda d: d["actor"].pop("solver"), "KeyError"),
])
def test_unreadable_versions_and_configs(exported, tmp_path, edit, match):
    *_, path = exported
    with pytest.raises(PolicyFileError, match=match) as info:
        load_policy(_rewrite_document(path, tmp_path / "edited.safetensors", edit))
    assert isinstance(info.value, CheckpointError) and "edited.safetensors" in str(info.value)


def test_export_is_atomic_and_overwrites(tmp_path, exported):
    *_, path = exported
    export_policy(_actor(seed=5), path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["policy.safetensors"]
    policy = load_policy(path)
    assert policy.obs_stats is None and policy.metadata == {}


def test_docstring_examples():
    import doctest

    import torchrl_cdp.export

    result = doctest.testmod(torchrl_cdp.export, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
