"""FQL (flow Q-learning) through TorchRL's FQLLoss (torchrl >= 0.15): the builder's networks and errors, a few
seeded training steps on a local PointMaze dataset, and one evaluation episode of its one-step policy; with
torchrl 0.14 the builder names the version it needs."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torchrl.objectives
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cdp.data import (
    ObservationNormStats,
    ensure_pointmaze_dataset,
    load_minari_transitions,
    make_offline_replay_buffer,
    normalize_observations,
)
from torchrl_cdp.envs import evaluate_policy, make_eval_env
from torchrl_cdp.modules.offline_baselines import fql_unavailable, make_fql_loss, make_fql_policy

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "offline_rl"
NO_FQL = fql_unavailable()
needs_fql = pytest.mark.skipif(NO_FQL is not None, reason=str(NO_FQL))
SMALL = {"hidden_dim": 32, "num_layers": 2, "critic_hidden_dim": 32, "critic_num_layers": 2}
LOSS_KEYS = ("loss_flow", "loss_actor", "loss_qvalue")


def _spec(n=2, low=-1.0, high=1.0):
    return Bounded(torch.full((n,), low), torch.full((n,), high), (n,))


@pytest.fixture(scope="module")
def pointmaze(tmp_path_factory):
    """(root, dataset id, normalised transitions, their stats) of a 600-step local UMaze dataset (2 episodes)."""
    root = tmp_path_factory.mktemp("minari_fql")
    dataset_id = ensure_pointmaze_dataset("umaze", 600, root, num_reference_episodes=1, progress=False)
    transitions = load_minari_transitions(dataset_id, root=root)
    stats = ObservationNormStats.from_transitions(transitions)
    return root, dataset_id, normalize_observations(transitions, stats), stats


def _train(transitions, steps, seed=0):
    """``steps`` seeded updates of a small FQL on ``transitions``; returns the loss, the per-step losses and the
    gradient norms of the three networks' parameters (not their action-bound buffers) at the last step."""
    torch.manual_seed(seed)
    loss = make_fql_loss(transitions["observation"].shape[-1], 2, _spec(), **SMALL)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = make_offline_replay_buffer(transitions, batch_size=64)
    buffer.set_rng(torch.Generator().manual_seed(seed))
    from torchrl.objectives import SoftUpdate

    updater = SoftUpdate(loss, tau=0.005)
    history, grads = [], {}
    for _ in range(steps):
        out = loss(buffer.sample())
        sum(out[key] for key in LOSS_KEYS).backward()
        grads = {name: torch.cat([p.grad.flatten() for p in params.values(True, True) if p.requires_grad]).norm().item()
                 for name, params in (("flow", loss.flow_policy_params), ("actor", loss.actor_network_params),
                                      ("qvalue", loss.qvalue_network_params))}
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        updater.step()
        history.append({key: out[key].item() for key in LOSS_KEYS})
    return loss, history, grads


def test_without_fqlloss_the_builder_names_the_torchrl_it_needs(monkeypatch):
    # real with torchrl 0.14; with 0.15 FQLLoss is hidden as if it were not there
    if NO_FQL is None:
        monkeypatch.delattr(torchrl.objectives, "FQLLoss")
    with pytest.raises(ImportError, match=r"FQL needs torchrl>=0.15 .*FQLLoss.* but torchrl \S+ is installed"):
        make_fql_loss(3, 2, _spec())
    with pytest.raises(ImportError, match=r"torchrl>=0\.15"):
        make_fql_policy(None)


