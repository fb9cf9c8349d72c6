"""sota-check: the smoke mode passes (offline RL and imitation), its log checker fails on non-finite or missing
metrics, and the task scripts run the paper's settings (checked on their dry-run commands)."""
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
ETA = {"kitchen": 0.005, "antmaze_medium_play": 2.0, "antmaze_medium_diverse": 3.0}  # MuJoCo: 1 (docs/method.md, 'Baseline settings')
# paper Table 2 (imitation entries) with Table 5's gammas: low-dim lift/can/square/transport 0.01/0.1/1.0/0.1,
# image lift/can 0.01/0.001, the same gamma for the MLP and the DiT denoiser
TABLE2_GAMMA = {
    "lift_lowdim_mlp": 0.01, "lift_lowdim_dit": 0.01, "can_lowdim_mlp": 0.1, "can_lowdim_dit": 0.1,
    "square_lowdim_mlp": 1.0, "square_lowdim_dit": 1.0, "transport_lowdim_mlp": 0.1, "transport_lowdim_dit": 0.1,
    "lift_image_dit": 0.01, "can_image_dit": 0.001,
}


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
                          capture_output=True, text=True, timeout=480, env={**os.environ, "PYTHON": sys.executable})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "smoke run passed" in proc.stdout
    assert (tmp_path / "multirun" / "results.md").read_text().count("| pointmaze") == 2  # EDP and CDP rows
    imitation = (tmp_path / "multirun_imitation" / "results.md").read_text()
    assert imitation.count("| scripted/lift") == 2 and "success rate" in imitation  # DBC and CDP rows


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
        edp, args = (dict(arg.split("=", 1) for arg in line.split() if "=" in arg) for line in proc.stdout.splitlines())
        assert (edp["algo"], args["algo"]) == ("edp", "cdp") and "contraction.coef" not in edp  # EDP: gamma 0
        assert float(args["contraction.coef"]) == TABLE6[task]
        assert args["optim.gradient_steps"] == "200000" and args["logger.eval_iter"] == "20000"
        assert args["resume"] == "true" and args["hydra.sweep.dir"] == f"/tmp/out/{task}/cdp"
        assert edp["hydra.sweep.dir"] == f"/tmp/out/{task}/edp"
        assert (args["network.hidden_dim"], args["optim.actor_lr"], args["loss.ema_every"]) == ("256", "3e-4", "5")
        assert args["contraction"] == "frobenius_x0"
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


def imitation_config(coef: float, eval_episodes: int = 2, steps: int = 20) -> str:
    return (f"obs: lowdim\nloss:\n  contraction_coef: {coef}\nlogger:\n  eval_episodes: {eval_episodes}\n"
            f"  diagnostic_states: 4\noptim:\n  gradient_steps: {steps}\n")


def test_checker_knows_what_an_imitation_run_logs(tmp_path):
    import doctest

    smoke = load_smoke()
    assert doctest.testmod(smoke).failed == 0
    names = smoke.run_required_metrics({"obs": "image", "loss": {"contraction_coef": 0.01},
                                        "logger": {"eval_episodes": 50, "diagnostic_states": 16}})
    assert {"train/loss_diffusion", "train/lambda_max", "eval/success_rate", "eval/sampler_sensitivity"} <= set(names)
    assert "train/loss_qvalue" not in names  # the offline-RL metrics belong to edp_cdp.py runs
    dbc = smoke.run_required_metrics({"obs": "lowdim", "loss": {"contraction_coef": 0},
                                      "logger": {"eval_episodes": 50, "diagnostic_states": 16}})
    assert "train/lambda_max" not in dbc and "eval/success_rate" in dbc
    complete = {name: [(10, 1.0), (20, 0.5)] for name in names}
    run = write_run(tmp_path / "ok" / "0", 0.01, complete)
    (run / ".hydra" / "config.yaml").write_text(imitation_config(0.01))
    assert smoke.check_runs(tmp_path / "ok") == []
    del complete["eval/success_rate"]
    run = write_run(tmp_path / "missing" / "0", 0.01, complete)
    (run / ".hydra" / "config.yaml").write_text(imitation_config(0.01))
    assert smoke.check_runs(tmp_path / "missing")[0].endswith("metric 'eval/success_rate' is missing")


