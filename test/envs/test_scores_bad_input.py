"""Bad input to the normalized scores: the cells of row **scores** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_cdp.envs import d4rl_reference_scores, normalized_score, reference_scores

from _bad_input import NAN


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
