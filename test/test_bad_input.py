"""What every public entry point does with bad input: the README's "Bad input" table, one test per cell.

Test ``test_<row>_<column>`` backs the cell of row ``<row>`` (the bold name in the table's first
column) and column ``<column>``: ``shape`` (wrong shape), ``key`` (wrong key or name), ``dtype``
(wrong dtype or type), ``nan`` (NaN / inf), ``range`` (out-of-range action, or for entry points
without actions an out-of-range argument) and ``empty`` (empty dataset, batch or file). The cases
of a cell are its parameter ids. A case marked ``xfail(strict=True)`` is written as the behaviour we
want; its cell carries a ✗ and says what happens today. :func:`test_readme_table_matches_tests`
keeps the table and this file in step (every non-"n/a" cell has its test, every test its cell, ✗
exactly where a case is xfail).
"""
from __future__ import annotations

import functools
import inspect
import re
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss, EDPLoss, EMA, QSelectionActor, make_qvalue_network
from torchrl_cdp.checkpoint import CheckpointError, CheckpointManager, load_checkpoint, load_state_into, \
    save_checkpoint, state_of
from torchrl_cdp.contraction import STEP_MAP_TYPES, ContractionConfig, batched_jacobian, contraction_penalty, penalty_times
from torchrl_cdp.data import (ObservationNormStats, add_action_noise, load_d4rl_replay_buffer, load_d4rl_transitions,
                              load_minari_replay_buffer, load_minari_transitions, make_offline_replay_buffer,
                              normalize_observations, prepare_transitions, reward_family, scale_rewards,
                              select_episodes)
from torchrl_cdp.data.paths import minari_datasets_path
from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset
from torchrl_cdp.diffusion import SAMPLERS, get_sampler, make_schedule, sample_dpmsolver_2m
from torchrl_cdp.envs import (d4rl_reference_scores, episode_statistics, evaluate_policy, make_eval_env,
                              normalized_score, reference_scores)
from torchrl_cdp.export import PolicyFileError, export_policy, load_policy

REPO = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")
OBS, ACT = 3, 2


def XFAIL(reason):  # noqa: N802 - reads as a mark
    return pytest.mark.xfail(strict=True, reason=reason)


# --- shared, read-only objects (built once; no test mutates them) --------------------------------

@functools.lru_cache(maxsize=None)
def _actor():
    torch.manual_seed(0)
    return ContractiveDiffusionActor(ACT, OBS, num_steps=3, spec=Bounded(-1.0, 1.0, shape=(ACT,)),
                                     denoiser_kwargs=dict(hidden_dim=16))


@functools.lru_cache(maxsize=None)
def _qnet():
    torch.manual_seed(1)
    return make_qvalue_network(OBS, ACT, hidden_dim=16)


@functools.lru_cache(maxsize=None)
def _dbc():
    return DBCLoss(_actor())


@functools.lru_cache(maxsize=None)
def _edp():
    return EDPLoss(_actor(), _qnet())


def _td(batch=(4,), **entries):
    td = TensorDict({}, batch_size=list(batch))
    for key, value in entries.items():
        td.set(tuple(key.split("__")) if "__" in key else key, value)
    return td


def _obs(n=4, value=None, dtype=torch.float32):
    return torch.randn(n, OBS).to(dtype) if value is None else torch.full((n, OBS), value, dtype=dtype)


