"""torchrl_cdp.nn.activations: the same function as PyTorch's, with first and second derivatives."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from torchrl_cdp.nn import Mish, mish


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mish_matches_torch_over_a_wide_range(dtype):
    x = torch.cat([torch.linspace(-100, 100, 2001, dtype=dtype), torch.tensor([-1e4, -30.0, 19.9, 20.0, 20.1, 1e4],
                                                                               dtype=dtype)])
    torch.testing.assert_close(mish(x), F.mish(x), atol=1e-6, rtol=1e-6)


def test_mish_first_and_second_derivatives_match_torch_and_are_finite():
    x = torch.cat([torch.linspace(-40, 40, 801), torch.tensor([-1e4, 1e4, 88.0, 90.0])]).requires_grad_()
    (g_ours,) = torch.autograd.grad(mish(x).sum(), x, create_graph=True)
    (g_torch,) = torch.autograd.grad(F.mish(x).sum(), x, create_graph=True)
    torch.testing.assert_close(g_ours, g_torch, atol=1e-5, rtol=1e-5)
    (h_ours,) = torch.autograd.grad(g_ours.sum(), x)
    (h_torch,) = torch.autograd.grad(g_torch.sum(), x)
    assert torch.isfinite(g_ours).all() and torch.isfinite(h_ours).all()
    # PyTorch's own second derivative is NaN at x = 88 and 90 (exp overflows in mish_backward's graph)
    ok = torch.isfinite(h_torch)
    assert (~ok).sum() <= 2
    torch.testing.assert_close(h_ours[ok], h_torch[ok], atol=1e-5, rtol=1e-4)


def test_mish_gradcheck_and_gradgradcheck():
    x = (torch.randn(32, dtype=torch.float64) * 5).requires_grad_()
    assert torch.autograd.gradcheck(mish, (x,))
    assert torch.autograd.gradgradcheck(mish, (x,))


def test_mish_module_is_a_drop_in_replacement():
    layer = Mish()
    assert list(layer.parameters()) == [] and layer.state_dict() == {}
    x = torch.randn(4, 8)
    torch.testing.assert_close(layer(x), torch.nn.Mish()(x))
