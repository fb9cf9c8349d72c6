"""DiT1dDenoiser beyond the denoiser contract (test_denoisers.py): adaLN-Zero start, positions, attention,
gradients after the zero start, sizes, registry; the actor and DBCLoss on action chunks [B, 16, 7] with
image observations (matrix-free contraction term), and EMA."""

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.data import Bounded

import torchrl_cdp.contraction.losses as contraction_losses
from torchrl_cdp import EMA, ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import ContractionConfig, contraction_penalty
from torchrl_cdp.contraction.losses import AUTO_EXACT_MAX_DIM
from torchrl_cdp.diffusion import make_schedule
from torchrl_cdp.nn import (
    DENOISERS,
    DIT_PRESETS,
    ROBOMIMIC_IMAGE_KEYS,
    SEQUENCE_DENOISERS,
    DiT1dDenoiser,
    ObservationEncoder,
    make_denoiser,
)

SMALL = DIT_PRESETS["small"]
HORIZON, ACT = 16, 7
D = HORIZON * ACT


def inputs(batch=5, cond_dim=10, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, D, generator=gen)
    t = torch.rand(batch, generator=gen) * 0.99 + 0.01
    cond = torch.randn(batch, cond_dim, generator=gen) if cond_dim else None
    return x, t, cond


def make_net(cond_dim=10, seed=0, **kwargs):
    torch.manual_seed(seed)
    return DiT1dDenoiser(ACT, HORIZON, cond_dim, **{**SMALL, **kwargs})


