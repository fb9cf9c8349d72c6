"""QSelectionActor's selection schedule: plain samples before ``selection_start``, a temperature ramp after."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.modules import QSelectionActor, make_qvalue_network


def _policy(**kwargs):
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(2, 3, num_steps=3, action_low=-1.0, action_high=1.0,
                                      denoiser_kwargs={"hidden_dim": 16})
    q = make_qvalue_network(3, 2, hidden_dim=16)
    return QSelectionActor(actor, q, num_candidates=8, **kwargs)


def test_temperature_schedule():
    policy = _policy(temperature=300.0, selection_start=1000, selection_warmup=2000)
    expected = {None: 300.0, 0: 0.0, 999: 0.0, 1000: 0.0, 2000: 150.0, 3000: 300.0, 10_000: 300.0}
    for step, temp in expected.items():
        policy.training_step = step
        assert policy.current_temperature() == pytest.approx(temp)
        assert policy.selects() == (step is None or step >= 1000)
    argmax = _policy(temperature=None, selection_start=10)
    argmax.training_step = 50
    assert argmax.current_temperature() is None and argmax.selects()
    no_ramp = _policy(temperature=5.0, selection_start=10)
    no_ramp.training_step = 10
    assert no_ramp.current_temperature() == 5.0


def test_before_selection_start_the_actor_samples_alone():
    """A young critic is never called: the action is the actor's own sample from the same noise."""
    policy = _policy(temperature=300.0, selection_start=100)
    calls = []
    policy.qvalue_network.register_forward_hook(lambda *args: calls.append(1))
    obs = torch.randn(5, 3)
    policy.training_step = 99
    torch.manual_seed(3)
    out = policy(TensorDict({"observation": obs}, [5]))["action"]
    torch.manual_seed(3)
    with set_exploration_type(ExplorationType.RANDOM):
        plain = policy.actor.sample(obs)
    assert torch.equal(out, plain) and not calls
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # the actor's deterministic sample (zero latent)
        det = policy(TensorDict({"observation": obs}, [5]))["action"]
        assert torch.equal(det, policy.actor.sample(obs))
    policy.training_step = 100
    policy(TensorDict({"observation": obs}, [5]))
    assert calls  # from selection_start on, the critic scores the candidates


def test_ramp_from_uniform_pick_to_the_critic_choice():
    """Temperature 0 at the start of the ramp picks every candidate equally often whatever Q says; at the end
    of the ramp the candidate Q prefers by a wide margin is always kept."""
    policy = _policy(temperature=300.0, selection_start=0, selection_warmup=100)
    states, n = 400, policy.num_candidates
    candidates = (torch.arange(n, dtype=torch.float32) / 10).reshape(1, n, 1).expand(states, n, 2).contiguous()
    policy.actor.sample = lambda observation, num_samples=None, **kw: candidates  # candidate k is (k/10, k/10)
    policy.scores = lambda td, c: torch.zeros(states, n).index_fill_(1, torch.tensor([3]), 1.0)  # Q prefers k = 3
    td = TensorDict({"observation": torch.zeros(states, 3)}, [states])
    torch.manual_seed(0)
    policy.training_step = 0
    picked = (policy(td.clone())["action"][:, 0] * 10).round().long()
    counts = torch.bincount(picked, minlength=n)
    assert int(counts.min()) > 25 and int(counts[3]) < 80  # 50 expected for each index
    policy.training_step = 100
    picked = (policy(td.clone())["action"][:, 0] * 10).round().long()
    assert bool((picked == 3).all())


@pytest.mark.parametrize("kwargs, match", [
    ({"selection_start": -1}, "selection_start"), ({"selection_warmup": 1.5}, "selection_warmup"),
    ({"selection_start": True}, "selection_start"),
])
def test_bad_schedule(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _policy(**kwargs)