def test_imitation_task_scripts_run_the_papers_settings():
    scripts = sorted(SOTA.glob("run_dbc_cdp_*.sh"))
    assert sorted(p.stem.removeprefix("run_dbc_cdp_") for p in scripts) == sorted(TABLE2_GAMMA)
    for script in scripts:
        entry = script.stem.removeprefix("run_dbc_cdp_")
        task, obs, denoiser = entry.split("_")
        proc = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60,
                              env={**os.environ, "DRY_RUN": "1", "ROBOMIMIC_DIR": "/data/rm", "OUT": "/tmp/out"})
        assert proc.returncode == 0, proc.stderr
        # one multirun per row: DBC and CDP with the entry's denoiser (ALGOS unset), each in its own folder
        lines = proc.stdout.splitlines()
        rows = ("dbc", "cdp") if denoiser == "mlp" else ("dbc_dit", "cdp_dit")
        assert len(lines) == 2
        for algo, line in zip(rows, lines):
            assert line.split()[1].endswith("examples/imitation/dbc_cdp.py")
            args = dict(arg.split("=", 1) for arg in line.split() if "=" in arg)
            assert args["algo"] == algo and args["hydra.sweep.dir"] == f"/tmp/out/{entry}/{algo}"
            if algo.startswith("cdp"):
                assert float(args["contraction.coef"]) == TABLE2_GAMMA[entry]
                assert args["contraction"] == "frobenius_x0"
                assert args["contraction.time_fraction"] == "1.0"
                assert args["contraction.batch_size"] == "null"
            else:  # the algo file's gamma 0
                assert "contraction.coef" not in args
            assert args["seed"] == "0,1,2" and args["resume"] == "true"
            assert args["optim.gradient_steps"] == "200000" and args["logger.eval_iter"] == "20000"
            assert args["dataset"] == f"/data/rm/{task}/ph/{'low_dim' if obs == 'lowdim' else 'image'}_v15.hdf5"
            assert args["obs"] == obs
            assert (args["replay_buffer.batch_size"], args["loss.ema_decay"], args["replay_buffer.obs_steps"]) == (
                "512", "0.995", "2")
            assert (args["network.num_steps"], args["network.num_extra_steps"], args["logger.eval_episodes"]) == (
                "15", "8", "50")
            if denoiser == "mlp":  # DBC: residual MLP 512 wide, one action per call
                assert (args["network.denoiser"], args["network.hidden_dim"], args["optim.lr"]) == (
                    "residual_mlp", "512", "1e-3")
                assert (args["replay_buffer.horizon"], args["replay_buffer.action_steps"]) == ("1", "1")
            else:  # DiT 384 x 6 x 12 over 16-step chunks, 8 executed
                assert (args["network.denoiser"], args["network.dit.d_model"], args["network.dit.num_layers"],
                        args["network.dit.num_heads"]) == ("dit", "384", "6", "12")
                assert (args["replay_buffer.horizon"], args["replay_buffer.action_steps"]) == ("16", "8")
            if obs == "image":
                assert args["network.image_width"] == "1.0" and args["network.crop_size"] == "76"


def test_run_all_selects_task_families_and_reports_unknown_tasks():
    env = {**os.environ, "DRY_RUN": "1", "OUT": "/tmp/out"}
    proc = subprocess.run(["bash", str(SOTA / "run_all.sh"), "imitation", "hopper_medium"], capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("examples/imitation/dbc_cdp.py") == 20  # 10 entries x (DBC, CDP), one multirun each
    assert proc.stdout.count("examples/offline_rl/edp_cdp.py") == 2  # EDP and CDP, one multirun each
    assert "11 task(s), 0 failed" in proc.stdout
    proc = subprocess.run(["bash", str(SOTA / "run_all.sh"), "lift_lowdim_unet"], capture_output=True, text=True,
                          timeout=60, env=env)
    assert proc.returncode == 1
    assert "unknown task lift_lowdim_unet (no run_edp_cdp_lift_lowdim_unet.sh or run_dbc_cdp_lift_lowdim_unet.sh" \
        in proc.stderr


def test_the_idql_row_runs_the_papers_epsilon_and_learning_rate():
    # the CPU demo's idql.yaml predicts the clean action at 3e-3; sota-check runs the paper's IDQL
    proc = subprocess.run(["bash", str(SOTA / "run_edp_cdp_hopper_medium.sh")], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "DRY_RUN": "1", "D4RL_DIR": "/data/d4rl", "OUT": "/tmp/out",
                                           "ALGOS": "idql"})
    assert proc.returncode == 0, proc.stderr
    (line,) = proc.stdout.splitlines()
    args = dict(arg.split("=", 1) for arg in line.split() if "=" in arg)
    assert (args["algo"], args["network.prediction"], args["optim.actor_lr"]) == ("idql", "epsilon", "3e-4")
