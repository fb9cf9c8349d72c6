"""DBCLoss / EDPLoss / IDQLLoss take the recipe's ``time_distribution`` and ``loss_weighting`` keywords."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss, EDPLoss
from torchrl_cdp.diffusion.training_times import PowerTime
from torchrl_cdp.modules import make_qvalue_network
from torchrl_cdp.modules.idql import make_value_network
from torchrl_cdp.objectives import IDQLLoss


class CountingPower(PowerTime):
    """``power:3`` that records the times it hands out."""

    def __init__(self):
        super().__init__(3.0)
        self.drawn = []

    def sample(self, *args, **kwargs):
        t = super().sample(*args, **kwargs)
        self.drawn.append(t)
        return t


def _actor():
    return ContractiveDiffusionActor(2, 3, num_steps=3, action_low=-1.0, action_high=1.0,
                                     denoiser_kwargs={"hidden_dim": 16})


def _losses(**kwargs):
    actor = _actor()
    yield DBCLoss(actor, **kwargs)
    yield EDPLoss(_actor(), make_qvalue_network(3, 2, hidden_dim=16), **kwargs)
    yield IDQLLoss(_actor(), make_qvalue_network(3, 2, hidden_dim=16), make_value_network(3, hidden_dim=16), **kwargs)


def _batch(n=64):
    return TensorDict({"observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
                       "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
                                "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def test_losses_draw_from_the_given_distribution():
    dist = CountingPower()
    for loss in _losses(time_distribution=dist):
        dist.drawn.clear()
        out = loss(_batch())
        assert "loss_diffusion" in out.keys()
        assert len(dist.drawn) == 1 and dist.drawn[0].shape == (64,), type(loss).__name__


def test_default_is_uniform_and_bad_values_fail_at_construction():
    for loss in _losses():
        assert loss.diffusion_options["time_distribution"].name == "uniform"
        assert loss.diffusion_options["loss_weighting"] == "none"
    with pytest.raises(ValueError, match="unknown time_distribution"):
        list(_losses(time_distribution="gauss"))
    with pytest.raises(ValueError, match="unknown loss_weighting"):
        DBCLoss(_actor(), loss_weighting="snr")


def test_weighting_changes_the_diffusion_loss():
    torch.manual_seed(0)
    batch = _batch()
    actor = _actor()
    plain = DBCLoss(actor, time_distribution="logsnr")
    weighted = DBCLoss(actor, time_distribution="logsnr", loss_weighting="min_snr:1")
    torch.manual_seed(1)
    a = plain(batch)["loss_diffusion"].detach()
    torch.manual_seed(1)
    b = weighted(batch)["loss_diffusion"].detach()
    assert float(b) < float(a)  # min(SNR, 1) / SNR <= 1 for epsilon prediction, < 1 wherever SNR > 1
