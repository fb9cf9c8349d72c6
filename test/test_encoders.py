"""Observation encoders: crops, the ResNet-18 trunk, spatial softmax, camera/low-dim fusion, bad input,
and the encoders as the actor's ``observation_encoder`` (multi-key observations, DBCLoss, EMA)."""
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp import EMA, ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.nn import (
    ROBOMIMIC_IMAGE_KEYS,
    ImageEncoder,
    MLPEncoder,
    ObservationEncoder,
    ResNet18Encoder,
    SpatialSoftmax,
    center_crop,
    random_crop,
)

TINY = {"width": 0.125}  # 8-16-32-64 channels: the CPU-sized trunk
LOWDIM, STEPS = 9, 2


def images(*lead, size=84, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*lead, size, size, 3), generator=gen, dtype=torch.uint8)


def obs_td(b=4, seed=0, size=84, lowdim=LOWDIM, steps=STEPS):
    gen = torch.Generator().manual_seed(seed)
    td = {"observation": torch.randn(b, steps, lowdim, generator=gen)}
    for i, key in enumerate(ROBOMIMIC_IMAGE_KEYS):
        td[key] = images(b, steps, size=size, seed=seed + 1 + i)
    return TensorDict(td, batch_size=[b])


def make_encoder(seed=0, **kwargs):
    torch.manual_seed(seed)
    return ObservationEncoder(LOWDIM, obs_steps=STEPS, **{**TINY, **kwargs})


# --- crops -----------------------------------------------------------------------------------------

def test_random_crop_takes_a_uniform_window_of_each_image():
    n, size, crop = 300, 12, 4
    # every pixel holds a distinct value, so a crop's first pixel locates its window
    imgs = torch.arange(n * size * size * 3).reshape(n, size, size, 3)
    out = random_crop(imgs, (crop, crop), generator=torch.Generator().manual_seed(0))
    assert out.shape == (n, crop, crop, 3)
    tops, lefts = set(), set()
    for i in range(n):
        first = int(out[i, 0, 0, 0]) - i * size * size * 3
        top, left = first // (3 * size), (first % (3 * size)) // 3
        torch.testing.assert_close(out[i], imgs[i, top:top + crop, left:left + crop])
        tops.add(top)
        lefts.add(left)
    # independent offsets per image covering every position (9 each; P(miss) ~ 1e-14)
    assert tops == set(range(size - crop + 1)) and lefts == set(range(size - crop + 1))


def test_center_crop_is_the_middle_window():
    imgs = images(3)
    torch.testing.assert_close(center_crop(imgs, (76, 76)), imgs[:, 4:80, 4:80])
    assert center_crop(imgs, (75, 80)).shape == (3, 75, 80, 3)


# --- ResNet-18 trunk and spatial softmax -----------------------------------------------------------

