"""Denoiser backbones: shapes, gradients, input validation, sizes."""
import math

import pytest
import torch

from torchrl_cdp.nn import DENOISERS, DQLMLPDenoiser, Mish, ResidualMLPDenoiser, SinusoidalTimeEmbedding, make_denoiser




SMALL = {"hidden_dim": 32}


def _inputs(batch=5, action_dim=3, cond_dim=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, action_dim, generator=gen)
    t = torch.rand(batch, generator=gen) * 0.99 + 0.01
    cond = torch.randn(batch, cond_dim, generator=gen) if cond_dim else None
    return x, t, cond


@pytest.mark.parametrize("name", sorted(DENOISERS))
@pytest.mark.parametrize("cond_dim", [0, 4])
def test_output_shape(name, cond_dim):
    torch.manual_seed(0)
    net = make_denoiser(name, action_dim=3, cond_dim=cond_dim, **SMALL)
    x, t, cond = _inputs(cond_dim=cond_dim)
    out = net(x, t, cond)
    assert out.shape == (5, 3)
    assert torch.isfinite(out).all()
    # t as [B, 1] is accepted and means the same
    torch.testing.assert_close(net(x, t.unsqueeze(-1), cond), out)


@pytest.mark.parametrize("name", sorted(DENOISERS))
def test_output_depends_on_every_input(name):
    torch.manual_seed(0)
    net = make_denoiser(name, action_dim=3, cond_dim=4, **SMALL)
    x, t, cond = _inputs()
    out = net(x, t, cond)
    assert (net(x + 0.5, t, cond) - out).abs().max() > 1e-4
    assert (net(x, t * 0.5, cond) - out).abs().max() > 1e-4
    assert (net(x, t, cond + 0.5) - out).abs().max() > 1e-4


@pytest.mark.parametrize("name", sorted(DENOISERS))
def test_samples_are_independent(name):
    # the Jacobian code assumes sample i of the output depends on sample i of the input only
    torch.manual_seed(0)
    net = make_denoiser(name, action_dim=3, cond_dim=4, **SMALL)
    x, t, cond = _inputs()
    out = net(x, t, cond)
    x2 = x.clone()
    x2[0] += 1.0
    out2 = net(x2, t, cond)
    torch.testing.assert_close(out2[1:], out[1:])
    assert (out2[0] - out[0]).abs().max() > 1e-4


@pytest.mark.parametrize("name", sorted(DENOISERS))
def test_gradients_reach_every_parameter(name):
    torch.manual_seed(0)
    net = make_denoiser(name, action_dim=3, cond_dim=4, **SMALL)
    x, t, cond = _inputs()
    net(x, t, cond).pow(2).sum().backward()
    for pname, p in net.named_parameters():
        assert p.grad is not None, pname
        assert torch.isfinite(p.grad).all(), pname
        assert p.grad.abs().sum() > 0, pname


@pytest.mark.parametrize("name", sorted(DENOISERS))
def test_bad_shapes_raise(name):
    net = make_denoiser(name, action_dim=3, cond_dim=4, **SMALL)
    x, t, cond = _inputs()
    with pytest.raises(ValueError, match=r"noisy_action must have shape \[B, 3\], got \(5, 2\)"):
        net(x[:, :2], t, cond)
    with pytest.raises(ValueError, match="noisy_action"):
        net(x[0], t[:1], cond[:1])
    with pytest.raises(ValueError, match=r"t must hold one time per sample \(5\), got shape \(4,\)"):
        net(x, t[:4], cond)
    with pytest.raises(ValueError, match=r"condition must have shape \[5, 4\], got \(5, 3\)"):
        net(x, t, cond[:, :3])
    with pytest.raises(ValueError, match=r"condition must have shape \[5, 4\], got None"):
        net(x, t, None)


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