def unzeroed(net, seed=1):
    """The net with its zero-initialised adaLN and output layers drawn at random: a generic trained-like DiT."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in [b.adaln[-1] for b in net.blocks] + [net.final_adaln[-1], net.out]:
            layer.weight.copy_(0.05 * torch.randn(layer.weight.shape, generator=gen))
            layer.bias.copy_(0.05 * torch.randn(layer.bias.shape, generator=gen))
    return net


def dit_param_count(a, h, c, d, layers, ratio=4):
    """Closed form of the architecture: input + positions + time MLP + condition MLP + blocks + final layer."""
    m = int(d * ratio)
    block = (d * 3 * d + 3 * d) + (d * d + d) + (d * m + m) + (m * d + d) + (d * 6 * d + 6 * d)
    cond = (c * d + d) + (d * d + d) if c else 0
    return (a * d + d) + h * d + 2 * (d * d + d) + cond + layers * block + (d * 2 * d + 2 * d) + (d * a + a)


# --- the network -------------------------------------------------------------------------------------

# shapes, dtypes, independent samples, gradients and input checks: the contract in test_denoisers.py

@pytest.mark.parametrize("cond_dim", [0, 10])
def test_zero_start(cond_dim):
    net = make_net(cond_dim)
    x, t, cond = inputs(cond_dim=cond_dim)
    out = net(x, t, cond)
    # adaLN-Zero: zero output layer, zero gates, so every block is the identity and the prediction is 0
    assert torch.equal(out, torch.zeros_like(out))
    h = torch.randn(5, HORIZON, SMALL["d_model"])
    c = torch.randn(5, SMALL["d_model"])
    torch.testing.assert_close(net.blocks[0](h, c), h)


def test_positions_tell_tokens_apart():
    net = unzeroed(make_net())
    x, t, cond = inputs()
    out = net(x, t, cond)
    # the positional embedding tells tokens apart: swapping two actions does not just swap the outputs
    tokens = x.reshape(5, HORIZON, ACT)
    swapped = tokens[:, [1, 0, *range(2, HORIZON)]].reshape(5, D)
    out_sw = net(swapped, t, cond).reshape(5, HORIZON, ACT)[:, [1, 0, *range(2, HORIZON)]].reshape(5, D)
    assert (out_sw - out).abs().max() > 1e-4


def test_attention_matches_scaled_dot_product_attention():
    block = unzeroed(make_net()).blocks[0]
    x = torch.randn(3, HORIZON, SMALL["d_model"])
    heads, dh = block.num_heads, SMALL["d_model"] // block.num_heads
    q, k, v = block.qkv(x).reshape(3, HORIZON, 3, heads, dh).permute(2, 0, 3, 1, 4)
    ref = block.attn_out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(3, HORIZON, -1))
    torch.testing.assert_close(block.attention(x), ref, rtol=1e-5, atol=1e-5)


def test_gradients_flow_after_adaln_zero_start():
    net = make_net()
    x, t, cond = inputs(batch=8)
    target = torch.randn(8, D, generator=torch.Generator().manual_seed(3))
    optim = torch.optim.Adam(net.parameters(), lr=1e-3)

    def step():
        optim.zero_grad()
        (net(x, t, cond) - target).pow(2).mean().backward()
        return {n for n, p in net.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}

    # at the zero start only the output layer is reached (everything else sits behind a zero)
    assert step() == {"out.weight", "out.bias"}
    optim.step()
    step()
    optim.step()
    # two steps later every parameter gets a finite, non-zero gradient
    assert step() == {n for n, _ in net.named_parameters()}
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_double_backward_through_the_contraction_term():
    # the contraction term differentiates the network twice (the reason attention is written out)
    net = unzeroed(make_net())
    x, t, cond = inputs()
    sched = make_schedule("linear")
    loss, lam = contraction_penalty(lambda a: net(a, t, cond), x, t, sched,
                                    ContractionConfig(type="frobenius", estimator="matrix_free"))
    assert loss.shape == (5,) and torch.isfinite(lam).all()
    loss.mean().backward()
    reached = {n for n, p in net.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    # every parameter shapes the Jacobian except the output bias, which shifts eps_hat by a constant
    assert reached == {n for n, _ in net.named_parameters()} - {"out.bias"}
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_parameter_counts():
    for cond_dim in (0, 10):
        net = make_net(cond_dim)
        assert sum(p.numel() for p in net.parameters()) == dit_param_count(ACT, HORIZON, cond_dim, 64, 2)
    # DBC's DiT setting (384 / 6 / 12) for chunks 16 x 7 and the image condition of Lift
    # (2 steps x (19 low-dim + 2 cameras x 64)): 16.8M parameters
    paper = DiT1dDenoiser(ACT, HORIZON, 294, **DIT_PRESETS["paper"])
    n = sum(p.numel() for p in paper.parameters())
    assert n == dit_param_count(ACT, HORIZON, 294, 384, 6) == 16_824_199
    assert len(paper.blocks) == 6 and paper.blocks[0].num_heads == 12


def test_bad_arguments():
    with pytest.raises(ValueError, match="divisible by num_heads"):
        DiT1dDenoiser(ACT, HORIZON, 10, d_model=64, num_heads=5)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        DiT1dDenoiser(ACT, 0, 10)


def test_registry_and_make_denoiser():
    assert SEQUENCE_DENOISERS["dit"] is DiT1dDenoiser and "dit" not in DENOISERS
    net = make_denoiser("dit", D, 10, action_shape=(HORIZON, ACT), **SMALL)
    assert (net.horizon, net.action_dim, net.input_dim, net.cond_dim) == (HORIZON, ACT, D, 10)
    by_kwarg = make_denoiser("dit", D, 10, horizon=HORIZON, **SMALL)
    assert (by_kwarg.horizon, by_kwarg.action_dim) == (HORIZON, ACT)
    single = make_denoiser("dit", ACT, 10, action_shape=(ACT,), **SMALL)  # one action: a chunk of one
    assert (single.horizon, single.action_dim) == (1, ACT)
    # the MLPs ignore the shape
    assert make_denoiser("dql_mlp", D, 10, action_shape=(HORIZON, ACT)).action_dim == D
    with pytest.raises(ValueError, match=r"horizon=8 does not match action_shape \(16, 7\)"):
        make_denoiser("dit", D, 10, action_shape=(HORIZON, ACT), horizon=8)
    with pytest.raises(ValueError, match=r"action_shape \(16, 6\) holds 96 numbers, but action_dim is 112"):
        make_denoiser("dit", D, 10, action_shape=(HORIZON, 6))
    with pytest.raises(ValueError, match=r"action_dim \(112\) to be horizon \(5\)"):
        make_denoiser("dit", D, 10, horizon=5)
    with pytest.raises(ValueError, match="unknown denoiser 'transformer'.*dit"):
        make_denoiser("transformer", D)


# --- actor and DBCLoss on chunks with image observations -------------------------------------------------

LOWDIM, STEPS = 9, 2


def image_td(b=4, seed=0, with_action=True):
    gen = torch.Generator().manual_seed(seed)
    td = {"observation": torch.randn(b, STEPS, LOWDIM, generator=gen)}
    for key in ROBOMIMIC_IMAGE_KEYS:
        td[key] = torch.randint(0, 256, (b, STEPS, 84, 84, 3), generator=gen, dtype=torch.uint8)
    if with_action:
        td["action"] = torch.rand(b, HORIZON, ACT, generator=gen) * 2 - 1
    return TensorDict(td, batch_size=[b])


def make_chunk_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    enc = ObservationEncoder(LOWDIM, obs_steps=STEPS, width=0.125)
    kwargs.setdefault("num_steps", 3)
    return ContractiveDiffusionActor((HORIZON, ACT), observation_encoder=enc, denoiser_type="dit",
                                     denoiser_kwargs=SMALL, spec=Bounded(-1.0, 1.0, shape=(HORIZON, ACT)), **kwargs)


def test_actor_samples_chunks_from_image_observations():
    actor = make_chunk_actor().eval()
    assert isinstance(actor.denoiser, DiT1dDenoiser)
    assert (actor.denoiser.horizon, actor.denoiser.action_dim) == (HORIZON, ACT)
    assert actor.denoiser.cond_dim == actor.observation_encoder.out_features == STEPS * (LOWDIM + 128)
    td = actor(image_td(with_action=False))
    assert td["action"].shape == (4, HORIZON, ACT) and (td["action"].abs() <= 1).all()
    cands = actor.sample(td.select(*actor.in_keys), num_samples=3)
    assert cands.shape == (4, 3, HORIZON, ACT) and torch.isfinite(cands).all()


def _warm_up(loss_fn, steps=2, lr=1e-3):
    """A few diffusion-loss steps, so the adaLN-Zero start no longer hides the inner layers' gradients."""
    optim = torch.optim.Adam(loss_fn.parameters(), lr=lr)
    for i in range(steps):
        optim.zero_grad()
        loss_fn(image_td(seed=i))["loss_diffusion"].backward()
        optim.step()
    return optim


