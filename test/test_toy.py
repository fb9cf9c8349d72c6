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
    common = dict(steps=600, seed=0, eval_samples=1024)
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
