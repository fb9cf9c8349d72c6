"""Bad input to the noise schedules: the cells of row **schedules** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp.diffusion import make_schedule

from _bad_input import NAN, SCHED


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
