"""Same seed, same results: 100 seeded CPU training steps give identical losses twice (issue 5, item 4)."""
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss, EDPLoss, make_qvalue_network


def _buffer(seed, n=512, obs_dim=4, act_dim=2):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    data = TensorDict({
        "observation": obs,
        "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
        "next": TensorDict({
            "observation": obs + 0.1 * torch.randn(n, obs_dim, generator=g),
            "reward": torch.randn(n, 1, generator=g),
            "done": torch.zeros(n, 1, dtype=torch.bool),
            "terminated": torch.zeros(n, 1, dtype=torch.bool),
        }, batch_size=[n]),
    }, batch_size=[n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=RandomSampler(), batch_size=64)
    rb.extend(data)
    return rb


def _actor(num_steps):
    return ContractiveDiffusionActor(2, 4, spec=Bounded(-1.0, 1.0, shape=(2,)), num_steps=num_steps,
                                     denoiser_kwargs={"hidden_dim": 32})


def _train(make_loss, keys, seed, steps=100):
    """``steps`` Adam steps of ``make_loss()`` on a seeded buffer; the logged losses and final parameters."""
    torch.manual_seed(seed)
    rb = _buffer(seed)
    loss_fn = make_loss()
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        out = loss_fn(rb.sample())
        loss = sum(out[k] for k in keys)
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(torch.stack([out[k].detach() for k in keys]))
    return torch.stack(losses), torch.cat([p.detach().flatten() for p in loss_fn.parameters()])


def _run_dbc(seed):
    return _train(lambda: DBCLoss(_actor(5), contraction=dict(coef=1.0)), ("loss_diffusion", "loss_contraction"), seed)


def _run_edp(seed):
    return _train(lambda: EDPLoss(_actor(3), make_qvalue_network(4, 2, hidden_dim=32), contraction=dict(coef=0.1)),
                  ("loss_actor", "loss_qvalue"), seed)


def test_dbc_cdp_training_is_deterministic():
    (l1, p1), (l2, p2) = _run_dbc(3), _run_dbc(3)
    assert torch.isfinite(l1).all()
    assert torch.equal(l1, l2) and torch.equal(p1, p2)
    l3, _ = _run_dbc(4)
    assert not torch.equal(l1, l3)  # a different seed does change the run


def test_edp_cdp_training_is_deterministic():
    (l1, p1), (l2, p2) = _run_edp(3), _run_edp(3)
    assert torch.isfinite(l1).all()
    assert torch.equal(l1, l2) and torch.equal(p1, p2)
