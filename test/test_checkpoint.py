import os
import random
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

from torchrl_cdp import checkpoint
from torchrl_cdp.checkpoint import (
    CheckpointError,
    CheckpointManager,
    RunningSums,
    get_rng_state,
    load_checkpoint,
    load_state_into,
    save_checkpoint,
    set_rng_state,
    state_of,
)

REPO = Path(__file__).resolve().parents[1]


class _RunsCodeWhenUnpickled:
    """Unpickling this calls open(marker, "w"): the marker file shows whether code ran."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def test_round_trip_keeps_nested_values(tmp_path):
    state = {
        "model": {"weight": torch.randn(3, 2), "shape": torch.Size([3, 2])},
        "step": 12,
        "losses": [0.5, 0.25],
        "config": {"name": "cdp", "lr": 1e-3, "betas": (0.9, 0.999), "device": None},
    }
    loaded = load_checkpoint(save_checkpoint(tmp_path / "a.pt", state))
    assert torch.equal(loaded["model"]["weight"], state["model"]["weight"])
    for key in ("step", "losses", "config"):
        assert loaded[key] == state[key]
    assert loaded["model"]["shape"] == torch.Size([3, 2])


def test_crash_between_write_and_rename_keeps_previous_checkpoint(tmp_path, monkeypatch):
    manager = CheckpointManager(tmp_path)
    manager.save(10, {"step": 10, "w": torch.ones(4)})

    def power_cut(src, dst):
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(checkpoint.os, "replace", power_cut)
    with pytest.raises(OSError, match="simulated crash"):
        manager.save(20, {"step": 20, "w": torch.zeros(4)})
    monkeypatch.undo()

    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt_00000010.pt"]  # no partial file
    assert manager.latest() == manager.path_for(10)
    assert torch.equal(manager.load_latest()["w"], torch.ones(4))


def test_files_left_by_a_killed_save_are_never_picked(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=None)
    manager.save(20, {"step": 20})
    whole = manager.path_for(20).read_bytes()
    # SIGKILL during save leaves a hidden temp file; a non-atomic copy leaves a truncated one.
    (tmp_path / ".ckpt_00000030.pt.123.abcdef01.tmp").write_bytes(whole[: len(whole) // 2])
    manager.path_for(40).write_bytes(whole[: len(whole) // 2])

    with pytest.warns(UserWarning, match="ckpt_00000040.pt is truncated"):
        assert manager.latest() == manager.path_for(20)
    manager.save(50, {"step": 50})
    assert not list(tmp_path.glob(".*.tmp"))  # the next save cleans up


def test_keep_last_deletes_the_oldest(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=2)
    for step in (5, 10, 100, 1000):
        manager.save(step, {"step": step})
    assert [p.name for p in manager.checkpoints()] == ["ckpt_00000100.pt", "ckpt_00001000.pt"]
    assert manager.load_latest()["step"] == 1000


@pytest.mark.parametrize("keep_fraction", [0.0, 0.1, 0.5, 0.99])
def test_truncated_file_names_the_path(tmp_path, keep_fraction):
    path = save_checkpoint(tmp_path / "run.pt", {"w": torch.randn(64, 64)})
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    with pytest.raises(CheckpointError, match=r"run\.pt is (empty|truncated)"):
        load_checkpoint(path)


def _write_zip_without_torch_layout(path):
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "not a checkpoint")


@pytest.mark.parametrize(
    "write, message",
    [
        (lambda p: p.write_bytes(os.urandom(512)), "expected a torch zip archive"),
        (lambda p: p.write_text("model: mlp\n"), "expected a torch zip archive"),
        (lambda p: torch.save({"a": 1}, p), "not a torchrl_cdp checkpoint"),
        (lambda p: torch.save(torch.ones(2), p), "not a torchrl_cdp checkpoint"),
        (_write_zip_without_torch_layout, "zip archive but not a readable torch checkpoint"),
        (lambda p: torch.save({"format": checkpoint.FORMAT, "version": 99, "state": {}}, p), "version 99"),
    ],
    ids=["random-bytes", "text", "foreign-dict", "bare-tensor", "plain-zip", "newer-version"],
)
def test_foreign_files_give_a_clear_error(tmp_path, write, message):
    path = tmp_path / "foreign.pt"
    write(path)
    with pytest.raises(CheckpointError, match=message) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_pickled_code_is_refused_not_run(tmp_path):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    payload = {"format": checkpoint.FORMAT, "version": 1, "state": {"x": _RunsCodeWhenUnpickled(marker)}}
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="pickled Python objects .*open"):
        load_checkpoint(path)
    assert not marker.exists()


def test_unsafe_state_is_refused_at_save_naming_the_key(tmp_path):
    path = tmp_path / "run.pt"
    with pytest.raises(CheckpointError, match=r"state\['stats'\]\['mean'\] is a numpy\.ndarray"):
        save_checkpoint(path, {"stats": {"mean": np.zeros(3)}})
    assert list(tmp_path.iterdir()) == []


def _draws():
    return random.random(), float(np.random.rand()), torch.rand(3)


def test_rng_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    _draws()
    np.random.randn()  # numpy caches the second gaussian: the state must keep it
    path = save_checkpoint(tmp_path / "rng.pt", {"rng": get_rng_state()})
    expected = _draws()
    random.seed(2), np.random.seed(2), torch.manual_seed(2)
    set_rng_state(load_checkpoint(path)["rng"])
    got = _draws()
    assert got[:2] == expected[:2] and torch.equal(got[2], expected[2])


def test_state_of_and_load_state_into_restore_training_objects(tmp_path):
    def build():
        torch.manual_seed(0)
        model = nn.Linear(3, 2)
        optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=0.5)
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(32), sampler=SamplerWithoutReplacement(), batch_size=4
        )
        return model, optimizer, scheduler, buffer, torch.Generator().manual_seed(3)

    model, optimizer, scheduler, buffer, generator = build()
    buffer.extend(TensorDict({"obs": torch.arange(20.0)}, batch_size=[20]))
    model(torch.randn(5, 3)).sum().backward()
    optimizer.step(), scheduler.step(), buffer.sample(), torch.rand(2, generator=generator)
    state = state_of(model=model, optimizer=optimizer, scheduler=scheduler, buffer=buffer,
                     generator=generator, step=1)
    loaded = load_checkpoint(save_checkpoint(tmp_path / "run.pt", state))

    model2, optimizer2, scheduler2, buffer2, generator2 = build()
    load_state_into(loaded, model=model2, optimizer=optimizer2, scheduler=scheduler2, buffer=buffer2,
                    generator=generator2)
    assert torch.equal(model2.weight, model.weight)
    assert optimizer2.state_dict()["state"][0]["exp_avg"].equal(optimizer.state_dict()["state"][0]["exp_avg"])
    assert scheduler2.get_last_lr() == scheduler.get_last_lr()
    # the sampler without replacement continues the same epoch, the generator the same stream
    assert torch.equal(buffer2.sample()["obs"], buffer.sample()["obs"])
    assert torch.equal(torch.rand(2, generator=generator2), torch.rand(2, generator=generator))
    assert loaded["step"] == 1

    with pytest.raises(CheckpointError, match="no entry 'ema'"):
        load_state_into(loaded, ema=model2)
    with pytest.raises(TypeError, match="read state\\['step'\\]"):
        load_state_into(loaded, step=0)


def test_resolve_resume(tmp_path):
    manager = CheckpointManager(tmp_path / "run")
    assert manager.resolve_resume(False) is None
    assert manager.resolve_resume(None) is None
    assert manager.resolve_resume(True) is None  # nothing yet: a fresh start, not an error
    manager.save(10, {"step": 10})
    manager.save(20, {"step": 20})
    assert manager.resolve_resume(True) == manager.path_for(20)
    assert manager.resolve_resume(str(tmp_path / "run")) == manager.path_for(20)
    assert manager.resolve_resume(manager.path_for(10)) == manager.path_for(10)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        manager.resolve_resume(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no loadable ckpt_\\*.pt checkpoint"):
        manager.resolve_resume(tmp_path)


def _train(run_dir, out, *flags):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    script = REPO / "test" / "_scripts" / "resume_train.py"
    return subprocess.run(
        [sys.executable, str(script), "--dir", str(run_dir), "--out", str(out), *flags],
        env=env, capture_output=True, text=True, timeout=180,
    )


@pytest.mark.slow
def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path):
    full = _train(tmp_path / "full", tmp_path / "full.pt")
    assert full.returncode == 0, full.stderr

    run, out = tmp_path / "killed", tmp_path / "killed.pt"
    killed = _train(run, out, "--kill-at-step", "35")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert [p.name for p in CheckpointManager(run).checkpoints()] == ["ckpt_00000020.pt", "ckpt_00000030.pt"]
    # resume from 30, then die again inside the save at 50, after the temp file, before the rename
    killed_in_save = _train(run, out, "--resume", "--kill-in-save-at-step", "50")
    assert killed_in_save.returncode == -signal.SIGKILL, killed_in_save.stderr
    assert list(run.glob(".ckpt_00000050.pt.*.tmp")) and not (run / "ckpt_00000050.pt").exists()
    resumed = _train(run, out, "--resume")  # from 40
    assert resumed.returncode == 0, resumed.stderr

    expected, got = load_checkpoint(tmp_path / "full.pt"), load_checkpoint(out)
    assert got["losses"] == expected["losses"] and len(got["losses"]) == 60
    # rows over 7 steps, checkpoints every 10: the resumed rows average the same steps as the full run's
    assert got["logged"] == expected["logged"] and [row[2] for row in got["logged"]] == [7] * 8
    for name in ("model", "ema"):
        assert expected[name].keys() == got[name].keys()
        for key, value in expected[name].items():
            assert torch.equal(got[name][key], value), f"{name}.{key} differs after resume"


# --- resume with unreadable checkpoints, keep_last, extra state -------------------------------------

def _plant_pickle(path):
    """A file under a checkpoint name that pickles code (weights-only loading refuses it)."""
    torch.save({"format": checkpoint.FORMAT, "version": 1, "state": {"x": _RunsCodeWhenUnpickled(path.with_suffix(
        ".ran"))}}, path)


def test_resume_with_only_unreadable_checkpoints_is_an_error_naming_them(tmp_path):
    manager = CheckpointManager(tmp_path)
    _plant_pickle(manager.path_for(10))
    whole = save_checkpoint(tmp_path / "whole.pt", {"w": torch.randn(64)}).read_bytes()
    manager.path_for(20).write_bytes(whole[: len(whole) // 2])  # cut short by a copy
    with pytest.warns(UserWarning, match="skipping unreadable checkpoint"):
        with pytest.raises(CheckpointError, match=r"(?s)no loadable ckpt_\*.pt checkpoint .* 2 unreadable one\(s\), so "
                                                  r"the run would restart from step 0: ckpt_00000010.pt: .*pickled "
                                                  r"Python objects.*ckpt_00000020.pt: .*truncated"):
            manager.resolve_resume(True)
    with pytest.warns(UserWarning), pytest.raises(CheckpointError, match="ckpt_00000010.pt"):  # a run folder
        CheckpointManager(tmp_path / "elsewhere").resolve_resume(tmp_path)
    assert not manager.path_for(10).with_suffix(".ran").exists()  # refused, not run
    assert CheckpointManager(tmp_path / "fresh").resolve_resume(True) is None  # no file at all: a fresh start
    manager.save(30, {"step": 30})  # one readable checkpoint: resumed from, the others left alone
    assert manager.resolve_resume(True) == manager.path_for(30)
    assert [p.name for p, _ in manager.unreadable()] == ["ckpt_00000010.pt", "ckpt_00000020.pt"]


def test_unreadable_files_do_not_count_against_keep_last(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=2)
    _plant_pickle(manager.path_for(1000))  # newest by its name, but not a checkpoint
    for step in (10, 20, 30):
        manager.save(step, {"step": step})
    assert [p.name for p in manager.checkpoints()] == ["ckpt_00000020.pt", "ckpt_00000030.pt", "ckpt_00001000.pt"]
    assert [p.name for p, _ in manager.unreadable()] == ["ckpt_00001000.pt"]  # left for its owner to look at
    with pytest.warns(UserWarning, match="ckpt_00001000.pt"):
        assert manager.load_latest()["step"] == 30


def test_registered_state_travels_with_every_checkpoint(tmp_path):
    sums = RunningSums()
    manager = CheckpointManager(tmp_path)
    manager.register_state("log_sums", sums)
    sums.add({"loss": torch.tensor(1.0), "lr": 0.5}, seconds=0.25)
    manager.save(5, {"step": 5})
    state = load_checkpoint(manager.path_for(5))
    assert state["extra_state"]["log_sums"]["count"] == 1
    resumed, other = RunningSums(), CheckpointManager(tmp_path)
    other.register_state("log_sums", resumed)
    assert other.restore_registered(state) == ["log_sums"]
    assert (resumed.count, resumed.seconds, resumed.means()) == (1, 0.25, {"loss": 1.0, "lr": 0.5})
    other.register_state("curriculum", RunningSums())
    with pytest.raises(CheckpointError, match=r"no extra state \['curriculum'\]"):
        other.restore_registered(state)
    assert other.restore_registered(state, strict=False) == ["log_sums"]
    with pytest.raises(ValueError, match="already registered"):
        other.register_state("log_sums", RunningSums())
    with pytest.raises(TypeError, match="state_dict"):
        other.register_state("counter", 3)
    with pytest.raises(CheckpointError, match="without an 'extra_state' entry"):
        manager.save(6, {"extra_state": {}})


def _logged_rows(run_dir, total, stop=None, log_every=3, checkpoint_every=5):
    """A training loop's log rows (mean loss over ``log_every`` steps); with ``stop`` it is killed there
    and resumed from its last checkpoint."""
    manager, sums = CheckpointManager(run_dir, keep_last=None), RunningSums()
    manager.register_state("log_sums", sums)
    step, rows = 0, []
    state = manager.load_latest()
    if state is not None:
        step, rows = state["step"], [tuple(r) for r in state["rows"]]
        manager.restore_registered(state)
    while step < (total if stop is None else stop):
        step += 1
        sums.add({"loss": torch.tensor(float(step * step))})
        if step % log_every == 0:
            rows.append((step, sums.means()["loss"], sums.count))
            sums.reset()
        if step % checkpoint_every == 0:
            manager.save(step, {"step": step, "rows": [list(r) for r in rows]})
    return rows


def test_resumed_logs_equal_an_uninterrupted_run(tmp_path):
    full = _logged_rows(tmp_path / "full", 20)
    _logged_rows(tmp_path / "killed", 20, stop=12)  # checkpoint at 10 holds step 10's pending sum (step 10)
    assert _logged_rows(tmp_path / "killed", 20) == full
    assert [count for *_, count in full] == [3] * 6