def _dbc_batch(n=8, **over):
    entries = {"observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 2 - 1}
    entries.update(over)
    return _td((n,), **entries)


def _edp_batch(n=8, **over):
    """An EDP batch; ``next__reward=...`` sets ("next", "reward"), ``name=None`` drops an entry."""
    entries = {"observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 2 - 1,
               "next__observation": torch.randn(n, OBS), "next__reward": torch.randn(n, 1),
               "next__done": torch.zeros(n, 1, dtype=torch.bool),
               "next__terminated": torch.zeros(n, 1, dtype=torch.bool)}
    entries.update(over)
    return _td((n,), **{k: v for k, v in entries.items() if v is not None})


def _transitions(n=4, **over):
    """Valid offline transitions (the replay-buffer layout); ``key=None`` drops an entry."""
    entries = {"observation": torch.zeros(n, OBS), "action": torch.zeros(n, ACT),
               "episode": torch.arange(n) // 2, "next__observation": torch.zeros(n, OBS),
               "next__reward": torch.arange(n, dtype=torch.float32).reshape(n, 1),
               "next__done": torch.zeros(n, 1, dtype=torch.bool),
               "next__terminated": torch.zeros(n, 1, dtype=torch.bool),
               "next__truncated": torch.zeros(n, 1, dtype=torch.bool)}
    entries.update(over)
    return _td((n,), **{k: v for k, v in entries.items() if v is not None})


# === ContractiveDiffusionActor(tensordict) ========================================================

@pytest.mark.parametrize("shape", [(4, 5), (4, 2)], ids=["[4, 5]", "[4, 2]"])
def test_actor_shape(shape):
    with pytest.raises(ValueError, match=rf"observation must end with shape \(3,\), got \({shape[0]}, {shape[1]}\)"):
        _actor()(_td((4,), observation=torch.randn(shape)))


def test_actor_key():
    with pytest.raises(KeyError, match=r"expected key 'observation' in the input tensordict, found keys \['obs'\]"):
        _actor()(_td((4,), obs=_obs()))


@pytest.mark.parametrize("case", ["int64", "float64"])
def test_actor_dtype(case):
    if case == "int64":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor, got dtype torch.int64"):
            _actor()(_td((4,), observation=torch.ones(4, OBS, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="observation has dtype torch.float64 but the actor's parameters are "
                                             "torch.float32: cast the input"):
            _actor()(_td((4,), observation=_obs(dtype=torch.float64)))


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan", "inf"])
def test_actor_nan(value):
    action = _actor()(_td((4,), observation=_obs(value=value)))["action"]
    assert action.shape == (4, ACT) and torch.isnan(action).all()  # propagated, not checked


@pytest.mark.parametrize("case", ["clamped to the spec", "low > high"])
def test_actor_range(case):
    if case == "clamped to the spec":
        far = torch.full((64, ACT), 50.0) * torch.randn(64, ACT).sign()  # latents far outside N(0, I)
        action = _actor().sample(torch.randn(64, OBS), noise=far)
        assert action.abs().max() <= 1.0 and action.abs().max() == 1.0
    else:
        with pytest.raises(ValueError, match=re.escape("action_low must be <= action_high everywhere, got "
                                                       "action_low=[1.0, 1.0] and action_high=[-1.0, -1.0]")):
            ContractiveDiffusionActor(ACT, OBS, action_low=1.0, action_high=-1.0)


def test_actor_empty():
    assert _actor()(_td((0,), observation=torch.zeros(0, OBS)))["action"].shape == (0, ACT)


# === ContractiveDiffusionActor.sample / denoise / predict_noise ==================================

@pytest.mark.parametrize("case", ["noise count", "noisy action", "t length"])
def test_sample_shape(case):
    actor = _actor()
    if case == "noise count":
        with pytest.raises(ValueError, match="noise holds 6 latents of size 2, expected 4"):
            actor.sample(_obs(), noise=torch.randn(4, 3))
    elif case == "noisy action":
        with pytest.raises(ValueError, match=r"action must end with shape \(2,\), got \(4, 3\)"):
            actor.denoise(torch.randn(4, 3), 0.5, _obs())
    else:
        with pytest.raises(ValueError, match=r"t must hold one time or one per sample \(4\), got shape \(3,\)"):
            actor.denoise(torch.randn(4, ACT), torch.rand(3), _obs())


@pytest.mark.parametrize("case", ["solver", "prediction", "time_spacing"])
def test_sample_key(case):
    if case == "solver":
        with pytest.raises(ValueError, match=r"unknown solver 'rk4'; expected one of \['ddim', 'ddpm'"):
            _actor().sample(_obs(), solver="rk4")
    elif case == "prediction":
        with pytest.raises(ValueError, match="prediction must be one of"):
            ContractiveDiffusionActor(ACT, OBS, prediction="x0")
    else:  # only checked when the first time grid is built
        actor = ContractiveDiffusionActor(ACT, OBS, time_spacing="cubic", num_steps=2)
        with pytest.raises(ValueError, match="spacing must be 'logsnr' or 'uniform', got 'cubic'"):
            actor.sample(_obs())


@pytest.mark.parametrize("case", ["float64 noise", "integer noise", "float64 noisy action"])
def test_sample_dtype(case):
    actor, obs = _actor(), _obs()
    if case == "float64 noise":  # cast to the actor's dtype, as the default latent is (assert_close checks dtype)
        noise = torch.randn(4, ACT)
        torch.testing.assert_close(actor.sample(obs, noise=noise.double()), actor.sample(obs, noise=noise))
    elif case == "integer noise":
        with pytest.raises(ValueError, match="noise must be a floating-point tensor, got dtype torch.int64"):
            actor.sample(obs, noise=torch.ones(4, ACT, dtype=torch.long))
    else:
        with pytest.raises(ValueError, match="action has dtype torch.float64 but the actor's parameters are torch.float32"):
            actor.denoise(torch.randn(4, ACT, dtype=torch.float64), 0.5, obs)


@pytest.mark.parametrize("case", ["nan noise", "nan t"])
def test_sample_nan(case):
    actor = _actor()
    if case == "nan noise":
        out = actor.sample(_obs(), noise=torch.full((4, ACT), NAN))
    else:
        out = actor.denoise(torch.randn(4, ACT), NAN, _obs())
    assert torch.isnan(out).all()  # propagated, not checked


@pytest.mark.parametrize("case", ["num_steps=0", "t outside [t_eps, 1]"])
def test_sample_range(case):
    actor = _actor()
    if case == "num_steps=0":
        with pytest.raises(ValueError, match="num_steps must be an int >= 1, got 0"):
            actor.sample(_obs(), num_steps=0)
    else:  # computed as given: at t = 5 alpha underflows to 0 and a0_hat is not finite
        assert not torch.isfinite(actor.denoise(torch.randn(4, ACT), 5.0, _obs())).all()


@pytest.mark.parametrize("case", ["num_samples=0", "empty batch"])
def test_sample_empty(case):
    if case == "num_samples=0":
        assert _actor().sample(_obs(), num_samples=0).shape == (4, 0, ACT)
    else:
        assert _actor().sample(torch.zeros(0, OBS), num_samples=3).shape == (0, 3, ACT)


# === DBCLoss ======================================================================================

@pytest.mark.parametrize("case", ["action", "observation", "batches differ"])
def test_dbc_shape(case):
    if case == "action":
        batch, match = _dbc_batch(action=torch.randn(8, 3)), r"action must end with shape \(2,\), got \(8, 3\)"
    elif case == "observation":
        batch, match = _dbc_batch(observation=torch.randn(8, 4)), r"observation must end with shape \(3,\)"
    else:
        batch = TensorDict({"observation": torch.randn(8, OBS), "action": torch.randn(6, ACT)}, [])
        match = r"observation batch \(8,\) does not match action batch \(6,\)"
    with pytest.raises(ValueError, match=match):
        _dbc()(batch)


def test_dbc_key():
    with pytest.raises(KeyError, match=r"DBCLoss expected key 'action' .* found \['act', 'observation'\]; use "
                                       r"loss.set_keys"):
        _dbc()(_td((8,), observation=torch.randn(8, OBS), act=torch.randn(8, ACT)))


@pytest.mark.parametrize("case", ["int observation", "int action", "float64 batch"])
def test_dbc_dtype(case):
    if case == "int observation":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor"):
            _dbc()(_dbc_batch(observation=torch.ones(8, OBS, dtype=torch.long)))
    elif case == "int action":
        with pytest.raises(ValueError, match="action must be a floating-point tensor, got dtype torch.int64"):
            _dbc()(_dbc_batch(action=torch.ones(8, ACT, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="has dtype torch.float64 but the actor's parameters are torch.float32"):
            _dbc()(_dbc_batch(observation=torch.randn(8, OBS, dtype=torch.float64),
                              action=torch.rand(8, ACT, dtype=torch.float64)))


@pytest.mark.parametrize("key, value", [("action", NAN), ("observation", INF)], ids=["nan action", "inf observation"])
def test_dbc_nan(key, value):
    batch = _dbc_batch()
    batch[key][0, 0] = value
    with pytest.raises(ValueError, match=f"{key} holds non-finite values"):
        _dbc()(batch)


def test_dbc_range():
    out = _dbc()(_dbc_batch(action=torch.full((8, ACT), 5.0)))  # the actor's bounds are [-1, 1]
    assert torch.isfinite(out["loss_diffusion"])  # used as is: no check against the spec


@pytest.mark.parametrize("case", ["empty batch"])
def test_dbc_empty(case):
    with pytest.raises(ValueError, match=r"empty batch: action has shape \(0, 2\); the loss needs at least one sample"):
        _dbc()(_dbc_batch(0))


# === EDPLoss ======================================================================================

@pytest.mark.parametrize("case", ["action", "next observation", "reward [N, 2]"])
def test_edp_shape(case):
    if case == "action":
        batch, match = _edp_batch(action=torch.randn(8, 3)), r"action must end with the actor's action shape \(2,\)"
    elif case == "next observation":
        batch, match = _edp_batch(next__observation=torch.randn(8, 4)), r"observation must end with shape \(3,\)"
    else:
        batch = _edp_batch(next__reward=torch.randn(8, 2))
        match = re.escape("('next', 'reward') must have shape [8, 1] (one value per transition), got (8, 2)")
    with pytest.raises(ValueError, match=match):
        _edp()(batch)


@pytest.mark.parametrize("key", ["next__reward", "next__terminated", "observation"])
def test_edp_key(key):
    name = repr(tuple(key.split("__")) if "__" in key else key)
    with pytest.raises(KeyError, match=re.escape(f"EDPLoss expected key {name} in the input tensordict")):
        _edp()(_edp_batch(**{key: None}))


@pytest.mark.parametrize("case", ["int reward", "int action", "float done"])
def test_edp_dtype(case):
    if case == "int reward":  # cast by the value estimator
        out = _edp()(_edp_batch(next__reward=torch.ones(8, 1, dtype=torch.long)))
        assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    elif case == "int action":
        with pytest.raises(ValueError, match="action must be a floating-point tensor, got dtype torch.int64"):
            _edp()(_edp_batch(action=torch.ones(8, ACT, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match=re.escape("('next', 'done') must be torch.bool, got torch.float32")):
            _edp()(_edp_batch(next__done=torch.zeros(8, 1), next__terminated=torch.zeros(8, 1)))


@pytest.mark.parametrize("case", ["nan action", "inf observation", "nan reward", "nan next observation"])
def test_edp_nan(case):
    over, match = {
        "nan action": ({"action": torch.full((8, ACT), NAN)}, "action holds non-finite values"),
        "inf observation": ({"observation": _obs(8, INF)}, "observation holds non-finite values"),
        "nan reward": ({"next__reward": torch.full((8, 1), NAN)}, r"\('next', 'reward'\) holds non-finite values"),
        "nan next observation": ({"next__observation": _obs(8, NAN)},
                                 r"\('next', 'observation'\) holds non-finite values"),
    }[case]
    with pytest.raises(ValueError, match=match):
        _edp()(_edp_batch(**over))


def test_edp_range():
    out = _edp()(_edp_batch(action=torch.full((8, ACT), 5.0)))  # the actor's bounds are [-1, 1]
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_qvalue"])  # used as is


@pytest.mark.parametrize("case", ["empty batch"])
def test_edp_empty(case):
    with pytest.raises(ValueError, match=r"empty batch: action has shape \(0, 2\); the loss needs at least one sample"):
        _edp()(_edp_batch(0))


# === QSelectionActor ==============================================================================

@functools.lru_cache(maxsize=None)
def _qsel(temperature=None):
    return QSelectionActor(_actor(), _qnet(), num_candidates=4, temperature=temperature)


def test_qsel_shape():
    with pytest.raises(ValueError, match=r"observation must end with shape \(3,\), got \(5, 4\)"):
        _qsel()(_td((5,), observation=torch.randn(5, 4)))


@pytest.mark.parametrize("case", ["input", "qvalue_network"])
def test_qsel_key(case):
    if case == "input":
        with pytest.raises(KeyError, match=r"QSelectionActor expected key 'observation' .* found \['obs'\]"):
            _qsel()(_td((5,), obs=torch.randn(5, OBS)))
    else:
        with pytest.raises(KeyError, match="lacks the actor's action key 'action'"):
            QSelectionActor(_actor(), make_qvalue_network(OBS, ACT, hidden_dim=8, in_keys=("observation", "act")))


@pytest.mark.parametrize("case", ["int64", "float64"])
def test_qsel_dtype(case):
    if case == "int64":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor"):
            _qsel()(_td((5,), observation=torch.ones(5, OBS, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="observation has dtype torch.float64 but the actor's parameters are torch.float32"):
            _qsel()(_td((5,), observation=_obs(5, dtype=torch.float64)))


def test_qsel_nan():
    action = _qsel()(_td((5,), observation=_obs(5, NAN)))["action"]
    assert action.shape == (5, ACT) and torch.isnan(action).all()  # propagated, not checked


def test_qsel_range():
    action = _qsel(1.0)(_td((200,), observation=100.0 * torch.randn(200, OBS)))["action"]
    assert action.abs().max() <= 1.0  # every candidate is clamped to the actor's bounds


def test_qsel_empty():
    assert _qsel()(_td((0,), observation=torch.zeros(0, OBS)))["action"].shape == (0, ACT)


# === EMA ==========================================================================================

@pytest.mark.parametrize("case", ["source layer resized", "load_state_dict"])
def test_ema_shape(case):
    net = nn.Linear(2, 2)
    ema = EMA(net)
    if case == "source layer resized":  # a [1, 2] weight would broadcast into [2, 2] without the check
        net.weight = nn.Parameter(torch.zeros(1, 2))
        with pytest.raises(ValueError, match=r"'weight' has shape \(1, 2\), the EMA copy \(2, 2\)"):
            ema.update()
    else:
        state = {"module.weight": torch.zeros(3, 2), "module.bias": torch.zeros(2), "num_updates": torch.tensor(0)}
        with pytest.raises(RuntimeError, match="size mismatch for module.weight"):
            ema.load_state_dict(state)


@pytest.mark.parametrize("case", ["source gained a buffer", "load_state_dict"])
def test_ema_key(case):
    net = nn.Linear(2, 2)
    ema = EMA(net)
    if case == "source gained a buffer":
        net.register_buffer("scale", torch.ones(2))
        with pytest.raises(ValueError, match=r"entries added \['scale'\]"):
            ema.update()
    else:
        with pytest.raises(RuntimeError, match='Missing key\\(s\\) in state_dict: "module.bias"'):
            ema.load_state_dict({"module.weight": torch.zeros(2, 2), "num_updates": torch.tensor(0)})


def test_ema_dtype():
    net = nn.Linear(2, 2)
    ema = EMA(net)
    net.double()
    with pytest.raises(ValueError, match="'weight' has dtype torch.float64, the EMA copy torch.float32"):
        ema.update()


def test_ema_nan():
    net = nn.Linear(2, 2)
    ema = EMA(net, decay=0.9)
    with torch.no_grad():
        net.weight.fill_(NAN)
    ema.update()
    assert torch.isnan(ema.module.weight).all() and torch.isfinite(ema.module.bias).all()  # averaged in as is


@pytest.mark.parametrize("kwargs, match", [
    (dict(decay=1.5), r"EMA decay must be in \[0, 1\], got 1.5"),
    (dict(decay=-0.1), r"EMA decay must be in \[0, 1\]"),
    (dict(decay=NAN), r"EMA decay must be in \[0, 1\], got nan"),
    (dict(update_every=0), "update_every must be >= 1"),
], ids=["decay 1.5", "decay -0.1", "decay nan", "update_every 0"])
def test_ema_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EMA(nn.Linear(2, 2), **kwargs)


# === contraction losses and Jacobian helpers ======================================================

SCHED = make_schedule("linear")


def _step(contraction_type, t):
    """A DDIM step's coefficients for the step-map penalties (which bound the sampler's own steps)."""
    if contraction_type not in STEP_MAP_TYPES:
        return {}
    from torchrl_cdp.diffusion import step_map_coefficients

    a, b = step_map_coefficients(SCHED, t, 0.7 * t)
    return {"step_a": a, "step_b": b}


def _eps_net():
    torch.manual_seed(2)
    return nn.Sequential(nn.Linear(ACT, 8), nn.Tanh(), nn.Linear(8, ACT))


@pytest.mark.parametrize("case", ["1-D action", "3-D action", "t length", "jacobian 1-D"])
def test_contraction_shape(case):
    net, t = _eps_net(), torch.rand(8) * 0.9 + 0.05
    if case == "1-D action":
        with pytest.raises(ValueError, match=r"noisy_action must be a \[B, d\] tensor .* got \(2,\)"):
            contraction_penalty(net, torch.randn(ACT), t, SCHED)
    elif case == "3-D action":
        with pytest.raises(ValueError, match=r"noisy_action must be a \[B, d\] tensor \(flatten action chunks"):
            contraction_penalty(net, torch.randn(8, 2, ACT), t, SCHED)
    elif case == "t length":
        with pytest.raises(ValueError, match=r"t must hold one time or one per sample \(8\), got shape \(3,\)"):
            contraction_penalty(net, torch.randn(8, ACT), torch.rand(3), SCHED, ContractionConfig(type="frobenius"))
    else:
        with pytest.raises(ValueError, match=r"x must be a batch of vectors \[B, d\], got shape \(2,\)"):
            batched_jacobian(net, torch.randn(ACT))


@pytest.mark.parametrize("case", ["contraction_type", "estimator", "jacobian mode", "DBCLoss"])
def test_contraction_key(case):
    x, t = torch.randn(4, ACT), torch.rand(4) * 0.9 + 0.05
    with pytest.raises(ValueError, match=r"unknown contraction type|unknown contraction estimator|mode must be"):
        if case == "contraction_type":
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(type="spectral"))
        elif case == "estimator":
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(estimator="approx"))
        elif case == "jacobian mode":
            batched_jacobian(_eps_net(), x, mode="central")
        else:
            DBCLoss(_actor(), contraction=dict(coef=1.0, type="spectral"))


@pytest.mark.parametrize("case", ["penalty", "jacobian"])
def test_contraction_dtype(case):
    x = torch.ones(4, ACT, dtype=torch.long)
    with pytest.raises(ValueError, match="must be a floating-point tensor, got dtype torch.int64"):
        if case == "penalty":
            contraction_penalty(_eps_net(), x, torch.full((4,), 0.5), SCHED)
        else:
            batched_jacobian(_eps_net(), x)


@pytest.mark.parametrize("case, contraction_type", [
    ("nan action", "step_map"), ("nan action", "frobenius"), ("nan action", "eigen"),
    # t enters through alpha, sigma and the step size (frobenius on J_eps sees t only inside eps_fn)
    ("nan t", "step_map"), ("nan t", "frobenius_x0"), ("nan t", "eigen"),
])
def test_contraction_nan(case, contraction_type):
    x, t = torch.randn(4, ACT), torch.full((4,), 0.5)
    if case == "nan action":
        x[0] = NAN
    else:
        t[0] = NAN
    loss, lam = contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(type=contraction_type),
                                    **_step(contraction_type, t))
    assert torch.isnan(loss[0]) and torch.isfinite(loss[1:]).all()  # propagated per sample, not checked


@pytest.mark.parametrize("case", ["threshold -1", "threshold nan", "num_power_iterations 0", "num_probes 0",
                                  "time_fraction 0", "contraction_coef -1", "t = 0"])
def test_contraction_range(case):
    x, t = torch.randn(4, ACT), torch.full((4,), 0.5)
    kwargs = {"threshold -1": dict(threshold=-1.0), "threshold nan": dict(threshold=NAN),
              "num_power_iterations 0": dict(num_power_iterations=0), "num_probes 0": dict(num_probes=0)}
    if case in kwargs:
        with pytest.raises(ValueError, match=r"contraction threshold must be >= 0|num_power_iterations must be >= 1|"
                                             r"num_probes must be >= 1"):
            contraction_penalty(_eps_net(), x, t, SCHED, ContractionConfig(**kwargs[case]))
    elif case == "time_fraction 0":
        with pytest.raises(ValueError, match=r"contraction time_fraction must be in \(0, 1\], got 0.0"):
            penalty_times(t, 0.0, SCHED.t_eps)
    elif case == "contraction_coef -1":
        with pytest.raises(ValueError, match="contraction coef must be >= 0, got -1.0"):
            DBCLoss(_actor(), contraction=dict(coef=-1.0))
    else:  # not checked (it would synchronise): t = 0 is outside (0, 1] and gives NaN
        loss, _ = contraction_penalty(_eps_net(), x, torch.zeros(4), SCHED, ContractionConfig(type="step_map"),
                                      **_step("step_map", torch.zeros(4)))
        assert torch.isnan(loss).all()


@pytest.mark.parametrize("contraction_type", ["step_map", "frobenius", "eigen", "rayleigh_x0"])
def test_contraction_empty(contraction_type):
    loss, lam = contraction_penalty(_eps_net(), torch.zeros(0, ACT), torch.zeros(0), SCHED,
                                    ContractionConfig(type=contraction_type), **_step(contraction_type, torch.zeros(0)))
    assert loss.shape == (0,) and lam.shape == (0,)


# === samplers =====================================================================================

def _x0_fn(x, t):
    return torch.zeros_like(x) + 0.5  # a point mass at 0.5


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
@pytest.mark.parametrize("case", ["2-D grid", "1-entry grid"])
def test_samplers_shape(case, solver):
    ts = SCHED.time_grid(5)
    ts, shape = (ts.reshape(2, 3), "(2, 3)") if case == "2-D grid" else (ts[:1], "(1,)")
    with pytest.raises(ValueError, match=re.escape(f"ts must be a 1-D time grid of at least 2 times (one solver step), "
                                                   f"got shape {shape}")):
        get_sampler(solver)(_x0_fn, torch.randn(4, ACT), ts, SCHED)


def test_samplers_key():
    with pytest.raises(ValueError, match=r"unknown solver 'rk4'; expected one of \['ddim', 'ddpm', 'dpmsolver\+\+_2m', "
                                         r"'euler'\]"):
        get_sampler("rk4")


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_dtype(solver):
    # the latent's dtype wins: a float64 latent on a float32 grid is sampled in float64
    z = torch.randn(4, ACT, dtype=torch.float64)
    kwargs = {"noise": False} if solver == "ddpm" else {}
    out = get_sampler(solver)(_x0_fn, z, SCHED.time_grid(5), SCHED, **kwargs)
    ref = get_sampler(solver)(_x0_fn, z.float(), SCHED.time_grid(5), SCHED, **kwargs)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.float(), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_nan(solver):
    z = torch.randn(4, ACT)
    z[0, 0] = NAN
    out = get_sampler(solver)(lambda x, t: 0.5 * x, z, SCHED.time_grid(5), SCHED)
    assert torch.isnan(out[0]).any() and torch.isfinite(out[1:]).all()  # propagated, not checked


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
@pytest.mark.parametrize("case", ["increasing grid", "grid ends at t = 0"])
def test_samplers_range(case, solver):
    ts = SCHED.time_grid(5).flip(0) if case == "increasing grid" else torch.linspace(1.0, 0.0, 6)
    with pytest.raises(ValueError, match=re.escape("ts must decrease strictly from t_max to a t_end > 0")):
        get_sampler(solver)(_x0_fn, torch.randn(4, ACT), ts, SCHED)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_samplers_empty(solver):
    assert get_sampler(solver)(_x0_fn, torch.zeros(0, ACT), SCHED.time_grid(5), SCHED).shape == (0, ACT)


# === schedules ====================================================================================

@pytest.mark.parametrize("case", ["schedule name", "spacing", "keyword"])
def test_schedules_key(case):
    if case == "schedule name":
        with pytest.raises(ValueError, match=r"unknown schedule 'sigmoid'; expected one of \['cosine', 'linear'\]"):
            make_schedule("sigmoid")
    elif case == "spacing":
        with pytest.raises(ValueError, match="spacing must be 'logsnr' or 'uniform', got 'cubic'"):
            SCHED.time_grid(5, spacing="cubic")
    else:
        with pytest.raises(TypeError, match="unexpected keyword argument 'beta'"):
            make_schedule("linear", beta=1.0)


@pytest.mark.parametrize("case", ["num_steps 2.5", "python float t", "integer t"])
def test_schedules_dtype(case):
    if case == "num_steps 2.5":
        with pytest.raises(ValueError, match="num_steps must be an int >= 1, got 2.5"):
            SCHED.time_grid(2.5)
    elif case == "python float t":
        torch.testing.assert_close(SCHED.alpha(0.5), SCHED.alpha(torch.tensor(0.5)))
        torch.testing.assert_close(SCHED.h(0.5), SCHED.h(torch.tensor(0.5)))
    else:
        out = SCHED.sigma(torch.tensor([1]))
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, SCHED.sigma(torch.tensor([1.0])))


@pytest.mark.parametrize("case", ["nan beta_min", "nan cosine s", "nan t_start", "nan t"])
def test_schedules_nan(case):
    if case == "nan t":
        assert torch.isnan(SCHED.alpha(torch.tensor([NAN]))).all()  # propagated, not checked
        return
    with pytest.raises(ValueError, match="need 0 <= beta_min|need 0 <= s|time grid runs from t_start down"):
        if case == "nan beta_min":
            make_schedule("linear", beta_min=NAN)
        elif case == "nan cosine s":
            make_schedule("cosine", s=NAN)
        else:
            SCHED.time_grid(5, t_start=NAN)


@pytest.mark.parametrize("case", ["beta_min >= beta_max", "cosine s < 0", "cosine t_clip 1", "num_steps 0",
                                  "t_start <= t_end", "t_end 0", "t_start > t_max", "alpha(t > 1)"])
def test_schedules_range(case):
    if case == "alpha(t > 1)":  # computed as given: outside the trained range, not refused
        alpha = SCHED.alpha(torch.tensor([2.0]))
        assert torch.isfinite(alpha).all() and 0 < alpha.item() < SCHED.alpha(torch.tensor([1.0])).item()
        return
    calls = {
        "beta_min >= beta_max": lambda: make_schedule("linear", beta_min=5.0, beta_max=1.0),
        "cosine s < 0": lambda: make_schedule("cosine", s=-1.0),
        "cosine t_clip 1": lambda: make_schedule("cosine", t_clip=1.0),
        "num_steps 0": lambda: SCHED.time_grid(0),
        "t_start <= t_end": lambda: SCHED.time_grid(5, t_start=0.001, t_end=1.0),
        "t_end 0": lambda: SCHED.time_grid(5, t_end=0.0),
        "t_start > t_max": lambda: SCHED.time_grid(5, t_start=2.0),
    }
    with pytest.raises(ValueError, match=r"need 0 <=|num_steps must be an int >= 1|needs 0 < t_end < t_start <= t_max"):
        calls[case]()


# === Minari datasets ==============================================================================

def _minari_dataset(root, name, observations, actions, observation_space=None):
    """A one-episode local Minari dataset written with Minari's own writer; returns its id."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    n = len(actions)
    space = observation_space or gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    episodes = [] if n == 0 else [EpisodeBuffer(
        id=0, seed=0, observations=observations, actions=actions, rewards=np.arange(n, dtype=np.float64),
        terminations=np.zeros(n, bool), truncations=np.zeros(n, bool), infos={})]
    with minari_datasets_path(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            dataset_id=f"test/{name}-v0", buffer=episodes, observation_space=space,
            action_space=gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32), algorithm_name="test", author="test",
            data_format="hdf5")
    return f"test/{name}-v0"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari_bad_input")
    pointmaze = ensure_pointmaze_dataset("umaze", 600, root, num_reference_episodes=1, progress=False)  # 2 episodes
    zeros_obs, zeros_act = np.zeros((5, OBS), np.float32), np.zeros((4, ACT), np.float32)
    import gymnasium as gym
    ids = {
        "pointmaze": pointmaze,
        "out_of_range": _minari_dataset(root, "out-of-range", zeros_obs, np.full((4, ACT), 5.0, np.float32)),
        "nan": _minari_dataset(root, "nan", np.full((5, OBS), np.nan, np.float32), zeros_act),
        "int": _minari_dataset(root, "int", np.arange(15).reshape(5, OBS), zeros_act,
                               gym.spaces.Box(-100, 100, (OBS,), np.int64)),
        "empty": _minari_dataset(root, "empty", zeros_obs[:0], zeros_act[:0]),
        "cut": _minari_dataset(root, "cut", zeros_obs, zeros_act),
    }
    with h5py.File(root / ids["cut"] / "data" / "main_data.hdf5", "a") as file:  # drop the last observation
        observations = file["episode_0/observations"][()]
        del file["episode_0/observations"]
        file["episode_0/observations"] = observations[:-1]
    return root, ids


def test_minari_shape(minari_root):
    root, ids = minari_root
    with pytest.raises(ValueError, match="episode 0 has 4 observations for 4 steps; expected 5"):
        load_minari_transitions(ids["cut"], root=root)


@pytest.mark.parametrize("case", ["dataset id", "observation key"])
def test_minari_key(minari_root, case):
    root, ids = minari_root
    if case == "dataset id":
        with pytest.raises(FileNotFoundError, match=r"Minari dataset 'D4RL/pointmaze/umaze-v9' not found .*"
                                                    r"minari download .*torchrl_cdp.data.generate pointmaze"):
            load_minari_replay_buffer("D4RL/pointmaze/umaze-v9", root=root)
    else:
        with pytest.raises(KeyError, match=r"observation key \('pos',\) not found; available at that level: "
                                           r"\['achieved_goal', 'desired_goal', 'observation'\]"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, observation_keys=["pos"])


@pytest.mark.parametrize("case", ["int observations", "data_fraction str"])
def test_minari_dtype(minari_root, case):
    root, ids = minari_root
    if case == "int observations":
        data = load_minari_replay_buffer(ids["int"], root=root)[:]
        assert data["observation"].dtype == torch.float32 and data["observation"][1].tolist() == [3.0, 4.0, 5.0]
    else:
        with pytest.raises(ValueError, match="data_fraction must be a number in \\(0, 1\\], got '0.5'"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction="0.5")


def test_minari_nan(minari_root):
    root, ids = minari_root
    with pytest.raises(ValueError, match=r"observation holds NaN or inf in 4 of 4 rows \(first at row 0\)"):
        load_minari_replay_buffer(ids["nan"], root=root)


@pytest.mark.parametrize("action_noise", [0.0, 0.1], ids=["no noise: kept", "noise: clipped"])
def test_minari_range(minari_root, action_noise):
    root, ids = minari_root
    action = load_minari_replay_buffer(ids["out_of_range"], root=root, action_noise=action_noise)[:]["action"]
    if action_noise == 0:
        assert (action == 5.0).all()  # out-of-range dataset actions are used as they are
    else:
        assert (action == 1.0).all()  # noise is added, then clipped to action_bounds (-1, 1)


@pytest.mark.parametrize("case", ["zero episodes", "data_fraction 0", "tiny data_fraction"])
def test_minari_empty(minari_root, case):
    root, ids = minari_root
    if case == "zero episodes":
        with pytest.raises(ValueError, match="Minari dataset 'test/empty-v0' has no episodes"):
            load_minari_replay_buffer(ids["empty"], root=root)
    elif case == "data_fraction 0":
        with pytest.raises(ValueError, match=r"data_fraction must be a number in \(0, 1\], got 0"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction=0.0)
    else:  # a fraction that rounds to no episode keeps one whole episode
        assert len(load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction=0.01)) == 300


# === D4RL HDF5 files ==============================================================================

def _d4rl_file(tmp_path, name="test-hopper", n=6, **arrays):
    """A small D4RL-layout HDF5 file; ``key=None`` leaves a key out."""
    base = dict(observations=np.random.default_rng(0).random((n, OBS)), actions=np.zeros((n, ACT)),
                rewards=np.arange(n, dtype=np.float64), terminals=np.zeros(n, bool),
                timeouts=np.array([0, 0, 1] * (n // 3), bool))
    base.update(arrays)
    path = tmp_path / f"{name}.hdf5"
    with h5py.File(path, "w") as file:
        for key, value in base.items():
            if value is not None:
                file[key] = value
    return path


@pytest.mark.parametrize("arrays, match", [
    (dict(actions=np.zeros((5, ACT))), r"D4RL key 'actions' has 5 rows, expected 6"),
    (dict(rewards=np.zeros((6, 2))), r"D4RL 'rewards' must have one value per row \(6\), got shape \(6, 2\)"),
    (dict(next_observations=np.zeros((6, 4))), r"'next_observations' has shape \(6, 4\), expected \(6, 3\)"),
], ids=["row count", "rewards [N, 2]", "next_observations"])
def test_d4rl_shape(tmp_path, arrays, match):
    with pytest.raises(ValueError, match=match):
        load_d4rl_replay_buffer(_d4rl_file(tmp_path, **arrays))


@pytest.mark.parametrize("case", ["missing key", "missing file"])
def test_d4rl_key(tmp_path, case):
    if case == "missing key":
        with pytest.raises(ValueError, match=r"lacks keys \['timeouts'\]; expected \['observations', 'actions', "
                                             r"'rewards', 'terminals', 'timeouts'\]"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, timeouts=None))
    else:
        with pytest.raises(FileNotFoundError, match="D4RL file .* not found; download the original D4RL HDF5 file"):
            load_d4rl_replay_buffer(tmp_path / "hopper-medium-v2.hdf5")


@pytest.mark.parametrize("case", ["string observations", "int observations", "not an HDF5 file"])
def test_d4rl_dtype(tmp_path, case):
    if case == "string observations":
        with pytest.raises(ValueError, match="D4RL key 'observations' must hold real numbers, got dtype"):
            load_d4rl_transitions(_d4rl_file(tmp_path, observations=np.array([b"a"] * 6)))
    elif case == "int observations":
        td = load_d4rl_transitions(_d4rl_file(tmp_path, observations=np.ones((6, OBS), np.int64)))
        assert td["observation"].dtype == torch.float32 and (td["observation"] == 1.0).all()
    else:
        path = tmp_path / "hopper.hdf5"
        path.write_text("not hdf5")
        with pytest.raises(ValueError, match="is not an HDF5 file"):
            load_d4rl_replay_buffer(path)


@pytest.mark.parametrize("key, match", [("rewards", r"\('next', 'reward'\) holds NaN or inf in 1 of 4 rows"),
                                        ("actions", "action holds NaN or inf in 1 of 4 rows")],
                         ids=["nan reward", "inf action"])
def test_d4rl_nan(tmp_path, key, match):
    arrays = {"rewards": np.arange(6, dtype=np.float64), "actions": np.zeros((6, ACT))}
    arrays[key][0] = NAN if key == "rewards" else INF
    with pytest.raises(ValueError, match=match):
        load_d4rl_replay_buffer(_d4rl_file(tmp_path, **{key: arrays[key]}))


@pytest.mark.parametrize("action_noise", [0.0, 0.1], ids=["no noise: kept", "noise: clipped"])
def test_d4rl_range(tmp_path, action_noise):
    path = _d4rl_file(tmp_path, actions=np.full((6, ACT), -5.0))
    action = load_d4rl_replay_buffer(path, action_noise=action_noise)[:]["action"]
    assert (action == (-5.0 if action_noise == 0 else -1.0)).all()


@pytest.mark.parametrize("case", ["zero rows", "one-step episodes"])
def test_d4rl_empty(tmp_path, case):
    if case == "zero rows":
        with pytest.raises(ValueError, match=r"D4RL 'observations' must be a non-empty \[N, obs_dim\] array, got "
                                             r"shape \(0, 3\)"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, n=0))
    else:
        with pytest.raises(ValueError, match="no D4RL row has a known next observation"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, timeouts=np.ones(6, bool)))


# === transforms: data_fraction, action_noise, reward scaling, normalisation stats =================

@pytest.mark.parametrize("case", ["mean vs std", "normalize"])
def test_transforms_shape(case):
    if case == "mean vs std":
        with pytest.raises(ValueError, match=r"mean and std must have the same shape, got \(3,\) and \(2,\)"):
            ObservationNormStats(mean=torch.zeros(3), std=torch.ones(2))
    else:
        stats = ObservationNormStats(mean=torch.zeros(2), std=torch.ones(2))
        with pytest.raises(ValueError, match=r"observations must end with the stats' shape \(2,\), got \(4, 3\)"):
            stats.normalize(torch.zeros(4, 3))


@pytest.mark.parametrize("case", ["from_state_dict", "from_transitions", "normalize_observations", "reward family",
                                  "dataset name"])
def test_transforms_key(case):
    stats = ObservationNormStats(mean=torch.zeros(OBS), std=torch.ones(OBS))
    if case == "from_state_dict":
        with pytest.raises(KeyError, match=r"state_dict lacks \['eps'\]"):
            ObservationNormStats.from_state_dict({"mean": torch.zeros(2), "std": torch.ones(2)})
    elif case == "from_transitions":
        with pytest.raises(KeyError, match="transitions have no 'observation' entry"):
            ObservationNormStats.from_transitions(_td((2,), obs=torch.zeros(2, 2)))
    elif case == "normalize_observations":
        with pytest.raises(KeyError, match=r"no \('next', 'observation'\) entry"):
            normalize_observations(_td((3,), observation=torch.zeros(3, OBS)), stats)
    elif case == "reward family":
        with pytest.raises(ValueError, match="reward family must be one of"):
            scale_rewards(_transitions(), "atari")
    else:
        with pytest.raises(ValueError, match="cannot infer the reward family of 'my-dataset'"):
            reward_family("my-dataset")


@pytest.mark.parametrize("case", ["data_fraction str", "action_noise str", "list stats", "int observations"])
def test_transforms_dtype(case):
    if case == "data_fraction str":
        with pytest.raises(ValueError, match="data_fraction must be a number"):
            select_episodes(_transitions(), "0.5")
    elif case == "action_noise str":
        with pytest.raises(ValueError, match="action_noise must be a finite number >= 0, got '0.1'"):
            add_action_noise(_transitions(), "0.1")
    elif case == "list stats":
        stats = ObservationNormStats(mean=[0.0, 1.0], std=[1.0, 2.0])
        assert stats.mean.dtype == torch.float32 and stats.std.tolist() == [1.0, 2.0]
    else:  # normalised as floats, not truncated to the integer dtype
        stats = ObservationNormStats(mean=torch.tensor([0.5, 0.5]), std=torch.ones(2))
        out = stats.normalize(torch.tensor([[1, 2]]))
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, torch.tensor([[0.5, 1.5]]) / 1.001)


@pytest.mark.parametrize("case", ["data_fraction nan", "action_noise nan", "nan mean", "negative std",
                                  "nan observations"])
def test_transforms_nan(case):
    calls = {
        "data_fraction nan": (lambda: select_episodes(_transitions(), NAN), "data_fraction must be a number"),
        "action_noise nan": (lambda: add_action_noise(_transitions(), NAN), "action_noise must be a finite number"),
        "nan mean": (lambda: ObservationNormStats(mean=torch.tensor([NAN, 0.0]), std=torch.ones(2)),
                     "mean must be finite"),
        "negative std": (lambda: ObservationNormStats(mean=torch.zeros(2), std=-torch.ones(2)),
                         "std must be finite and >= 0"),
        "nan observations": (lambda: ObservationNormStats.from_transitions(
            _td((2,), observation=torch.tensor([[0.0, NAN], [1.0, 1.0]]))), "'observation' holds NaN or inf"),
    }
    call, match = calls[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("case", ["data_fraction 1.5", "action_noise -1", "bounds low >= high", "noisy action"])
def test_transforms_range(case):
    if case == "noisy action":  # clipped to the bounds
        noisy = add_action_noise(_transitions(1000, action=torch.full((1000, ACT), 0.9)), 0.5, low=-1.0, high=1.0)
        assert noisy["action"].max() == 1.0 and noisy["action"].min() >= -1.0
        return
    call, match = {
        "data_fraction 1.5": (lambda: select_episodes(_transitions(), 1.5),
                              r"data_fraction must be a number in \(0, 1\]"),
        "action_noise -1": (lambda: add_action_noise(_transitions(), -1.0),
                            "action_noise must be a finite number >= 0"),
        "bounds low >= high": (lambda: add_action_noise(_transitions(), 0.1, low=1.0, high=1.0),
                               "action bounds need low < high"),
    }[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("case", ["stats of zero rows", "tiny data_fraction", "mujoco scaling, one episode"])
def test_transforms_empty(case):
    if case == "stats of zero rows":
        with pytest.raises(ValueError, match="cannot take observation statistics of empty transitions"):
            ObservationNormStats.from_transitions(_td((0,), observation=torch.zeros(0, OBS)))
    elif case == "tiny data_fraction":  # keeps at least one whole episode
        kept = select_episodes(_transitions(8), 0.01)
        assert kept.batch_size == (2,) and kept["episode"].unique().numel() == 1
    else:
        with pytest.raises(ValueError, match="mujoco reward scaling needs episodes with different returns"):
            scale_rewards(_transitions(2), "mujoco")


# === replay-buffer builders: prepare_transitions / make_offline_replay_buffer ====================

@pytest.mark.parametrize("case", ["reward [N]", "batch [2, 2]"])
def test_buffer_shape(case):
    if case == "reward [N]":
        with pytest.raises(ValueError, match=r"\('next', 'reward'\) must have shape \(4, 1\), got \(4,\)"):
            prepare_transitions(_transitions(next__reward=torch.zeros(4)))
    else:
        with pytest.raises(ValueError, match=r"transitions must be a non-empty \[N\] TensorDict, got batch size "
                                             r"\[2, 2\]"):
            make_offline_replay_buffer(_transitions().reshape(2, 2))


def test_buffer_key():
    with pytest.raises(ValueError, match=r"transitions lack keys \['episode'\]; expected \['observation', 'action'"):
        prepare_transitions(_transitions(episode=None))


@pytest.mark.parametrize("case", ["float64 action", "float done", "batch_size 2.5"])
def test_buffer_dtype(case):
    if case == "float64 action":
        with pytest.raises(ValueError, match="action must be torch.float32, got torch.float64"):
            prepare_transitions(_transitions(action=torch.zeros(4, ACT, dtype=torch.float64)))
    elif case == "float done":
        with pytest.raises(ValueError, match=r"\('next', 'done'\) must be torch.bool, got torch.float32"):
            prepare_transitions(_transitions(next__done=torch.zeros(4, 1)))
    else:
        with pytest.raises(ValueError, match="batch_size must be an int >= 1, got 2.5"):
            make_offline_replay_buffer(_transitions(), batch_size=2.5)


@pytest.mark.parametrize("key", ["observation", "action", "next__observation", "next__reward"])
def test_buffer_nan(key):
    value = _transitions()[tuple(key.split("__")) if "__" in key else key].clone()
    value[2] = NAN if key != "next__reward" else INF
    name = re.escape(str(tuple(key.split("__")) if "__" in key else key))
    with pytest.raises(ValueError, match=rf"{name} holds NaN or inf in 1 of 4 rows \(first at row 2\)"):
        prepare_transitions(_transitions(**{key: value}))


@pytest.mark.parametrize("kwargs, match", [(dict(batch_size=0), "batch_size must be an int >= 1, got 0"),
                                           (dict(storage="disk"), "storage must be 'memory' or 'memmap'")],
                         ids=["batch_size 0", "storage"])
def test_buffer_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_offline_replay_buffer(_transitions(), **kwargs)


@pytest.mark.parametrize("case", ["make_offline_replay_buffer", "prepare_transitions"])
def test_buffer_empty(case):
    if case == "make_offline_replay_buffer":
        with pytest.raises(ValueError, match=r"transitions must be a non-empty \[N\] TensorDict, got batch size \[0\]"):
            make_offline_replay_buffer(_transitions(0))
    else:
        with pytest.raises(ValueError, match=r"transitions are empty \(0 rows\)"):
            prepare_transitions(_transitions(0), data_fraction=0.5)


# === make_eval_env ================================================================================

def test_make_env_shape():
    with pytest.raises(ValueError, match=r"obs_stats has shape \(3,\), but 'Hopper-v5' gives 11-dim flattened"):
        make_eval_env("Hopper-v5", obs_stats=ObservationNormStats(mean=torch.zeros(3), std=torch.ones(3)))


@pytest.mark.parametrize("case", ["env id", "dataset id", "observation_keys"])
def test_make_env_key(tmp_path, case):
    if case == "env id":
        with pytest.raises(ValueError, match=r"'Hoper-v5' is neither a local Minari dataset .* close env ids: "
                                             r"\['Hopper-v5'"):
            make_eval_env("Hoper-v5", root=tmp_path)
    elif case == "dataset id":
        with pytest.raises(FileNotFoundError, match="Minari dataset 'D4RL/foo/bar-v0' not found"):
            make_eval_env("D4RL/foo/bar-v0", root=tmp_path)
    else:
        with pytest.raises(ValueError, match=r"observation_keys=\['observation'\] given, but the observation is not"):
            make_eval_env("Hopper-v5", observation_keys=["observation"])


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(num_envs=2.0), ValueError, "num_envs must be an int >= 1, got 2.0"),
    (dict(max_episode_steps=2.5), ValueError, "max_episode_steps must be an int >= 1 or None, got 2.5"),
    (dict(dataset_or_env_id=3), TypeError, "dataset_or_env_id must be a Minari dataset id"),
], ids=["num_envs 2.0", "max_episode_steps 2.5", "id 3"])
def test_make_env_dtype(kwargs, exc, match):
    kwargs = {"dataset_or_env_id": "Hopper-v5", **kwargs}
    with pytest.raises(exc, match=match):
        make_eval_env(kwargs.pop("dataset_or_env_id"), **kwargs)


def test_make_env_nan():
    with pytest.raises(ValueError, match="mean must be finite"):  # refused when the stats are built
        make_eval_env("Hopper-v5", obs_stats=ObservationNormStats(mean=torch.full((11,), NAN), std=torch.ones(11)))


@pytest.mark.parametrize("kwargs, match", [(dict(num_envs=0), "num_envs must be an int >= 1, got 0"),
                                           (dict(max_episode_steps=0), "max_episode_steps must be an int >= 1")],
                         ids=["num_envs 0", "max_episode_steps 0"])
def test_make_env_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_eval_env("Hopper-v5", **kwargs)


# === evaluate_policy / episode_statistics =========================================================

@functools.lru_cache(maxsize=None)
def _hopper():
    return make_eval_env("Hopper-v5", max_episode_steps=20)


def _constant_policy(value, size=3, dtype=torch.float32, key="action"):
    def policy(td):
        td.set(key, torch.full((*td.shape, size), value, dtype=dtype))
        return td
    return policy


def test_evaluate_shape():
    with pytest.raises(ValueError, match=r"Action dimension mismatch. Expected \(3,\), found \(2,\)"):
        evaluate_policy(_constant_policy(0.0, size=2), _hopper(), 1, seed=0)


@pytest.mark.parametrize("case", ["policy output", "rollout"])
def test_evaluate_key(case):
    if case == "policy output":
        with pytest.raises(KeyError, match='key "action" not found in TensorDict with keys'):
            evaluate_policy(_constant_policy(0.0, key="act"), _hopper(), 1, seed=0)
    else:
        with pytest.raises(KeyError, match=r"episode_statistics needs .*'reward.* in the rollout"):
            episode_statistics(_td((4,), next__done=torch.zeros(4, 1, dtype=torch.bool)))


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64], ids=["int64", "float64"])
def test_evaluate_dtype(dtype):
    expected = evaluate_policy(_constant_policy(0.0), _hopper(), 1, seed=0)["return_mean"]
    got = evaluate_policy(_constant_policy(0, dtype=dtype), _hopper(), 1, seed=0)["return_mean"]
    assert got == pytest.approx(expected, rel=1e-6)  # cast by the env


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan", "inf"])
def test_evaluate_nan(value):
    from torchrl.envs import GymEnv, StepCounter, TransformedEnv
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=5))  # no MuJoCo: no MUJOCO_LOG.TXT
    with pytest.raises(ValueError, match=r"the policy wrote NaN or inf to 'action' in 5 of 5 steps"):
        evaluate_policy(_constant_policy(value, size=1), env, 1, seed=0)


def test_evaluate_range():
    # passed to the env unchanged: MuJoCo clamps the control to ctrlrange [-1, 1] (same motion), but Hopper's
    # control cost 1e-3 |a|^2 is charged on the raw action
    inside = evaluate_policy(_constant_policy(1.0), _hopper(), 1, seed=0)
    outside = evaluate_policy(_constant_policy(10.0), _hopper(), 1, seed=0)
    steps = outside["length_mean"]
    assert steps == inside["length_mean"]
    extra_cost = 1e-3 * 3 * (10.0 ** 2 - 1.0 ** 2) * steps
    assert inside["return_mean"] - outside["return_mean"] == pytest.approx(extra_cost, rel=1e-4)


@pytest.mark.parametrize("case", ["num_episodes 0", "empty rollout", "no horizon"])
def test_evaluate_empty(case):
    if case == "num_episodes 0":
        with pytest.raises(ValueError, match="num_episodes must be an int >= 1, got 0"):
            evaluate_policy(_constant_policy(0.0), _hopper(), 0)
    elif case == "empty rollout":
        rollout = _td((0,), next__done=torch.zeros(0, 1, dtype=torch.bool), next__reward=torch.zeros(0, 1))
        with pytest.raises(ValueError, match=r"with T >= 1, got \[0\]"):
            episode_statistics(rollout)
    else:
        from torchrl.envs import GymEnv
        with pytest.raises(ValueError, match="max_steps is needed: the env has no StepCounter"):
            evaluate_policy(_constant_policy(0.0, size=1), GymEnv("Pendulum-v1"), 1)


# === normalized scores ============================================================================

@pytest.mark.parametrize("case", ["D4RL table", "reference_scores", "reference_scores(3)"])
def test_scores_key(case):
    if case == "D4RL table":
        with pytest.raises(ValueError, match=r"no D4RL reference scores for 'CartPole-v1'; known tasks: \['ant'"):
            d4rl_reference_scores("CartPole-v1")
    elif case == "reference_scores":
        assert reference_scores("CartPole-v1") is None
    else:
        with pytest.raises(TypeError, match="dataset_or_env_id must be a Minari dataset id"):
            reference_scores(3)


@pytest.mark.parametrize("case", ["list", "int array", "string"])
def test_scores_dtype(case):
    if case == "list":
        out = normalized_score([0.0, 2.0], 0.0, 4.0)
        assert isinstance(out, np.ndarray) and out.tolist() == [0.0, 50.0]
    elif case == "int array":
        out = normalized_score(np.array([1, 3]), 1, 5)
        assert out.dtype == np.float64 and out.tolist() == [0.0, 50.0]
    else:
        with pytest.raises(TypeError, match="returns must be a number"):
            normalized_score("12", 0.0, 100.0)


@pytest.mark.parametrize("case", ["nan returns", "nan ref_min"])
def test_scores_nan(case):
    if case == "nan returns":
        out = normalized_score(np.array([NAN, 1.0]), 0.0, 2.0)
        assert np.isnan(out[0]) and out[1] == 50.0  # propagated
    else:
        with pytest.raises(ValueError, match="normalized score needs ref_max > ref_min, got ref_min=nan"):
            normalized_score(1.0, NAN, 2.0)


@pytest.mark.parametrize("case", ["ref_max == ref_min", "return above ref_max"])
def test_scores_range(case):
    if case == "ref_max == ref_min":
        with pytest.raises(ValueError, match="normalized score needs ref_max > ref_min"):
            normalized_score(1.0, 2.0, 2.0)
    else:
        assert normalized_score(30.0, 0.0, 10.0) == 300.0  # not clipped to [0, 100]


def test_scores_empty():
    out = normalized_score(np.array([]), 0.0, 1.0)
    assert isinstance(out, np.ndarray) and out.shape == (0,)


# === checkpoints ==================================================================================

@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    model = nn.Linear(2, 2)
    return model, save_checkpoint(tmp_path / "run.pt", state_of(model=model, step=1))


def test_checkpoint_shape(checkpoint):
    _, path = checkpoint
    with pytest.raises(CheckpointError, match=r"(?s)cannot restore 'model' \(Linear\) from the checkpoint: .*size "
                                              r"mismatch for weight"):
        load_state_into(load_checkpoint(path), model=nn.Linear(3, 2))


@pytest.mark.parametrize("case", ["entry", "inner key"])
def test_checkpoint_key(checkpoint, case):
    model, path = checkpoint
    state = load_checkpoint(path)
    if case == "entry":
        with pytest.raises(CheckpointError, match=r"checkpoint has no entry 'optimizer'; it holds \['model', 'step'\]"):
            load_state_into(state, optimizer=torch.optim.Adam(model.parameters()))
    else:
        del state["model"]["bias"]
        with pytest.raises(CheckpointError,
                           match='(?s)cannot restore \'model\'.*Missing key\\(s\\) in state_dict: "bias"'):
            load_state_into(state, model=nn.Linear(2, 2))


@pytest.mark.parametrize("case", ["numpy array", "float64 into float32"])
def test_checkpoint_dtype(checkpoint, tmp_path, case):
    model, path = checkpoint
    if case == "numpy array":
        with pytest.raises(CheckpointError, match=r"state\['x'\] is a numpy.ndarray, which torch.load\(weights_only"):
            save_checkpoint(tmp_path / "bad.pt", {"x": np.zeros(3)})
        assert not (tmp_path / "bad.pt").exists()
    else:  # cast, as load_state_dict does
        state = {"model": {k: v.double() for k, v in model.state_dict().items()}}
        target = nn.Linear(2, 2)
        load_state_into(state, model=target)
        assert target.weight.dtype == torch.float32 and torch.equal(target.weight, model.weight)


def test_checkpoint_nan(tmp_path):
    path = save_checkpoint(tmp_path / "nan.pt", {"w": torch.tensor([NAN, INF, 1.0])})
    w = load_checkpoint(path)["w"]
    assert torch.isnan(w[0]) and torch.isinf(w[1]) and w[2] == 1.0  # saved and loaded as they are


@pytest.mark.parametrize("case", ["step -1", "step 1.5", "keep_last 0"])
def test_checkpoint_range(tmp_path, case):
    if case == "keep_last 0":
        with pytest.raises(ValueError, match="keep_last must be None or >= 1, got 0"):
            CheckpointManager(tmp_path, keep_last=0)
        return
    manager = CheckpointManager(tmp_path / "ckpts")
    with pytest.raises(ValueError, match="checkpoint step must be an int >= 0"):
        manager.save(-1 if case == "step -1" else 1.5, {"step": 0})
    assert not (tmp_path / "ckpts").exists()


@pytest.mark.parametrize("case", ["0-byte file", "empty directory: latest", "empty directory: resume"])
def test_checkpoint_empty(tmp_path, case):
    if case == "0-byte file":
        (tmp_path / "empty.pt").write_bytes(b"")
        with pytest.raises(CheckpointError, match=r"checkpoint .*empty.pt is empty \(0 bytes\)"):
            load_checkpoint(tmp_path / "empty.pt")
    elif case == "empty directory: latest":
        assert CheckpointManager(tmp_path).load_latest() is None
    else:
        with pytest.raises(CheckpointError, match="no loadable ckpt_\\*.pt checkpoint in that directory"):
            CheckpointManager(tmp_path / "other").resolve_resume(tmp_path)


# === exported policies: export_policy / load_policy / DeployedPolicy ==============================

@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    stats = ObservationNormStats(mean=torch.zeros(OBS), std=torch.ones(OBS))
    path = tmp_path_factory.mktemp("policy") / "policy.safetensors"
    return load_policy(export_policy(_actor(), path, obs_stats=stats, action_scale=([0.0, -2.0], [1.0, 2.0])))


@pytest.mark.parametrize("case", ["observation", "noise", "obs_stats"])
def test_export_shape(policy, tmp_path, case):
    if case == "observation":
        with pytest.raises(ValueError,
                           match=r"observation must have shape \(3,\) or \[\*batch, \*\(3,\)\], got \(4,\)"):
            policy(np.zeros(4, np.float32))
    elif case == "noise":
        with pytest.raises(ValueError, match=r"noise must be a floating-point tensor of \[1, 2\] latents"):
            policy(np.zeros(OBS, np.float32), noise=torch.zeros(5))
    else:
        with pytest.raises(PolicyFileError, match=r"obs_stats has mean of shape \(4,\), expected 3 entries"):
            export_policy(_actor(), tmp_path / "p.safetensors",
                          obs_stats=ObservationNormStats(mean=torch.zeros(4), std=torch.ones(4)))


@pytest.mark.parametrize("case", ["tensordict", "action_scale dict"])
def test_export_key(policy, tmp_path, case):
    if case == "tensordict":
        with pytest.raises(KeyError, match=r"DeployedPolicy expected key 'observation' .* found keys \['obs'\]"):
            policy(TensorDict({"obs": torch.zeros(OBS)}, []))
    else:
        with pytest.raises(PolicyFileError, match=r"action_scale dict lacks \['high'\]"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale={"low": 0.0})
        assert not (tmp_path / "p.safetensors").exists()


@pytest.mark.parametrize("case", ["strings", "int observation"])
def test_export_dtype(policy, case):
    if case == "strings":
        with pytest.raises(ValueError, match="observation must hold real numbers, got dtype <U1"):
            policy(np.array(["a", "b", "c"]))
    else:  # cast to the actor's dtype
        noise = torch.randn(1, ACT)
        got = policy(np.array([1, 2, 3]), noise=noise)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, policy(np.array([1.0, 2.0, 3.0], np.float32), noise=noise))


@pytest.mark.parametrize("case", ["nan numpy", "inf tensor", "nan action_scale"])
def test_export_nan(policy, tmp_path, case):
    if case == "nan action_scale":
        with pytest.raises(PolicyFileError, match="action_scale needs finite bounds with low < high"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale=(NAN, 1.0))
        return
    obs = np.full(OBS, NAN, np.float32) if case == "nan numpy" else torch.tensor([0.0, INF, 0.0])
    with pytest.raises(ValueError, match="observation holds NaN or inf values"):
        policy(obs)


@pytest.mark.parametrize("case", ["huge observations", "low >= high"])
def test_export_range(policy, tmp_path, case):
    if case == "huge observations":  # clamped by the actor, then mapped into action_scale
        action = policy(np.random.default_rng(0).normal(size=(256, OBS)).astype(np.float32) * 1e6)
        assert (action >= [0.0, -2.0]).all() and (action <= [1.0, 2.0]).all()
    else:
        with pytest.raises(PolicyFileError, match="action_scale needs finite bounds with low < high everywhere"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale=(1.0, 1.0))


@pytest.mark.parametrize("case", ["0-byte file", "empty batch"])
def test_export_empty(policy, tmp_path, case):
    if case == "0-byte file":
        (tmp_path / "empty.safetensors").write_bytes(b"")
        with pytest.raises(PolicyFileError, match=r"policy .*empty.safetensors is empty \(0 bytes\)"):
            load_policy(tmp_path / "empty.safetensors")
    else:
        assert policy(np.zeros((0, OBS), np.float32)).shape == (0, ACT)


# === Robomimic HDF5 demonstrations: load_robomimic / make_robomimic_replay_buffer ===============

def _robomimic_file(tmp_path, name="demos", lengths=(5, 3), obs=None, actions=None, rewards=None, images=None,
                    drop=(), mask=None):
    """A small robomimic-layout file (low-dim key ``object`` [T, 4], 2-D actions)."""
    rng = np.random.default_rng(0)
    path = tmp_path / f"{name}.hdf5"
    with h5py.File(path, "w") as file:
        file.create_group("data")
        for n, steps in enumerate(lengths):
            demo = f"data/demo_{n}"
            file[f"{demo}/obs/object"] = rng.random((steps, 4)) if obs is None else obs(steps)
            if images is not None:
                file[f"{demo}/obs/agentview_image"] = images(steps)
            if "actions" not in drop:
                file[f"{demo}/actions"] = rng.uniform(-1, 1, (steps, ACT)) if actions is None else actions(steps)
            file[f"{demo}/rewards"] = np.zeros(steps) if rewards is None else rewards(steps)
            file[f"{demo}/dones"] = (np.arange(steps) == steps - 1).astype(np.int64)
        if mask is not None:
            file["mask/train"] = np.array(mask, dtype="S8")
    return path


def _load_robomimic(path, **kwargs):
    from torchrl_cdp.data.robomimic import load_robomimic
    return load_robomimic(path, obs_keys=["object"], **kwargs)


@pytest.mark.parametrize("case", ["obs rows", "image not [T, H, W, 3]"])
def test_robomimic_shape(tmp_path, case):
    if case == "obs rows":
        with pytest.raises(ValueError, match=r"data/demo_0/obs/object of .* has 6 rows, expected 5 \(the number of "
                                             r"actions\)"):
            _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.zeros((steps + 1, 4))))
    else:
        path = _robomimic_file(tmp_path, images=lambda steps: np.zeros((steps, 6, 5), np.uint8))
        with pytest.raises(ValueError, match=r"image key 'agentview_image' .* expected uint8 \[T, H, W, 3\]"):
            _load_robomimic(path, image_keys=["agentview_image"])


@pytest.mark.parametrize("case", ["obs key", "no actions", "split"])
def test_robomimic_key(tmp_path, case):
    from torchrl_cdp.data.robomimic import load_robomimic
    if case == "obs key":
        with pytest.raises(KeyError, match=r"observation key 'robot0_eef_pos' not in data/demo_0/obs .* available "
                                           r"keys: \['object'\]"):
            load_robomimic(_robomimic_file(tmp_path), obs_keys=["robot0_eef_pos"])
    elif case == "no actions":
        with pytest.raises(ValueError, match=r"data/demo_0 of .* has no 'actions'; a robomimic demo holds actions"):
            _load_robomimic(_robomimic_file(tmp_path, drop=("actions",)))
    else:
        with pytest.raises(ValueError, match=r"has no split \(filter key\) 'valid'.*available filter keys: "
                                             r"\['train'\]"):
            _load_robomimic(_robomimic_file(tmp_path, mask=["demo_0"]), split="valid")


@pytest.mark.parametrize("case", ["float images", "int low-dim", "not an HDF5 file", "string low-dim"])
def test_robomimic_dtype(tmp_path, case):
    if case == "float images":
        path = _robomimic_file(tmp_path, images=lambda steps: np.zeros((steps, 6, 5, 3), np.float32))
        with pytest.raises(ValueError, match=r"expected uint8 \[T, H, W, 3\] .* got float32"):
            _load_robomimic(path, image_keys=["agentview_image"])
    elif case == "int low-dim":
        data = _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.ones((steps, 4), np.int64))).data
        assert data["observation"].dtype == torch.float32 and (data["observation"] == 1).all()
    elif case == "not an HDF5 file":
        (tmp_path / "x.hdf5").write_text("not hdf5")
        with pytest.raises(ValueError, match="is not an HDF5 file"):
            _load_robomimic(tmp_path / "x.hdf5")
    else:
        with pytest.raises(ValueError, match=r"obs key 'object' in data/demo_0 of .*demos\.hdf5 must hold numbers, got "
                                             r"dtype \|S1"):
            _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.array([[b"a"] * 4] * steps)))


@pytest.mark.parametrize("case", ["nan observation", "nan reward", "nan action", "inf action"])
def test_robomimic_nan(tmp_path, case):
    def bad(steps):
        values = np.zeros((steps, 4 if case == "nan observation" else ACT))
        values[0] = INF if case == "inf action" else NAN
        return values

    if case == "nan observation":
        with pytest.raises(ValueError, match="'observation' holds NaN or inf"):
            _load_robomimic(_robomimic_file(tmp_path, obs=bad))
    elif case == "nan reward":  # kept as they are (imitation never reads them)
        rewards = _load_robomimic(_robomimic_file(tmp_path, rewards=lambda steps: np.full(steps, NAN))).data
        assert torch.isnan(rewards["next", "reward"]).all()
    else:
        with pytest.raises(ValueError, match=r"actions of .*demos\.hdf5 hold NaN or inf in 2 of 8 steps \(first at row "
                                             r"0, demo_0\)"):  # row 0 of both demos
            _load_robomimic(_robomimic_file(tmp_path, actions=bad))


@pytest.mark.parametrize("case", ["own normaliser", "given normaliser"])
def test_robomimic_range(tmp_path, case):
    from torchrl_cdp.data.robomimic import make_robomimic_replay_buffer
    train = _load_robomimic(_robomimic_file(tmp_path))
    if case == "own normaliser":  # the data's min/max map to [-1, 1]
        batch = make_robomimic_replay_buffer(train, batch_size=16, horizon=4, sampler_seed=0).sample()
        assert batch["action"].abs().max() <= 1.0
    else:  # a valid split beyond the train split's range is mapped beyond [-1, 1], not clipped
        valid = _load_robomimic(_robomimic_file(tmp_path, "valid", actions=lambda steps: np.full((steps, ACT), 3.0)),
                                action_normalizer=train.action_normalizer)
        assert (valid.action_normalizer.normalize(valid.data["action"]) > 1.0).all()


@pytest.mark.parametrize("case", ["zero-step demo", "no demos", "empty split", "data_fraction 0", "window data [0]"])
def test_robomimic_empty(tmp_path, case):
    if case == "window data [0]":  # a TensorDict of batch [0] has numel() 1: the check reads the batch size
        from torchrl_cdp.data.robomimic import EpisodeWindowTransform
        data = _load_robomimic(_robomimic_file(tmp_path)).data[:0]
        assert data.batch_size == (0,) and set(data.keys()) >= {"observation", "action", "episode", "step"}
        with pytest.raises(ValueError, match=re.escape("data must be a non-empty [N] TensorDict, got batch size [0]")):
            EpisodeWindowTransform(data, obs_steps=2, horizon=3)
        return
    file_kwargs, kwargs, match = {
        "zero-step demo": (dict(lengths=(0,)), {}, r"actions of .* must be a non-empty \[T, A\] array"),
        "no demos": (dict(lengths=()), {}, r"has a 'data' group but no demos in it"),
        "empty split": (dict(mask=[]), dict(split="train"), "split 'train' of .* is empty: mask/train lists no demos"),
        "data_fraction 0": ({}, dict(data_fraction=0), r"data_fraction must be a number in \(0, 1\], got 0"),
    }[case]
    with pytest.raises(ValueError, match=match):
        _load_robomimic(_robomimic_file(tmp_path, **file_kwargs), **kwargs)


# === robosuite evaluation: make_robomimic_env / evaluate_chunked_policy ===========================

@functools.lru_cache(maxsize=None)
def _lift():
    from torchrl_cdp.envs.robosuite import make_robomimic_env
    return make_robomimic_env("lift", max_episode_steps=4, seed=0)


def _chunk_policy(value, horizon=8, act_dim=7, dtype=torch.float32, key="action"):
    def policy(td):
        return td.set(key, torch.full((*td.batch_size, horizon, act_dim), value, dtype=dtype))
    return policy


def _lift_rollout(value, dtype=torch.float32):
    env = _lift()
    env.set_seed(0)
    return env.rollout(3, lambda td: td.set("action", torch.full((7,), value, dtype=dtype)))


@pytest.mark.parametrize("kwargs, match", [
    (dict(act_dim=6), r"policy returned action of shape \(1, 8, 6\); expected \[n_envs=1, horizon>=8, act_dim=7\]"),
    (dict(horizon=4), "policy returned a chunk of 4 actions, fewer than action_steps=8"),
], ids=["act_dim", "short chunk"])
def test_robosuite_shape(kwargs, match):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    with pytest.raises(ValueError, match=match):
        evaluate_chunked_policy(_lift(), _chunk_policy(0.0, **kwargs), num_episodes=1, seed=0)


@pytest.mark.parametrize("case", ["task", "obs key", "policy output"])
def test_robosuite_key(case):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy, make_robomimic_env
    if case == "task":
        with pytest.raises(ValueError, match=r"unknown Robomimic task 'lfit'; expected one of \['can', 'lift'"):
            make_robomimic_env("lfit")
    elif case == "obs key":
        with pytest.raises(ValueError, match="unknown observation key 'nope' for Lift; available low-dim keys"):
            make_robomimic_env("lift", obs_keys=["robot0_eef_pos", "nope"])
    else:
        with pytest.raises(KeyError, match=re.escape("the policy wrote no 'action' entry into the query tensordict "
                                                     "(keys ['act', 'observation'])")):
            evaluate_chunked_policy(_lift(), _chunk_policy(0.0, key="act"), num_episodes=1, seed=0)


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64], ids=["int64", "float64"])
def test_robosuite_dtype(dtype):
    expected = _lift_rollout(0.0)["next", "observation"]
    assert torch.equal(_lift_rollout(0, dtype=dtype)["next", "observation"], expected)  # cast by the env


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan chunk", "inf chunk"])
def test_robosuite_nan(value, tmp_path, monkeypatch):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    monkeypatch.chdir(tmp_path)  # MuJoCo would write a warning to ./MUJOCO_LOG.TXT if the action were stepped
    with pytest.raises(ValueError, match="policy returned NaN or inf actions; the episode would be meaningless"):
        evaluate_chunked_policy(_lift(), _chunk_policy(value), num_episodes=1, seed=0)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # refused before any step


def test_robosuite_range():
    # passed on unchanged and clipped to [-1, 1] by robosuite's controller: the same motion as 1.0
    outside, inside = _lift_rollout(10.0), _lift_rollout(1.0)
    assert (outside["action"] == 10.0).all()
    assert torch.equal(outside["next", "observation"], inside["next", "observation"])


@pytest.mark.parametrize("kwargs, match", [(dict(num_episodes=0), "num_episodes must be an int >= 1, got 0"),
                                           (dict(num_episodes=1, obs_steps=0), "obs_steps must be an int >= 1")],
                         ids=["num_episodes 0", "obs_steps 0"])
def test_robosuite_empty(kwargs, match):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    with pytest.raises(ValueError, match=match):
        evaluate_chunked_policy(_lift(), _chunk_policy(0.0), **kwargs)


# === the PointMaze generator CLI ==================================================================

def _generate(argv, capsys):
    from torchrl_cdp.data.generate import main
    with pytest.raises(SystemExit) as info:
        main(argv)
    return info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("argv, choices", [(["maze2d", "--maze", "umaze"], "choose from 'pointmaze'"),
                                           (["pointmaze", "--maze", "tiny"], "choose from 'large', 'medium', 'umaze'")],
                         ids=["task", "maze"])
def test_generate_key(argv, choices, capsys):
    code, err = _generate(argv, capsys)
    assert code == 2 and "invalid choice" in err and choices in err


def test_generate_dtype(capsys):
    code, err = _generate(["pointmaze", "--maze", "umaze", "--steps", "abc"], capsys)
    assert code == 2 and "argument --steps: invalid int value: 'abc'" in err


@pytest.mark.parametrize("option, message", [
    (["--reference-episodes", "0"], "--reference-episodes must be >= 1, got 0"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
], ids=["reference-episodes 0", "seed -1"])
def test_generate_range(option, message, tmp_path, capsys):
    code, err = _generate(["pointmaze", "--maze", "umaze", "--steps", "10", "--root", str(tmp_path), *option], capsys)
    assert code == message  # SystemExit(message): printed to stderr, exit status 1, no traceback
    assert not any(tmp_path.iterdir())  # refused before anything is collected or written


def test_generate_empty(tmp_path, capsys):
    from torchrl_cdp.data.generate import main
    with pytest.raises(SystemExit, match="--steps must be >= 1, got 0"):
        main(["pointmaze", "--maze", "umaze", "--steps", "0", "--root", str(tmp_path)])
    assert not any(tmp_path.iterdir())


# === the README table and this file agree =========================================================

COLUMNS = {"wrong shape": "shape", "wrong key": "key", "wrong dtype": "dtype", "NaN / inf": "nan",
           "out-of-range action": "range", "empty dataset": "empty"}


def _readme_table() -> dict[str, dict[str, str]]:
    """``{row: {column: cell}}`` of the README's "Bad input" table."""
    text = (REPO / "README.md").read_text()
    match = re.search(r"^## Bad input\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, "README.md has no '## Bad input' section"
    lines = [line for line in match.group(1).splitlines() if line.startswith("|")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header == ["entry point", *COLUMNS], header
    rows = {}
    for line in lines[2:]:
        cells = [cell.strip() for cell in line.strip().strip("|").split(" | ")]
        assert len(cells) == 7, f"a table row needs 7 cells, got {len(cells)}: {line}"
        name = re.match(r"\*\*(\w+)\*\*", cells[0])
        assert name, f"the entry-point cell must start with the row name in bold: {cells[0]!r}"
        assert name.group(1) not in rows, f"row {name.group(1)!r} appears twice"
        rows[name.group(1)] = dict(zip(COLUMNS.values(), cells[1:]))
    return rows


def _has_xfail(fn) -> bool:
    for mark in getattr(fn, "pytestmark", []):
        if mark.name == "xfail":
            return True
        if mark.name == "parametrize":
            for value in mark.args[1]:
                if any(m.name == "xfail" for m in getattr(value, "marks", ())):
                    return True
    return False


def test_readme_table_matches_tests():
    rows = _readme_table()
    module = sys.modules[__name__]
    serve_source = (REPO / "test" / "test_serve.py").read_text()
    backed = set()
    for row, cells in rows.items():
        for column, cell in cells.items():
            name = f"test_{row}_{column}"
            test = getattr(module, name, None)
            if cell.startswith("n/a"):
                assert test is None, f"{name} exists but its README cell says n/a: {cell!r}"
                continue
            serve_refs = re.findall(r"test_serve\.py::(test_\w+)", cell)
            for ref in serve_refs:
                assert re.search(rf"^def {ref}\(", serve_source, re.M), f"README cites missing test_serve.py::{ref}"
            if test is None:
                assert serve_refs, f"README cell {row}/{column} ({cell!r}) is backed by no test: write {name}"
                continue
            backed.add(name)
            assert ("✗" in cell) == _has_xfail(test), (
                f"{name}: the README cell must carry ✗ exactly when the test has an xfail case; cell {cell!r}")
    local = {name for name, fn in inspect.getmembers(module, inspect.isfunction)
             if name.startswith("test_") and not name.startswith("test_readme") and fn.__module__ == __name__}
    assert local == backed, f"tests without a README cell: {sorted(local - backed)}"