@needs_fql
def test_builds_torchrls_fqlloss_with_the_papers_networks():
    from torchrl.modules import FlowMatchingPolicy, OneStepPolicy
    from torchrl.objectives import FQLLoss

    loss = make_fql_loss(4, 2, _spec())
    assert type(loss) is FQLLoss
    assert isinstance(loss.flow_policy, FlowMatchingPolicy) and isinstance(loss.actor_network, OneStepPolicy)
    assert loss.flow_policy.module.num_steps == 10 and loss.alpha == 10.0 and loss.q_aggregation == "mean"
    linears = [m for m in loss.actor_network.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [512] * 4 + [2] and linears[0].in_features == 4 + 2
    velocity = [m for m in loss.flow_policy.modules() if isinstance(m, torch.nn.Linear)]
    assert velocity[0].in_features == 4 + 2 + 1  # observation, action, time
    assert loss.qvalue_network_params.batch_size == torch.Size([2])  # the ensemble of two critics
    assert loss.value_estimator.gamma == pytest.approx(0.99)
    assert set(loss.in_keys) == {"observation", "action", ("next", "observation"), ("next", "reward"),
                                 ("next", "done"), ("next", "terminated")}
    policy = make_fql_policy(loss)
    assert policy is loss.actor_network
    # the policy holds the very tensors the loss trains (and loads from a checkpoint)
    assert {p.data_ptr() for p in policy.parameters()} <= {
        v.data_ptr() for v in loss.actor_network_params.values(True, True)}


@needs_fql
def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match=r"FQL acts in \[-1, 1\].*low=\[-2.0, -2.0\], high=\[2.0, 2.0\]"):
        make_fql_loss(3, 2, _spec(low=-2.0, high=2.0))
    with pytest.raises(ValueError, match="alpha .* must be >= 0, got -1"):
        make_fql_loss(3, 2, _spec(), alpha=-1)
    with pytest.raises(ValueError, match="num_flow_steps must be an int >= 1, got 0"):
        make_fql_loss(3, 2, _spec(), num_flow_steps=0)
    with pytest.raises(ValueError, match="critic_num_layers must be an int >= 1, got 0"):
        make_fql_loss(3, 2, _spec(), critic_num_layers=0)
    with pytest.raises(ValueError, match="q_aggregation must be 'mean' or 'min'"):
        make_fql_loss(3, 2, _spec(), q_aggregation="max", **SMALL)
    with pytest.raises(ValueError, match=r"spec has shape \(3,\) but action_dim is 2"):
        make_fql_loss(3, 2, _spec(3))
    with pytest.raises(TypeError, match="loss must be a torchrl.objectives.FQLLoss"):
        make_fql_policy(torch.nn.Linear(2, 2))


@needs_fql
def test_trains_on_a_local_pointmaze_dataset_seeded(pointmaze):
    _, _, transitions, _ = pointmaze
    loss, history, grads = _train(transitions, 60)
    assert all(math.isfinite(value) for row in history for value in row.values())
    assert all(math.isfinite(norm) and norm > 0 for norm in grads.values()), grads
    first, last = (sum(row["loss_flow"] for row in rows) / len(rows) for rows in (history[:10], history[-10:]))
    assert last < first, (first, last)  # the flow fits the dataset's actions
    # same seed, same run
    _, again, _ = _train(transitions, 5)
    assert again == history[:5]


@needs_fql
def test_one_step_policy_is_evaluated_in_pointmaze(pointmaze):
    root, dataset_id, transitions, stats = pointmaze
    loss, _, _ = _train(transitions, 3)
    policy = make_fql_policy(loss)
    env = make_eval_env(dataset_id, obs_stats=stats, num_envs=1, max_episode_steps=20, root=root)
    try:
        result = evaluate_policy(policy, env, 1, seed=0)
    finally:
        env.close()
    assert result["num_episodes"] == 1 and 1 <= result["length_mean"] <= 20
    assert math.isfinite(result["return_mean"]) and 0.0 <= result["success_rate"] <= 1.0
    td = policy(TensorDict({"observation": transitions["observation"][:5]}, [5]))
    assert td["action"].shape == (5, 2) and bool(td["action"].abs().max() <= 1)


def test_algo_fql_config_has_fqls_settings_and_builds():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(EXAMPLE), version_base="1.3"):
        cfg = compose("config", overrides=["algo=fql"])
    assert cfg.algo.name == "fql" and float(cfg.contraction.coef) == 0.0
    fql = cfg.fql
    assert (fql.flow_steps, fql.alpha, fql.num_qvalue_nets, fql.q_aggregation) == (10, 10.0, 2, "mean")
    assert fql.normalize_q_loss is False and fql.num_layers == fql.critic_num_layers == 4
    # what FQL shares with the other rows: batch 256, discount 0.99, target rate 0.005
    assert (cfg.replay_buffer.batch_size, cfg.loss.gamma, cfg.loss.ema_decay) == (256, 0.99, 0.995)
    kwargs = dict(hidden_dim=fql.hidden_dim, num_layers=fql.num_layers, critic_hidden_dim=fql.critic_hidden_dim,
                  critic_num_layers=fql.critic_num_layers, num_flow_steps=fql.flow_steps, alpha=fql.alpha,
                  num_qvalue_nets=fql.num_qvalue_nets, q_aggregation=fql.q_aggregation,
                  normalize_q_loss=fql.normalize_q_loss, gamma=cfg.loss.gamma)
    if NO_FQL is not None:
        with pytest.raises(ImportError, match=r"torchrl>=0\.15"):
            make_fql_loss(4, 2, _spec(), **kwargs)
        return
    loss = make_fql_loss(4, 2, _spec(), **kwargs)
    assert loss.flow_policy.module.num_steps == fql.flow_steps and loss.alpha == fql.alpha