def test_dbc_loss_on_chunks_uses_the_matrix_free_estimator(monkeypatch):
    assert D > AUTO_EXACT_MAX_DIM  # so "auto" must not build a 112 x 112 Jacobian
    actor = make_chunk_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, type="frobenius_x0", estimator="auto"))
    _warm_up(loss_fn)

    def no_exact(*args, **kwargs):
        raise AssertionError("the exact Jacobian was built for d = 112")

    monkeypatch.setattr(contraction_losses, "batched_jacobian", no_exact)
    actor.zero_grad()
    out = loss_fn(image_td(seed=5))
    assert torch.isfinite(out["loss_contraction"]) and out["loss_contraction"] > 0
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # the contraction term alone reaches the encoder and the transformer's inner layers
    actor.zero_grad()
    loss_fn(image_td(seed=6))["loss_contraction"].backward()
    assert actor.observation_encoder.image_encoders["agentview_image"].proj.weight.grad.abs().sum() > 0
    assert actor.denoiser.blocks[0].qkv.weight.grad.abs().sum() > 0


def test_default_contraction_term_on_chunks_runs():
    actor = make_chunk_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, batch_size=2))
    _warm_up(loss_fn, steps=1)
    out = loss_fn(image_td())
    assert torch.isfinite(out["lambda_max"]) and out["contraction_violation"] >= 0
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)


def test_dbc_loss_decreases_with_dit_and_images():
    actor = make_chunk_actor()
    loss_fn = DBCLoss(actor)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    td = image_td(b=8)

    def loss_at(seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return float(loss_fn(td)["loss_diffusion"])

    before = loss_at(123)
    for _ in range(30):
        optim.zero_grad()
        loss_fn(td)["loss_diffusion"].backward()
        optim.step()
    after = loss_at(123)
    assert before > 0.8  # the zero start predicts 0 noise: loss = E[eps^2] = 1
    assert after < 0.7 * before, (before, after)


def test_ema_with_encoder_and_dit():
    actor = make_chunk_actor()
    ema = EMA(actor, decay=0.9)
    loss_fn = DBCLoss(actor)
    start = {k: v.clone() for k, v in ema.module.state_dict().items()}
    _warm_up(loss_fn, steps=1, lr=1e-2)
    ema.update()
    source = actor.state_dict()
    for key in ("denoiser.out.weight", "observation_encoder.image_encoders.agentview_image.trunk.stem.0.weight"):
        torch.testing.assert_close(ema.module.state_dict()[key], 0.9 * start[key] + 0.1 * source[key])
    assert not torch.equal(ema.module.state_dict()["denoiser.out.weight"], start["denoiser.out.weight"])
    ema.module.eval()
    out = ema.module(image_td(with_action=False))["action"]
    assert out.shape == (4, HORIZON, ACT) and torch.isfinite(out).all()
    # a state_dict round trip gives the same policy
    clone = EMA(make_chunk_actor(seed=1), decay=0.9)
    clone.load_state_dict(ema.state_dict())
    clone.module.eval()
    noise = torch.randn(4, D)
    torch.testing.assert_close(clone.module.sample(image_td(with_action=False).select(*actor.in_keys), noise),
                               ema.module.sample(image_td(with_action=False).select(*actor.in_keys), noise))


@pytest.mark.parametrize("module", ["torchrl_cdp.nn.dit", "torchrl_cdp.nn.denoisers", "torchrl_cdp.modules.actor"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
