"""The paper's central claim on the 2-D toy (its Figure 3), with the package's default loss.

A short seeded run: CDP (default contraction loss, coefficient 1) must concentrate the actions
of each mode for a fixed state (lower within-mode spread than gamma 0) and make the sampler less
sensitive to its initial noise, while every mode keeps its share. README reports the full sweep.
"""
import pytest
import torch

from torchrl_cdp.contraction import DEFAULT_CONTRACTION_TYPE
from torchrl_cdp.toy import ToyMixture, ToyRunConfig, sliced_wasserstein, train_toy


@pytest.fixture(scope="module")
def runs():
    # the recipe these claims were measured with (lr 1e-3 constant, uniform times, batch 256); under the
    # ToyRunConfig defaults since docs/recipe.md (a DBC within 1.3x of the true spread) they do not hold at
    # 600 steps (seed 0: CDP spread 0.257 against DBC 0.203, sensitivity 0.489 against 0.388)
    common = dict(steps=600, seed=0, eval_samples=1024, lr=1e-3, lr_schedule="constant", time_distribution="uniform",
                  batch_size=256)
    dbc = train_toy(ToyRunConfig(contraction_coef=0.0, **common))
    cdp = train_toy(ToyRunConfig(contraction_type=DEFAULT_CONTRACTION_TYPE, contraction_coef=1.0, **common))
    return dbc.metrics, cdp.metrics


@pytest.mark.slow
def test_default_loss_concentrates_modes(runs):
    dbc, cdp = runs
    assert cdp["within_mode_spread"] < 0.95 * dbc["within_mode_spread"], (dbc, cdp)


@pytest.mark.slow
def test_default_loss_lowers_sampler_sensitivity(runs):
    dbc, cdp = runs
    assert cdp["sensitivity"] < dbc["sensitivity"], (dbc, cdp)
    assert cdp["lambda_step_max"] < dbc["lambda_step_max"], (dbc, cdp)


@pytest.mark.slow
def test_default_loss_keeps_every_mode(runs):
    _, cdp = runs
    # 4 equal modes: each keeps at least 15% of the samples, total variation to uniform below 0.15
    assert cdp["min_mode_share"] > 0.15, cdp
    assert cdp["coverage_error"] < 0.15, cdp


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
