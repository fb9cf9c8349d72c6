"""sota-check: the smoke mode passes, its log checker fails on non-finite or missing metrics, and the task
scripts run the paper's settings (checked on their dry-run commands)."""
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOTA = ROOT / "sota-check"
# paper Table 6 ("Best performing contraction loss weights"); its Medium-Replay row reads "(0.01, ,0.1 0.001)"
TABLE6 = {
    "halfcheetah_medium_expert": 0.01, "hopper_medium_expert": 0.001, "walker2d_medium_expert": 0.01,
    "halfcheetah_medium": 0.01, "hopper_medium": 1.0, "walker2d_medium": 10.0,
    "halfcheetah_medium_replay": 0.01, "hopper_medium_replay": 0.1, "walker2d_medium_replay": 0.001,
    "kitchen_partial": 100.0, "kitchen_mixed": 100.0, "kitchen_complete": 10.0,
    "antmaze_medium_play": 0.001, "antmaze_medium_diverse": 0.001,
}
ETA = {"kitchen": 0.005, "antmaze_medium_play": 2.0, "antmaze_medium_diverse": 3.0}  # MuJoCo: 1 (METHOD.md 5)


def load_smoke():
    spec = importlib.util.spec_from_file_location("sota_smoke", SOTA / "smoke.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_run(run_dir: Path, coef: float, metrics: dict, steps: int = 20) -> Path:
    """A fake run folder: the Hydra config the checker reads and CSVLogger files."""
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "config.yaml").write_text(
        f"loss:\n  contraction_coef: {coef}\nlogger:\n  diagnostic_states: 0\noptim:\n  gradient_steps: {steps}\n")
    for name, rows in metrics.items():
        path = run_dir / "logs" / "exp" / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{step},{value}\n" for step, value in rows))
    return run_dir


def complete_metrics(coef: float, steps: int = 20) -> dict:
    from torchrl_cdp.training import required_metrics

    names = required_metrics({"loss": {"contraction_coef": coef}, "logger": {"diagnostic_states": 0}})
    return {name: [(steps // 2, 1.0), (steps, 0.5)] for name in names}


@pytest.mark.slow
def test_smoke_mode_passes(tmp_path):
    proc = subprocess.run(["bash", str(SOTA / "run_all.sh"), "--smoke", "--workdir", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHON": sys.executable})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "smoke run passed" in proc.stdout
    assert (tmp_path / "multirun" / "results.md").read_text().count("| pointmaze") == 2  # EDP and CDP rows


def test_checker_accepts_complete_logs(tmp_path):
    smoke = load_smoke()
    write_run(tmp_path / "0", 0.0, complete_metrics(0.0))
    write_run(tmp_path / "1", 0.1, complete_metrics(0.1))
    assert smoke.check_runs(tmp_path) == []


def test_checker_fails_on_nan_and_missing_metrics(tmp_path):
    smoke = load_smoke()
    nan = complete_metrics(0.1)
    nan["train/loss_qvalue"] = [(10, 0.3), (20, float("nan"))]
    write_run(tmp_path / "nan" / "0", 0.1, nan)
    missing = complete_metrics(0.1)
    del missing["train/lambda_max"]  # a CDP run must log it
    write_run(tmp_path / "missing" / "0", 0.1, missing)
    short = complete_metrics(0.0, steps=10)  # stopped before its final step
    write_run(tmp_path / "short" / "0", 0.0, short, steps=20)
    assert smoke.check_runs(tmp_path / "nan")[0].endswith(
        "metric 'train/loss_qvalue' has 1 non-finite value(s), first nan at step 20")
    assert smoke.check_runs(tmp_path / "missing")[0].endswith("metric 'train/lambda_max' is missing")
    assert "ends at step 10, expected 20" in smoke.check_runs(tmp_path / "short")[0]
    empty = tmp_path / "empty"
    assert smoke.check_runs(empty) == [f"no run folders (with .hydra/config.yaml) under {empty}"]
    proc = subprocess.run([sys.executable, str(SOTA / "smoke.py"), "--check", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert all(f"{tmp_path / name / '0'}: metric" in proc.stderr for name in ("nan", "missing", "short")), proc.stderr


def test_task_scripts_run_the_papers_settings():
    scripts = sorted(SOTA.glob("run_edp_cdp_*.sh"))
    assert sorted(p.stem.removeprefix("run_edp_cdp_") for p in scripts) == sorted(TABLE6)
    for script in scripts:
        task = script.stem.removeprefix("run_edp_cdp_")
        proc = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60,
                              env={**os.environ, "DRY_RUN": "1", "D4RL_DIR": "/data/d4rl", "OUT": "/tmp/out"})
        assert proc.returncode == 0, proc.stderr
        args = dict(arg.split("=", 1) for arg in proc.stdout.split() if "=" in arg)
        edp, cdp = args["loss.contraction_coef"].split(",")
        assert float(edp) == 0 and float(cdp) == TABLE6[task]
        assert args["optim.gradient_steps"] == "200000" and args["logger.eval_iter"] == "20000"
        assert args["resume"] == "true" and args["hydra.sweep.dir"] == f"/tmp/out/{task}"
        assert (args["network.hidden_dim"], args["optim.actor_lr"], args["loss.ema_every"]) == ("256", "3e-4", "5")
        assert args["loss.contraction_type"] == "frobenius_x0"
        family = task.split("_")[0]
        eta = ETA.get(task, ETA.get(family, 1.0))
        assert float(args["loss.eta"]) == eta
        if family in ("hopper", "walker2d", "halfcheetah"):
            split = task.removeprefix(f"{family}_")
            assert args["dataset"] == f"/data/d4rl/{family}_{split}-v2.hdf5"
            assert args["env.name"] in ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
        else:
            assert args["dataset"].startswith(f"D4RL/{family}/")
            assert (args.get("loss.max_q_backup") == "true") == (family == "antmaze")


def test_log_helpers_docstrings_and_a_line_cut_by_a_kill(tmp_path):
    import doctest

    import torchrl_cdp.training as training

    assert doctest.testmod(training).failed == 0
    write_run(tmp_path / "run", 0.0, {"train/loss_qvalue": [(10, 0.5), (20, 0.25), (30, 0.125)]})
    path = training.scalar_files(tmp_path / "run")["train/loss_qvalue"]
    path.write_text(path.read_text() + "4")  # the process died writing "40,..."
    with pytest.raises(ValueError, match="expected 'step,value', got '4'"):
        training.read_scalars(tmp_path / "run")
    assert training.truncate_scalars(tmp_path / "run", 20) == 1
    assert path.read_text() == "10,0.5\n20,0.25\n"
    assert training.truncate_scalars(tmp_path / "run", 20) == 0
