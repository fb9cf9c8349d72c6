"""The paper's central claim on the 2-D toy (its Figure 3), with the package's default loss.

Short seeded runs with the toy recipe (``ToyRunConfig``'s defaults: lognormal training times, lr 1e-2 with
cosine decay, batch 512), a few hundred steps, on the 4-mode toy and a 2-mode task: CDP (the default
contraction type at gamma 10, the study's choice) must make the sampler less sensitive to its initial
noise end to end and concentrate the actions of each mode (lower within-mode spread than gamma 0), while
every mode keeps its share. The study on converged models: docs/results.md, "The contraction study".
"""
import pytest
import torch

from torchrl_cdp.contraction import DEFAULT_CONTRACTION_TYPE
from torchrl_cdp.toy import ToyMixture, ToyRunConfig, sliced_wasserstein, train_toy

GAMMA = 10.0  # the study's gamma for the default type


@pytest.fixture(scope="module", params=[4, 2], ids=["4 modes", "2 modes"])
def runs(request):
    # 400 steps, seed 0 (measured: 4 modes sensitivity 0.53 -> 0.18, spread 0.29 -> 0.14; 2 modes 0.13 -> 0.06,
    # 0.16 -> 0.11; smallest mode share unchanged)
    common = dict(steps=400, seed=0, mixture=ToyMixture(num_modes=request.param))
    dbc = train_toy(ToyRunConfig(contraction_coef=0.0, **common))
    cdp = train_toy(ToyRunConfig(contraction_type=DEFAULT_CONTRACTION_TYPE, contraction_coef=GAMMA, **common))
    return request.param, dbc.metrics, cdp.metrics


@pytest.mark.slow
def test_default_loss_lowers_end_to_end_sensitivity(runs):
    _, dbc, cdp = runs
    assert cdp["sensitivity"] < 0.8 * dbc["sensitivity"], (dbc, cdp)


@pytest.mark.slow
def test_default_loss_concentrates_modes(runs):
    _, dbc, cdp = runs
    assert cdp["within_mode_spread"] < 0.9 * dbc["within_mode_spread"], (dbc, cdp)


@pytest.mark.slow
def test_default_loss_keeps_every_mode(runs):
    modes, dbc, cdp = runs
    # equal modes: each keeps at least 70% of its true share, and no less than 90% of what plain DBC gives it
    assert cdp["min_mode_share"] > 0.7 / modes, cdp
    assert cdp["min_mode_share"] > 0.9 * dbc["min_mode_share"], (dbc, cdp)


def test_mixture_and_metrics_are_sane():
    mix = ToyMixture()
    g = torch.Generator().manual_seed(0)
    state, action = mix.sample(4000, g)
    assert state.shape == (4000, 1) and action.shape == (4000, 2)
    assert state.abs().max() <= 1
    # the truth scores as the truth: distance to a fresh sample small, distance to a shifted one large
    s = torch.zeros(2000, 1)
    a, b = mix.sample_actions(s, g), mix.sample_actions(s, g)
    assert sliced_wasserstein(a, b) < 0.06  # sampling noise of 2000 points: about 0.03
    assert sliced_wasserstein(a, b + 0.3) > 0.2


def test_mode_statistics_of_the_truth():
    """Samples of the true distribution get near-zero coverage error and the true within-mode spread."""
    from torchrl_cdp.contraction import mode_statistics

    mix = ToyMixture()
    g = torch.Generator().manual_seed(0)
    for s in (-0.5, 0.0, 0.5):
        state = torch.full((4000, 1), s)
        stats = mode_statistics(mix.sample_actions(state, g), mix.centres(state[:1])[0])
        assert stats["coverage_error"] < 0.05
        # RMS distance of a 2-D isotropic Gaussian to its mean: std * sqrt(2)
        assert abs(float(stats["within_mode_spread"]) - mix.mode_std * 2 ** 0.5) < 0.01
        assert float(stats["centre_error"]) < 0.01


def test_recipe_options_reach_the_run():
    """The recipe's knobs reach the run: bad names fail, the prediction target is the actor's, and the
    history logs the spread and the smallest mode share at each log step."""
    with pytest.raises(ValueError, match="lr_schedule"):
        train_toy(ToyRunConfig(steps=2, dataset_size=64, batch_size=32, eval_samples=16, hidden_dim=16,
                               lr_schedule="linear"))
    with pytest.raises(ValueError, match="unknown time_distribution"):
        train_toy(ToyRunConfig(steps=2, dataset_size=64, batch_size=32, eval_samples=16, hidden_dim=16,
                               time_distribution="gauss"))
    res = train_toy(ToyRunConfig(steps=4, log_every=2, dataset_size=64, batch_size=32, eval_samples=16,
                                 hidden_dim=16, prediction="sample", time_distribution="power:3"))
    assert [h["step"] for h in res.history] == [2, 4]
    assert all(0 < h["within_mode_spread"] < 2 and 0 <= h["min_mode_share"] <= 0.25 for h in res.history)
    assert res.actor.prediction == "sample"


def test_toy_contraction_fields_are_the_contraction_config():
    """Every ``contraction_*`` field of ``ToyRunConfig`` is a ``ContractionConfig`` field with the same default,
    and a run's settings reach the loss as one ``ContractionConfig`` (a bad value fails as the config's)."""
    from dataclasses import fields

    from torchrl_cdp.contraction import ContractionConfig

    base = ContractionConfig()
    cfg = ToyRunConfig()
    assert cfg.contraction == base
    toy_fields = [f.name for f in fields(ToyRunConfig) if f.name.startswith("contraction_")]
    assert len(toy_fields) == 8
    cfg = ToyRunConfig(contraction_coef=2.0, contraction_type="step_map", contraction_threshold=0.2,
                       contraction_time_fraction=0.5, contraction_batch_size=8, contraction_power_iterations=2,
                       contraction_every=4, contraction_amortise="reuse")
    assert cfg.contraction == ContractionConfig(coef=2.0, type="step_map", threshold=0.2, time_fraction=0.5,
                                                batch_size=8, num_power_iterations=2, every=4, amortise="reuse")
    with pytest.raises(ValueError, match="amortise"):
        ToyRunConfig(contraction_amortise="sometimes").contraction
