"""Denoiser backbones: the contract every registered backbone keeps (shapes, independent samples,
gradients, input checks), written once over the registry; then the MLPs' own sizes and layers."""
import math

import pytest
import torch

from torchrl_cdp.nn import (
    DENOISERS,
    SEQUENCE_DENOISERS,
    DQLMLPDenoiser,
    Mish,
    ResidualMLPDenoiser,
    SinusoidalTimeEmbedding,
    make_denoiser,
)

#: a small setting of every registered backbone; a backbone added to the registry must get one here
SMALL = {
    "dql_mlp": {"hidden_dim": 32},
    "residual_mlp": {"hidden_dim": 32},
    "dit": {"d_model": 16, "num_layers": 2, "num_heads": 2},
    "unet": {"down_dims": (8, 16), "kernel_size": 3, "n_groups": 4, "step_embed_dim": 4},
}
BACKBONES = sorted({**DENOISERS, **SEQUENCE_DENOISERS})
# an action chunk of 4 steps of 2 numbers: the MLPs see it flat (8), DiT and UNet as a sequence
ACTION_SHAPE = (4, 2)
ACTION_DIM = 8
COND_DIM = 4


def _inputs(batch=5, action_dim=ACTION_DIM, cond_dim=COND_DIM, seed=0, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, action_dim, generator=gen, dtype=dtype)
    t = torch.rand(batch, generator=gen, dtype=dtype) * 0.99 + 0.01
    cond = torch.randn(batch, cond_dim, generator=gen, dtype=dtype) if cond_dim else None
    return x, t, cond


def _backbone(name, cond_dim=COND_DIM, seed=0):
    """The backbone with its zero-initialised tensors (DiT's adaLN-Zero gates and output layer, UNet's
    GroupNorm biases) drawn at random: a generic, trained-like network, where a zero would hide a path."""
    torch.manual_seed(seed)
    net = make_denoiser(name, ACTION_DIM, cond_dim, action_shape=ACTION_SHAPE, **SMALL[name])
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in net.parameters():
            if not p.any():
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
    return net


def test_every_backbone_has_a_small_setting():
    assert set(SMALL) == set(BACKBONES)


# --- the contract of every registered backbone ---------------------------------------------------------

@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("cond_dim", [0, COND_DIM])
def test_shapes_and_dtypes(name, cond_dim):
    net = _backbone(name, cond_dim)
    x, t, cond = _inputs(cond_dim=cond_dim)
    out = net(x, t, cond)
    assert out.shape == (5, ACTION_DIM) and out.dtype == torch.float32 and torch.isfinite(out).all()
    torch.testing.assert_close(net(x, t.unsqueeze(-1), cond), out)  # t as [B, 1] means the same
    assert net(x[:1], t[:1], None if cond is None else cond[:1]).shape == (1, ACTION_DIM)
    x64, t64, cond64 = _inputs(cond_dim=cond_dim, dtype=torch.float64)
    assert net.double()(x64, t64, cond64).dtype == torch.float64


@pytest.mark.parametrize("name", BACKBONES)
def test_output_depends_on_every_input(name):
    net = _backbone(name)
    x, t, cond = _inputs()
    out = net(x, t, cond)
    assert (net(x + 0.5, t, cond) - out).abs().max() > 1e-4
    assert (net(x, t * 0.5, cond) - out).abs().max() > 1e-4
    assert (net(x, t, cond + 0.5) - out).abs().max() > 1e-4


@pytest.mark.parametrize("name", BACKBONES)
def test_samples_are_independent(name):
    """The Jacobian of the batch output in the batch's noisy actions, times and conditions is block-diagonal:
    sample i depends on sample i only (the contraction term's per-sample Jacobians rely on it)."""
    net = _backbone(name).double()
    x, t, cond = _inputs(batch=3, dtype=torch.float64)
    jac_x, jac_t, jac_cond = torch.autograd.functional.jacobian(net, (x, t, cond))
    # [B, out, B, in]: the (i, j) block is d out_i / d in_j
    for jac in (jac_x, jac_t.unsqueeze(-1), jac_cond):
        for i in range(3):
            for j in range(3):
                block = jac[i, :, j]
                if i == j:
                    assert block.abs().max() > 1e-6, (i, j)
                else:
                    assert torch.equal(block, torch.zeros_like(block)), (i, j)


