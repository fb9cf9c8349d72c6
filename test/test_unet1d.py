"""ConditionalUnet1d (Diffusion Policy's temporal UNet) beyond the denoiser contract (test_denoisers.py):
architecture and parameter counts in closed form, FiLM and time conditioning, second and third derivatives
(the contraction term), registry and errors; the actor and DBCLoss on action chunks [B, 16, 7] with an observation history [B, 2, 9]."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import ContractionConfig, batched_jacobian, contraction_penalty
from torchrl_cdp.contraction.losses import AUTO_EXACT_MAX_DIM
from torchrl_cdp.diffusion import make_schedule
from torchrl_cdp.nn import SEQUENCE_DENOISERS, UNET_PRESETS, ConditionalUnet1d, make_denoiser

SMALL = UNET_PRESETS["small"]
HORIZON, ACT = 16, 7
D = HORIZON * ACT
#: a tiny float64 UNet (2 levels, horizon 4, 2-D actions) for derivative checks against finite differences
TINY = {"down_dims": (8, 16), "kernel_size": 3, "n_groups": 4, "step_embed_dim": 4}


def inputs(batch=5, cond_dim=10, seed=0, horizon=HORIZON, act=ACT, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, horizon * act, generator=gen, dtype=dtype)
    t = torch.rand(batch, generator=gen, dtype=dtype) * 0.9 + 0.05
    cond = torch.randn(batch, cond_dim, generator=gen, dtype=dtype) if cond_dim else None
    return x, t, cond


def make_net(cond_dim=10, seed=0, **kwargs):
    torch.manual_seed(seed)
    return ConditionalUnet1d(ACT, HORIZON, cond_dim, **{**SMALL, **kwargs})


def tiny_net(seed=0):
    torch.manual_seed(seed)
    return ConditionalUnet1d(2, 4, 3, **TINY).double()


def unet_param_count(a, c, dims, k, e):
    """Closed form: step MLP + down levels + 2 mid blocks + up levels (one fewer) + final block and 1x1 conv."""
    film = e + c

    def conv_block(i, o):  # Conv1d + GroupNorm (weight and bias)
        return i * o * k + o + 2 * o

    def res(i, o):  # two conv blocks, FiLM Linear to 2 o, 1x1 residual conv when the width changes
        return conv_block(i, o) + conv_block(o, o) + film * 2 * o + 2 * o + (i * o + o if i != o else 0)

    total = (e * 4 * e + 4 * e) + (4 * e * e + e)
    widths = (a,) + tuple(dims)
    for level, (i, o) in enumerate(zip(widths[:-1], widths[1:])):
        total += res(i, o) + res(o, o) + (o * o * 3 + o if level < len(dims) - 1 else 0)
    total += 2 * res(dims[-1], dims[-1])
    for skip, o in zip(reversed(dims[1:]), reversed(dims[:-1])):
        total += res(2 * skip, o) + res(o, o) + (o * o * 4 + o)
    return total + conv_block(dims[0], dims[0]) + dims[0] * a + a


# --- the network -------------------------------------------------------------------------------------

# shapes, dtypes, independent samples, gradients and input checks: the contract in test_denoisers.py

@pytest.mark.parametrize("cond_dim", [0, 10])
def test_no_zero_start(cond_dim):
    net = make_net(cond_dim)
    assert net(*inputs(cond_dim=cond_dim)).abs().max() > 0  # an untrained UNet predicts something


def test_levels_halve_and_restore_the_horizon():
    # Diffusion Policy's layout: 16 -> 8 -> 4 steps down (no downsampling after the last level), two mid
    # blocks at 4 steps and down_dims[-1] channels, two up levels back to 16 steps, channels 64 then 32
    net = make_net()
    lengths = {}
    hooks = [m.register_forward_hook(lambda mod, inp, out, name=name: lengths.__setitem__(name, tuple(out.shape[1:])))
             for name, m in [("down0", net.down[0][1]), ("down1", net.down[1][1]), ("down2", net.down[2][1]),
                             ("mid", net.mid[1]), ("up0", net.up[0][2]), ("up1", net.up[1][2])]]
    net(*inputs())
    for h in hooks:
        h.remove()
    assert lengths == {"down0": (32, 16), "down1": (64, 8), "down2": (128, 4), "mid": (128, 4), "up0": (64, 8),
                       "up1": (32, 16)}
    assert isinstance(net.down[2][2], torch.nn.Identity) and len(net.up) == 2
    assert net.up[0][0].conv1[0].in_channels == 2 * 128  # the skip is concatenated
    assert [type(m).__name__ for m in net.step_emb] == ["SinusoidalTimeEmbedding", "Linear", "Mish", "Linear"]
    assert net.step_emb[1].out_features == 4 * SMALL["step_embed_dim"]
    # FiLM reads [step embedding, condition] and gives a scale and a bias per channel
    assert (net.mid[0].film[-1].in_features, net.mid[0].film[-1].out_features) == (SMALL["step_embed_dim"] + 10, 256)


def test_film_condition_and_time_change_the_output():
    net = make_net()
    x, t, cond = inputs()
    out = net(x, t, cond)
    assert (net(x, t, torch.roll(cond, 1, dims=-1)) - out).abs().max() > 1e-3
    # an unconditional UNet is still modulated by the time alone
    net0 = make_net(0)
    assert (net0(x, t * 0.5) - net0(x, t)).abs().max() > 1e-3
    # the convolutions see time order: reversing the chunk does not just reverse the output
    rev = x.reshape(5, HORIZON, ACT).flip(1).reshape(5, D)
    assert (net(rev, t, cond).reshape(5, HORIZON, ACT).flip(1).reshape(5, D) - out).abs().max() > 1e-3


def test_parameter_counts():
    for cond_dim in (0, 10):
        net = make_net(cond_dim)
        assert sum(p.numel() for p in net.parameters()) == unet_param_count(ACT, cond_dim, (32, 64, 128), 5, 32)
    # Diffusion Policy's CNN setting (256 / 512 / 1024, kernel 5) for chunks 16 x 7 and a low-dim
    # condition of 2 steps x 23 (Can / Square): 65.9M parameters; the small preset: 1.1M
    paper = ConditionalUnet1d(ACT, HORIZON, 46, **UNET_PRESETS["paper"])
    n = sum(p.numel() for p in paper.parameters())
    assert n == unet_param_count(ACT, 46, (256, 512, 1024), 5, 256) == 65_878_279
    assert sum(p.numel() for p in make_net(46).parameters()) == 1_109_799


# --- second and third derivatives (what the contraction term differentiates) ------------------------------

def test_jacobian_paths_agree_and_second_derivatives_are_exact():
    net = tiny_net()
    x, t, cond = inputs(batch=3, cond_dim=3, horizon=4, act=2, dtype=torch.float64)

    def fn(a):
        return net(a, t, cond)

    jac = batched_jacobian(fn, x)  # batched double backward (training path)
    with torch.inference_mode():
        jac_func = batched_jacobian(fn, x)  # torch.func vmap(jvp): forward-mode formulas
    torch.testing.assert_close(jac, jac_func)
    torch.testing.assert_close(jac, batched_jacobian(fn, x, mode="rev"))
    assert torch.autograd.gradgradcheck(fn, (x.clone().requires_grad_(),))


@pytest.mark.parametrize("estimator", ["exact", "matrix_free"])
def test_contraction_gradient_matches_finite_differences(estimator):
    # d(contraction term)/d(parameters) is a third derivative of the network (through GroupNorm, Mish,
    # Conv1d, ConvTranspose1d, FiLM): compare it with central differences on a few parameters
    net = tiny_net()
    x, t, cond = inputs(batch=3, cond_dim=3, horizon=4, act=2, dtype=torch.float64)
    sched = make_schedule("linear")

    def penalty():
        torch.manual_seed(1)  # the same Hutchinson probes at every evaluation
        loss, _ = contraction_penalty(lambda a: net(a, t, cond), x, t, sched,
                                      ContractionConfig(type="frobenius", estimator=estimator))
        return loss.sum()

    net.zero_grad()
    penalty().backward()
    params = dict(net.named_parameters())
    for name in ("down.0.0.conv1.1.weight", "down.0.2.weight", "up.0.2.weight", "mid.0.film.1.weight",
                 "step_emb.1.weight"):
        p, eps = params[name], 1e-6
        idx = (0,) * p.ndim
        with torch.no_grad():
            p[idx] += eps
            plus = penalty()
            p[idx] -= 2 * eps
            minus = penalty()
            p[idx] += eps
        torch.testing.assert_close(p.grad[idx], (plus - minus) / (2 * eps), rtol=1e-5, atol=1e-8, msg=name)


def test_contraction_term_on_chunks_reaches_the_parameters():
    net = make_net()
    x, t, cond = inputs()
    sched = make_schedule("linear")
    loss, lam = contraction_penalty(lambda a: net(a, t, cond), x, t, sched,
                                    ContractionConfig(type="frobenius", estimator="matrix_free"))
    assert loss.shape == (5,) and torch.isfinite(loss).all() and torch.isfinite(lam).all()
    loss.mean().backward()
    reached = {n for n, p in net.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    # every parameter shapes the Jacobian except the output bias, which shifts eps_hat by a constant
    assert reached == {n for n, _ in net.named_parameters()} - {"final.1.bias"}
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


# --- registry and errors ------------------------------------------------------------------------------------

def test_registry_and_make_denoiser():
    assert SEQUENCE_DENOISERS["unet"] is ConditionalUnet1d
    net = make_denoiser("unet", D, 10, action_shape=(HORIZON, ACT), **SMALL)
    assert isinstance(net, ConditionalUnet1d)
    assert (net.horizon, net.action_dim, net.input_dim, net.cond_dim, net.down_dims) == (HORIZON, ACT, D, 10,
                                                                                        (32, 64, 128))
    assert {k: getattr(net, k) for k in SMALL} == SMALL  # the settings it was built with, e.g. for an export
    assert make_denoiser("unet", D, 0, horizon=HORIZON, **SMALL).horizon == HORIZON
    # one level has no downsampling, so a single action (a chunk of one) fits
    single = make_denoiser("unet", ACT, 10, action_shape=(ACT,), down_dims=(32,), step_embed_dim=32)
    assert single(*inputs(horizon=1)).shape == (5, ACT)
    with pytest.raises(ValueError, match=r"unknown denoiser 'unte'; expected one of .*'unet'"):
        make_denoiser("unte", D)
    with pytest.raises(TypeError, match=r"denoiser 'unet' got unknown keyword arguments \['d_model'\]; its options "
                                        r"are \['horizon', 'down_dims', 'kernel_size', 'n_groups', 'step_embed_dim'\]"):
        make_denoiser("unet", D, 10, action_shape=(HORIZON, ACT), d_model=64)
    with pytest.raises(TypeError, match=r"denoiser 'dql_mlp' got unknown keyword arguments \['down_dims'\]"):
        make_denoiser("dql_mlp", D, 10, down_dims=(32,))
    with pytest.raises(ValueError, match=r"horizon 1 does not fit down_dims \(32, 64, 128\): 2 stride-2 "
                                         r"downsamplings need a multiple of 4"):
        make_denoiser("unet", ACT, 10, action_shape=(ACT,), **SMALL)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"horizon 10 does not fit down_dims \(256, 512, 1024\).*multiple of 4"):
        ConditionalUnet1d(ACT, 10, 46, **UNET_PRESETS["paper"])
    with pytest.raises(ValueError, match=r"horizon 12 does not fit down_dims \(8, 8, 8, 8\).*multiple of 8"):
        ConditionalUnet1d(ACT, 12, 0, down_dims=(8, 8, 8, 8))
    with pytest.raises(ValueError, match=r"positive multiples of n_groups \(8\), got \(32, 60\)"):
        ConditionalUnet1d(ACT, HORIZON, 0, down_dims=(32, 60))
    with pytest.raises(ValueError, match=r"non-empty .* got \(\)"):
        ConditionalUnet1d(ACT, HORIZON, 0, down_dims=())
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        ConditionalUnet1d(ACT, HORIZON, 0, kernel_size=4)
    with pytest.raises(ValueError, match="step_embed_dim must be even, got 33"):
        ConditionalUnet1d(ACT, HORIZON, 0, step_embed_dim=33)
    with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
        ConditionalUnet1d(ACT, 0, 0)
    with pytest.raises(ValueError, match="cond_dim must be >= 0, got -1"):
        ConditionalUnet1d(ACT, HORIZON, -1)


# --- actor and DBCLoss on chunks ------------------------------------------------------------------------

OBS, STEPS = 9, 2


def chunk_td(b=4, seed=0, with_action=True):
    """Synthetic demonstrations: a smooth chunk whose amplitude and phase are set by the observation."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, STEPS, OBS, generator=gen)
    td = {"observation": obs}
    if with_action:
        steps = torch.linspace(0, 1, HORIZON).reshape(1, HORIZON, 1)
        amp = torch.tanh(obs[:, -1, :ACT]).unsqueeze(1)
        td["action"] = 0.8 * amp * torch.cos(3 * steps + obs[:, :1, :1])
    return TensorDict(td, batch_size=[b])