def test_resnet18_parameter_count_matches_torchvision():
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in fc; GroupNorm's affine
    # parameters are as many as BatchNorm's (its running statistics are buffers, not parameters)
    trunk = ResNet18Encoder(width=1.0)
    assert sum(p.numel() for p in trunk.parameters()) == 11_689_512 - 513_000
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in trunk.modules())
    norms = [m for m in trunk.modules() if isinstance(m, nn.GroupNorm)]
    assert norms and all(m.num_groups == m.num_channels // 16 for m in norms)
    # one full camera encoder: + 1x1 conv to 32 keypoints + linear 64 -> 64 features
    enc = ImageEncoder(84)
    assert sum(p.numel() for p in enc.parameters()) == 11_176_512 + (512 * 32 + 32) + (64 * 64 + 64)


def test_resnet18_structure_and_output_size():
    trunk = ResNet18Encoder(width=0.125)
    blocks = [m for m in trunk.modules() if type(m).__name__ == "_BasicBlock"]
    assert len(blocks) == 8
    assert [stage[0].conv1.out_channels for stage in trunk.stages] == [8, 16, 32, 64]
    assert trunk.out_channels == 64
    for h, w in [(76, 76), (84, 84), (64, 48)]:
        out = trunk(torch.rand(2, 3, h, w))
        assert out.shape == (2, 64, *ResNet18Encoder.output_size(h, w))
    assert ResNet18Encoder.output_size(76, 76) == (3, 3)
    with pytest.raises(ValueError, match="width must be > 0"):
        ResNet18Encoder(width=0.0)


def test_spatial_softmax_keypoints_in_unit_square_and_at_the_peak():
    torch.manual_seed(0)
    head = SpatialSoftmax(16, num_keypoints=8)
    kp = head(10 * torch.randn(5, 16, 7, 9))
    assert kp.shape == (5, 8, 2)
    assert kp.abs().max() <= 1.0
    # without projection, a sharp peak at (row 2, col 6) of a 5 x 7 map sits at x = -1 + 6/3, y = -1 + 2/2
    exact = SpatialSoftmax(1, num_keypoints=None, temperature=0.01)
    maps = torch.zeros(1, 1, 5, 7)
    maps[0, 0, 2, 6] = 1.0
    torch.testing.assert_close(exact(maps)[0, 0], torch.tensor([1.0, 0.0]))
    # a flat map averages the grid: the centre
    torch.testing.assert_close(exact(torch.zeros(1, 1, 5, 7))[0, 0], torch.zeros(2), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="temperature"):
        SpatialSoftmax(4, temperature=0.0)


# --- ImageEncoder ----------------------------------------------------------------------------------

@pytest.mark.parametrize("lead", [(5,), (2, 3), ()])
def test_image_encoder_shapes_and_dtype(lead):
    torch.manual_seed(0)
    enc = ImageEncoder(84, crop_size=76, **TINY)
    out = enc(images(*lead))
    assert out.shape == (*lead, 64) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert enc.double()(images(*lead)).dtype == torch.float64


def test_preprocess_gives_float_chw_in_unit_range():
    enc = ImageEncoder(84, crop_size=76, **TINY).eval()
    imgs = images(3)
    x = enc.preprocess(imgs)
    assert x.shape == (3, 3, 76, 76) and x.dtype == torch.float32
    torch.testing.assert_close(x, imgs[:, 4:80, 4:80].permute(0, 3, 1, 2).float() / 255)
    assert 0.0 <= x.min() and x.max() <= 1.0


def test_random_crop_in_training_mode_only():
    torch.manual_seed(0)
    enc = ImageEncoder(84, crop_size=76, **TINY)
    imgs = images(6)
    enc.train()
    assert (enc(imgs) - enc(imgs)).abs().max() > 1e-6  # a new crop each call
    # a constant image looks the same in every window: the crop is the only randomness
    flat = torch.full((2, 84, 84, 3), 77, dtype=torch.uint8)
    torch.testing.assert_close(enc(flat), enc(flat))
    enc.eval()
    out = enc(imgs)
    torch.testing.assert_close(enc(imgs), out)
    with torch.no_grad():
        x = center_crop(imgs, (76, 76)).permute(0, 3, 1, 2).float() / 255
        ref = enc.proj(enc.keypoints(enc.trunk(x)).flatten(1))
    torch.testing.assert_close(out, ref)
    # no crop: training and eval agree
    whole = ImageEncoder(84, crop_size=None, **TINY)
    torch.testing.assert_close(whole.train()(imgs), whole.eval()(imgs))


def test_image_encoder_bad_input():
    enc = ImageEncoder(84, crop_size=76, **TINY)
    with pytest.raises(ValueError, match=r"image must be uint8 .*\[\.\.\., 84, 84, 3\].*got dtype torch.float32"):
        enc(torch.rand(2, 84, 84, 3))
    with pytest.raises(ValueError, match=r"image must have shape \[\.\.\., 84, 84, 3\].*got \(2, 64, 64, 3\)"):
        enc(images(2, size=64))
    with pytest.raises(ValueError, match=r"got \(2, 3, 84, 84\)"):  # channels-first is not the robomimic layout
        enc(images(2).permute(0, 3, 1, 2).contiguous())
    with pytest.raises(TypeError, match="uint8 tensor"):
        enc(images(2).numpy())
    with pytest.raises(ValueError, match=r"crop_size \(90, 90\) is larger than image_size \(84, 84\)"):
        ImageEncoder(84, crop_size=90)


# --- MLPEncoder ------------------------------------------------------------------------------------

def test_mlp_encoder():
    torch.manual_seed(0)
    enc = MLPEncoder((STEPS, 19), 32, hidden_dims=(64,))
    assert enc(torch.randn(8, STEPS, 19)).shape == (8, 32)
    assert enc(torch.randn(2, 3, STEPS, 19)).shape == (2, 3, 32)
    assert enc.out_features == 32
    assert [m.out_features for m in enc.mlp if isinstance(m, nn.Linear)] == [64, 32]
    assert len(MLPEncoder(5, 3, hidden_dims=()).mlp) == 1
    with pytest.raises(ValueError, match=r"observation must end with shape \(2, 19\), got \(8, 19\)"):
        enc(torch.randn(8, 19))
    with pytest.raises(ValueError, match="floating-point"):
        enc(torch.ones(8, STEPS, 19, dtype=torch.long))
    # as the actor's encoder of a low-dim history
    actor = ContractiveDiffusionActor(7, observation_encoder=enc, num_steps=2, denoiser_kwargs={"hidden_dim": 16})
    assert actor.denoiser.cond_dim == 32 and actor.in_keys == ["observation"]
    td = actor(TensorDict({"observation": torch.randn(3, STEPS, 19)}, [3]))
    assert td["action"].shape == (3, 7)


# --- ObservationEncoder ----------------------------------------------------------------------------

def test_observation_encoder_output_layout():
    enc = make_encoder().eval()
    td = obs_td()
    out = enc(td)
    per_step = LOWDIM + 2 * 64
    assert enc.out_features == STEPS * per_step and out.shape == (4, enc.out_features)
    assert enc.in_keys == ["observation", *ROBOMIMIC_IMAGE_KEYS]
    steps = out.reshape(4, STEPS, per_step)
    # per step, oldest first: the raw low-dim vector, then each camera's features
    torch.testing.assert_close(steps[..., :LOWDIM], td["observation"])
    for i, key in enumerate(ROBOMIMIC_IMAGE_KEYS):
        cam = steps[..., LOWDIM + 64 * i: LOWDIM + 64 * (i + 1)]
        torch.testing.assert_close(cam, enc.image_encoders[key](td[key]))
    # one encoder per camera, not shared
    a, b = (enc.image_encoders[k] for k in ROBOMIMIC_IMAGE_KEYS)
    assert a is not b and not torch.equal(a.proj.weight, b.proj.weight)
    # a plain dict and extra batch dims work too
    torch.testing.assert_close(enc(dict(td.items())), out)
    wide = TensorDict({k: v.reshape(2, 2, *v.shape[1:]) for k, v in td.items()}, [2, 2])
    torch.testing.assert_close(enc(wide), out.reshape(2, 2, -1))


def test_observation_encoder_samples_are_independent():
    # GroupNorm normalises per sample: one sample's images do not move another's features
    enc = make_encoder().eval()
    td = obs_td()
    out = enc(td)
    td2 = td.clone()
    td2["agentview_image"][0] = 255 - td2["agentview_image"][0]
    out2 = enc(td2)
    torch.testing.assert_close(out2[1:], out[1:])
    assert (out2[0] - out[0]).abs().max() > 1e-5


def test_observation_encoder_gradients_reach_every_parameter():
    enc = make_encoder()
    enc(obs_td()).pow(2).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_cameras_only_and_lowdim_only():
    torch.manual_seed(0)
    cams = ObservationEncoder(0, obs_steps=STEPS, **TINY)
    td = obs_td()
    assert cams.in_keys == list(ROBOMIMIC_IMAGE_KEYS)
    assert cams(td.exclude("observation")).shape == (4, STEPS * 128)
    low = ObservationEncoder(LOWDIM, image_keys=(), obs_steps=STEPS)
    torch.testing.assert_close(low(td), td["observation"].reshape(4, -1))
    # an actor with a one-key encoder that reads a TensorDict hands it the TensorDict, not the tensor
    actor = ContractiveDiffusionActor(2, observation_encoder=low, denoiser_type="residual_mlp",
                                      denoiser_kwargs={"hidden_dim": 16, "num_layers": 1})
    assert actor.in_keys == ["observation"]
    assert actor(td.select("observation"))["action"].shape == (4, 2)


def test_observation_encoder_bad_input():
    enc = make_encoder()
    td = obs_td()
    with pytest.raises(KeyError, match=r"missing \['robot0_eye_in_hand_image'\].*holds \['agentview_image', "
                                       r"'observation'\]"):
        enc(td.exclude("robot0_eye_in_hand_image"))
    bad = td.clone()
    bad["agentview_image"] = td["agentview_image"].float()
    with pytest.raises(ValueError, match=r"'agentview_image' must be uint8.*got dtype torch.float32"):
        enc(bad)
    small = obs_td(size=64)
    with pytest.raises(ValueError, match=r"'agentview_image' must have shape \[\.\.\., obs_steps, 84, 84, 3\].*"
                                         r"got \(4, 2, 64, 64, 3\)"):
        enc(small)
    longer = obs_td(steps=3)
    with pytest.raises(ValueError, match=r"'observation' must have shape \[\.\.\., 2, 9\].*got \(4, 3, 9\)"):
        enc(longer)
    history = td.clone()
    history["agentview_image"] = images(4, 3)
    with pytest.raises(ValueError, match=r"'agentview_image' must have shape \[4, 2, 84, 84, 3\].*got \(4, 3, 84"):
        enc(history)
    with pytest.raises(ValueError, match="floating-point"):
        enc(td.clone().set("observation", torch.ones(4, STEPS, LOWDIM, dtype=torch.long)))
    with pytest.raises(TypeError, match="reads a TensorDict"):
        enc(td["observation"])
    with pytest.raises(ValueError, match="distinct strings"):
        ObservationEncoder(3, image_keys=("a", "a"))
    with pytest.raises(ValueError, match="lowdim_dim > 0"):
        ObservationEncoder(0, image_keys=())


# --- as the actor's observation_encoder ---------------------------------------------------------------

def make_image_actor(seed=0, **kwargs):
    enc = make_encoder(seed)
    kwargs.setdefault("num_steps", 3)
    kwargs.setdefault("denoiser_kwargs", {"hidden_dim": 32})
    return ContractiveDiffusionActor((4, 3), observation_encoder=enc, **kwargs)


def test_actor_reads_the_encoders_keys():
    actor = make_image_actor().eval()
    assert actor.in_keys == ["observation", *ROBOMIMIC_IMAGE_KEYS]
    assert actor.denoiser.cond_dim == actor.observation_encoder.out_features
    td = obs_td()
    out = actor(td)
    assert out is td and td["action"].shape == (4, 4, 3) and torch.isfinite(td["action"]).all()
    assert actor.sample(td.select(*actor.in_keys), num_samples=5).shape == (4, 5, 4, 3)
    # an unbatched observation (one env, no batch dim) gives one chunk
    assert actor(obs_td()[0])["action"].shape == (4, 3)
    # explicit in_keys (here: renamed cameras) win over the encoder's
    enc = ObservationEncoder(LOWDIM, image_keys=("front",), obs_steps=STEPS, **TINY)
    other = ContractiveDiffusionActor(3, observation_encoder=enc, in_keys=["observation", "front"], num_steps=2)
    assert other(TensorDict({"observation": torch.randn(2, STEPS, LOWDIM), "front": images(2, STEPS)}, [2])
                 )["action"].shape == (2, 3)


def test_actor_encodes_once_per_sample_call():
    actor = make_image_actor(num_steps=5, num_extra_steps=2).eval()
    calls = []
    actor.observation_encoder.register_forward_hook(lambda *args: calls.append(1))
    actor.sample(obs_td().select(*actor.in_keys), num_samples=3)
    assert len(calls) == 1  # not once per solver step or per candidate
    actor(obs_td())
    assert len(calls) == 2


def test_actor_image_observations_deterministic_in_eval_mode():
    actor = make_image_actor().eval()
    td = obs_td()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = actor(td.clone())["action"]
        a2 = actor(td.clone())["action"]
    torch.testing.assert_close(a1, a2)


def test_actor_multi_key_errors():
    actor = make_image_actor()
    td = obs_td()
    with pytest.raises(KeyError, match=r"missing \['agentview_image'\]; found keys .*'observation'.*"
                                       r"'robot0_eye_in_hand_image'"):
        actor(td.exclude("agentview_image"))
    with pytest.raises(ValueError, match="several in_keys need an observation_encoder"):
        ContractiveDiffusionActor(2, 3, in_keys=["observation", "agentview_image"])
    plain = ContractiveDiffusionActor(2, 3)
    with pytest.raises(TypeError, match="needs an observation_encoder"):
        plain.sample(TensorDict({"observation": torch.randn(2, 3)}, [2]))


def test_actor_with_a_nested_tensordict_observation():
    # one in_key naming a sub-tensordict: it reaches the encoder as it is
    enc = make_encoder()
    actor = ContractiveDiffusionActor(3, observation_encoder=enc, in_keys=["obs"], num_steps=2,
                                      denoiser_kwargs={"hidden_dim": 16}).eval()
    td = TensorDict({"obs": obs_td()}, [4])
    assert actor(td)["action"].shape == (4, 3)
    loss_fn = DBCLoss(actor, contraction=dict(coef=0.0))
    loss_fn.set_keys(observation="obs")
    td["action"] = torch.rand(4, 3)
    assert torch.isfinite(loss_fn(td)["loss_diffusion"])


# --- DBCLoss and EMA with image observations -----------------------------------------------------------

def image_batch(b=4, seed=0):
    td = obs_td(b, seed)
    td["action"] = torch.rand(b, 4, 3, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    return td


def test_dbc_loss_trains_the_encoder():
    actor = make_image_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, type="frobenius_x0"))
    assert loss_fn.in_keys == ["observation", *ROBOMIMIC_IMAGE_KEYS, "action"]
    out = loss_fn(image_batch())
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # the contraction term alone reaches the encoder too (its condition is fixed, not detached)
    actor.zero_grad()
    loss_fn(image_batch())["loss_contraction"].backward()
    grads = [p.grad for p in actor.observation_encoder.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


def test_dbc_loss_with_image_observations_dispatch_and_errors():
    actor = make_image_actor()
    loss_fn = DBCLoss(actor)
    td = image_batch()
    torch.manual_seed(1)
    ref = loss_fn(td)["loss_diffusion"]
    torch.manual_seed(1)
    out = loss_fn(**{k: td[k] for k in loss_fn.in_keys})
    torch.testing.assert_close(out[0], ref)
    with pytest.raises(KeyError, match="DBCLoss expected key 'agentview_image'"):
        loss_fn(td.exclude("agentview_image"))
    bad = image_batch()
    bad["observation"][1, 0, 2] = float("nan")
    with pytest.raises(ValueError, match="observation entry 'observation' holds non-finite values"):
        loss_fn(bad)
    small = obs_td(size=64)
    small["action"] = td["action"]
    with pytest.raises(ValueError, match=r"'agentview_image' must have shape .*84, 84, 3.*got \(4, 2, 64, 64, 3\)"):
        loss_fn(small)


def test_ema_of_an_image_actor():
    actor = make_image_actor()
    ema = EMA(actor, decay=0.5)
    loss_fn = DBCLoss(actor)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    before = ema.module.observation_encoder.image_encoders["agentview_image"].proj.weight.clone()
    out = loss_fn(image_batch())
    optim.zero_grad()
    out["loss_diffusion"].backward()
    optim.step()
    ema.update()
    source = actor.observation_encoder.image_encoders["agentview_image"].proj.weight.detach()
    after = ema.module.observation_encoder.image_encoders["agentview_image"].proj.weight
    torch.testing.assert_close(after, 0.5 * before + 0.5 * source)
    assert not torch.equal(after, source)
    ema.module.eval()  # centre crops for acting
    assert ema.module(obs_td())["action"].shape == (4, 4, 3)


def test_docstring_examples():
    import doctest

    import torchrl_cdp.nn.encoders as module
    assert doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE).failed == 0