@pytest.mark.parametrize("name", BACKBONES)
def test_gradients_reach_every_parameter(name):
    net = _backbone(name)
    x, t, cond = _inputs(batch=8)
    target = torch.randn(8, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    (net(x, t, cond) - target).pow(2).mean().backward()
    for pname, p in net.named_parameters():
        assert p.grad is not None, pname
        assert torch.isfinite(p.grad).all(), pname
        assert p.grad.abs().sum() > 0, pname


@pytest.mark.parametrize("name", BACKBONES)
def test_bad_shapes_raise(name):
    net = _backbone(name)
    x, t, cond = _inputs()
    with pytest.raises(ValueError, match=r"noisy_action must have shape \[B, 8\], got \(5, 7\)"):
        net(x[:, :7], t, cond)
    with pytest.raises(ValueError, match=r"noisy_action must have shape \[B, 8\], got \(5, 4, 2\)"):
        net(x.reshape(5, *ACTION_SHAPE), t, cond)  # a chunk is passed flat
    with pytest.raises(ValueError, match="noisy_action"):
        net(x[0], t[:1], cond[:1])
    with pytest.raises(ValueError, match=r"t must hold one time per sample \(5\), got shape \(4,\)"):
        net(x, t[:4], cond)
    with pytest.raises(ValueError, match=r"condition must have shape \[5, 4\], got \(5, 3\)"):
        net(x, t, cond[:, :3])
    with pytest.raises(ValueError, match=r"condition must have shape \[5, 4\], got None"):
        net(x, t, None)


# --- the MLPs --------------------------------------------------------------------------------------------

def test_residual_mlp_size_at_robomimic_dims():
    # DBC's PearceMlp is "about 0.8M parameters" (docs/method.md, 'Baseline settings'); action 7, obs 19 x history 2
    net = ResidualMLPDenoiser(action_dim=7, cond_dim=38)
    n = sum(p.numel() for p in net.parameters())
    assert 0.6e6 < n < 1.0e6, n
    assert n == 773688  # documented in the test report; changes here should be deliberate


def test_dql_mlp_architecture():
    net = DQLMLPDenoiser(action_dim=6, cond_dim=17)
    linears = [m for m in net.mlp if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [256, 256, 256, 6]
    assert linears[0].in_features == 6 + 16 + 17
    assert sum(isinstance(m, Mish) for m in net.mlp) == 3  # torchrl_cdp's Mish: same function, faster CPU kernels


def test_sinusoidal_time_embedding():
    emb = SinusoidalTimeEmbedding(8)
    t = torch.tensor([0.0, 0.25, 1.0])
    out = emb(t)
    assert out.shape == (3, 8)
    torch.testing.assert_close(out[0], torch.cat([torch.zeros(4), torch.ones(4)]))
    freqs = torch.exp(-math.log(10000.0) * torch.arange(4) / 3)
    torch.testing.assert_close(out[1, :4], torch.sin(250.0 * freqs))
    torch.testing.assert_close(out[1, 4:], torch.cos(250.0 * freqs))
    # distinct times give distinct embeddings
    assert (emb(torch.tensor([0.5])) - emb(torch.tensor([0.501]))).abs().max() > 1e-3
    with pytest.raises(ValueError, match="even"):
        SinusoidalTimeEmbedding(7)


def test_make_denoiser():
    net = make_denoiser("residual_mlp", 2, 3, hidden_dim=16, num_layers=2)
    assert isinstance(net, ResidualMLPDenoiser) and len(net.layers) == 1
    assert isinstance(make_denoiser("dql_mlp", 2), DQLMLPDenoiser)
    with pytest.raises(ValueError, match="unknown denoiser 'transformer'.*dql_mlp.*residual_mlp"):
        make_denoiser("transformer", 2)


@pytest.mark.parametrize("cond_dim", [5, 0])
@pytest.mark.parametrize("cls, kwargs", [(DQLMLPDenoiser, dict(hidden_dim=32)),
                                         (ResidualMLPDenoiser, dict(hidden_dim=32, time_dim=8, num_layers=3))])
def test_forward_with_jacobian_equals_autograd_in_value_and_parameter_gradient(cls, kwargs, cond_dim):
    """The forward-tangent Jacobian of the MLP backbones (the contraction term's exact path) against autograd's,
    float64: the output, the Jacobian and the gradient of a function of the Jacobian in every parameter."""
    from torchrl_cdp.contraction import batched_jacobian

    torch.manual_seed(0)
    net = cls(3, cond_dim, **kwargs).double()
    x, t = torch.randn(6, 3, dtype=torch.float64), torch.rand(6, dtype=torch.float64)
    c = torch.randn(6, cond_dim, dtype=torch.float64) if cond_dim else None
    out, jac = net.forward_with_jacobian(x, t, c)
    ref = batched_jacobian(lambda u: net(u, t, c), x)
    assert jac.shape == (6, 3, 3)
    torch.testing.assert_close(out, net(x, t, c), rtol=0, atol=1e-14)
    torch.testing.assert_close(jac, ref, rtol=0, atol=1e-12)
    params = list(net.parameters())
    g = torch.autograd.grad((jac + jac.transpose(1, 2)).square().sum(), params, allow_unused=True, materialize_grads=True)
    g_ref = torch.autograd.grad((ref + ref.transpose(1, 2)).square().sum(), params, allow_unused=True,
                                materialize_grads=True)
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