def make_chunk_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("num_steps", 3)
    return ContractiveDiffusionActor((HORIZON, ACT), obs_dim=(STEPS, OBS), denoiser_type="unet",
                                     denoiser_kwargs=SMALL, spec=Bounded(-1.0, 1.0, shape=(HORIZON, ACT)), **kwargs)


def test_actor_samples_chunks_within_bounds():
    actor = make_chunk_actor().eval()
    assert isinstance(actor.denoiser, ConditionalUnet1d)
    assert (actor.denoiser.horizon, actor.denoiser.action_dim, actor.denoiser.cond_dim) == (HORIZON, ACT, STEPS * OBS)
    td = actor(chunk_td(with_action=False))
    assert td["action"].shape == (4, HORIZON, ACT) and (td["action"].abs() <= 1).all()
    assert td["action"].std() > 0.05  # not collapsed onto the bounds or zero
    cands = actor.sample(td["observation"], num_samples=3)
    assert cands.shape == (4, 3, HORIZON, ACT) and torch.isfinite(cands).all() and (cands.abs() <= 1).all()


def test_dbc_loss_contraction_on_chunks_reaches_every_parameter():
    assert D > AUTO_EXACT_MAX_DIM  # "auto" takes the matrix-free (JVP / VJP) estimator here
    actor = make_chunk_actor()
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, type="frobenius_x0", estimator="auto"))
    out = loss_fn(chunk_td(seed=5))
    assert torch.isfinite(out["loss_contraction"]) and out["loss_contraction"] > 0
    out["loss_contraction"].backward()
    reached = {n for n, p in actor.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached == {n for n, _ in actor.named_parameters()} - {"denoiser.final.1.bias"}
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)
    # the package's default term (frobenius_x0) on a sub-batch runs too
    loss_fn = DBCLoss(actor, contraction=dict(coef=1.0, batch_size=2))
    out = loss_fn(chunk_td(seed=6))
    assert torch.isfinite(out["lambda_max"]) and out["contraction_violation"] >= 0
    actor.zero_grad()
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)


def test_dbc_loss_decreases_with_the_unet():
    actor = make_chunk_actor()
    loss_fn = DBCLoss(actor)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    data = chunk_td(b=64, seed=0)

    def loss_at(seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return float(loss_fn(data)["loss_diffusion"])

    before = loss_at(123)
    torch.manual_seed(0)
    for step in range(60):
        optim.zero_grad()
        loss_fn(data[step % 2 * 32:(step % 2 + 1) * 32])["loss_diffusion"].backward()
        optim.step()
    after = loss_at(123)
    # predicting zero noise gives E[eps^2] = 1 (where the loss first plateaus): the UNet must learn the noise
    assert after < 0.8 and after < 0.7 * before, (before, after)


@pytest.mark.parametrize("module", ["torchrl_cdp.nn.unet1d", "torchrl_cdp.nn.denoisers"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
