"""Runs of examples/offline_rl/edp_cdp.py with tiny settings on a local PointMaze dataset (CPU, no network):
logs, checkpoint and plot; Q-loss decrease; resume to a longer run and after SIGKILL; Hydra sweeps with the
joblib launcher and their aggregation; the submitit launcher config; bad inputs."""
import importlib.util
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from torchrl_cdp.checkpoint import CheckpointManager, load_checkpoint
from torchrl_cdp.training import check_scalars, read_scalars, required_metrics, scalar_files

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "offline_rl" / "edp_cdp.py"
AGGREGATE = ROOT / "examples" / "offline_rl" / "aggregate.py"
TINY = [
    "replay_buffer.pointmaze_steps=2000", "replay_buffer.pointmaze_reference_episodes=2", "replay_buffer.batch_size=64",
    "network.hidden_dim=32", "network.critic_hidden_dim=32", "network.num_steps=5", "network.num_candidates=8",
    "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=50", "logger.diagnostic_states=4",
    "logger.progress_bar=false",
]
POINTMAZE_METRICS = ["eval/normalized_score", "eval/success_rate"]


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """An empty Minari folder: the first run generates the PointMaze dataset in it, later runs reuse it."""
    return tmp_path_factory.mktemp("minari")


def run_script(args, minari_root, *, timeout=300, popen=False):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    flags = [arg for arg in args if arg.startswith("-")]  # Hydra reads flags before the overrides
    cmd = [sys.executable, str(SCRIPT), *flags, *TINY, *[arg for arg in args if arg not in flags]]
    if popen:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def run_in_process(overrides, run_dir):
    """``main`` of the script called in this process on the composed config (no interpreter start-up):
    for the runs that must fail before training."""
    spec = importlib.util.spec_from_file_location("edp_cdp_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
        cfg = compose("config", overrides=[*TINY, f"hydra.run.dir={run_dir}", *overrides], return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(run_dir)
        HydraConfig.instance().set_config(cfg)
        del cfg["hydra"]
    return module.main.__wrapped__(cfg)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, minari_root):
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    proc = run_script([f"hydra.run.dir={run_dir}", "optim.gradient_steps=60", "logger.log_interval=10",
                       "logger.eval_iter=30", "logger.checkpoint_interval=30", "seed=0"], minari_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return run_dir, proc


@pytest.mark.slow
def test_smoke_run_logs_checkpoint_and_plot(smoke_run, minari_root):
    run_dir, proc = smoke_run
    assert (minari_root / "torchrl_cdp" / "pointmaze" / "umaze-2000steps-seed0-v0").is_dir()  # made on first use
    state = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000060.pt")
    required = required_metrics(state["config"]) + POINTMAZE_METRICS
    assert "train/lambda_max" in required  # the default run is CDP
    assert check_scalars(read_scalars(run_dir), required, final_step=60) == []
    assert {"loss", "optimizer", "scheduler", "sample_generator", "step", "rng", "obs_stats", "config",
            "history"} <= set(state)
    assert state["step"] == 60 and state["config"]["contraction"]["coef"] == 0.1
    assert any(key.startswith("target_actor_network_params") for key in state["loss"])  # the EMA actor
    assert state["obs_stats"]["mean"].shape == (8,)
    assert [path.name for path in CheckpointManager(run_dir / "checkpoints").checkpoints()] == [
        "ckpt_00000030.pt", "ckpt_00000060.pt"]
    assert (run_dir / "training_curves.png").stat().st_size > 10_000
    assert "normalized_score" in proc.stdout and (run_dir / "summary.json").exists()


@pytest.mark.slow
def test_short_seeded_run_lowers_the_q_loss(smoke_run):
    rows = read_scalars(smoke_run[0])["train/loss_qvalue"]
    assert [step for step, _ in rows] == list(range(10, 61, 10))
    assert rows[-1][1] < 0.5 * rows[0][1], rows


@pytest.mark.slow
def test_resume_to_a_longer_run_and_after_sigkill(tmp_path, minari_root):
    run_dir = tmp_path / "run"
    common = [f"hydra.run.dir={run_dir}", "logger.log_interval=10", "logger.checkpoint_interval=20",
              "logger.eval_iter=100", "seed=1", "contraction.coef=0"]
    first = run_script([*common, "optim.gradient_steps=100"], minari_root)
    assert first.returncode == 0, first.stderr[-4000:]
    # resume to 2N, killed (SIGKILL) mid-run after a checkpoint past N
    proc = run_script([*common, "optim.gradient_steps=200", "resume=true"], minari_root, popen=True)
    manager = CheckpointManager(run_dir / "checkpoints")
    deadline = time.monotonic() + 240
    while not (run_dir / "checkpoints" / "ckpt_00000140.pt").exists():
        assert proc.poll() is None, proc.communicate()[1][-4000:]
        assert time.monotonic() < deadline, "no checkpoint at step 140"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    killed_at = int(manager.latest().stem.split("_")[1])
    assert 140 <= killed_at < 200
    last = run_script([*common, "optim.gradient_steps=200", "resume=true"], minari_root)
    assert last.returncode == 0, last.stderr[-4000:]
    assert f"at step {killed_at}" in last.stdout
    state = load_checkpoint(manager.latest())
    assert state["step"] == 200
    assert [step for step, _ in state["history"]["train/loss_qvalue"]] == list(range(10, 201, 10))
    # the rows the killed run logged after its last checkpoint were cut, not repeated
    raw = scalar_files(run_dir)["train/loss_qvalue"].read_text().split()
    assert [int(line.split(",")[0]) for line in raw] == list(range(10, 201, 10))
    assert check_scalars(read_scalars(run_dir), required_metrics(state["config"]), final_step=200) == []


@pytest.mark.slow
def test_resume_between_two_log_rows_logs_what_an_uninterrupted_run_logs(tmp_path, minari_root, monkeypatch):
    # a checkpoint every 15 steps, a log row every 10: the checkpoint at 15 holds the sums of steps 11-15, which
    # the resumed run's row at step 20 must average with steps 16-20 (the log sums are in the checkpoint)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    common = ["seed=2", "optim.gradient_steps=40", "logger.log_interval=10", "logger.checkpoint_interval=15",
              "logger.eval_iter=40", "logger.keep_checkpoints=5"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_in_process(common, straight)
    run_in_process(common, split)
    for step in (30, 40):  # as if killed after the checkpoint at step 15
        (split / "checkpoints" / f"ckpt_{step:08d}.pt").unlink()
    run_in_process([*common, "resume=true"], split)
    a, b = read_scalars(straight), read_scalars(split)
    train = [name for name in a if name.startswith("train/") and name != "train/steps_per_s"]
    assert "train/loss_qvalue" in train and "train/lambda_max" in train
    for name in train:
        assert [step for step, _ in b[name]] == [10, 20, 30, 40], name
        assert b[name] == a[name], name
    assert load_checkpoint(split / "checkpoints" / "ckpt_00000040.pt")["extra_state"]["log_sums"]["count"] == 0


@pytest.mark.slow
def test_joblib_sweep_over_coef_and_seed_then_aggregate(tmp_path, minari_root):
    sweep = tmp_path / "multirun"
    proc = run_script(["-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}",
                       "contraction.coef=0,0.1", "seed=0,1", "optim.gradient_steps=20",
                       "logger.log_interval=10", "logger.eval_iter=20", "logger.checkpoint_interval=20"], minari_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    runs = sorted(p.parent.parent for p in sweep.rglob(".hydra/config.yaml"))
    assert len(runs) == 4
    for run in runs:
        config = load_checkpoint(run / "checkpoints" / "ckpt_00000020.pt")["config"]
        assert check_scalars(read_scalars(run), required_metrics(config) + POINTMAZE_METRICS, final_step=20) == []
    figure, curves = tmp_path / "bars.png", tmp_path / "curves.png"
    agg = subprocess.run([sys.executable, str(AGGREGATE), str(sweep), "--plot", str(figure), "--curves", str(curves)],
                         capture_output=True, text=True, timeout=120)
    assert agg.returncode == 0, agg.stderr
    for png in (figure, curves):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"wrote {png}" in agg.stdout
        agg.stdout = agg.stdout.replace(f"wrote {png}\n", "")
    rows = [line.split("|")[1:-1] for line in agg.stdout.splitlines() if line.startswith("| pointmaze")]
    assert [(row[1].strip(), row[2].strip()) for row in rows] == [("0.0", "2"), ("0.1", "2")]  # coef, runs
    assert "±" in rows[0][4] and (sweep / "results.md").read_text() == agg.stdout


def test_submitit_launcher_config_composes(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
        cfg = compose("config", overrides=["hydra/launcher=submitit_slurm", "hydra.launcher.partition=gpu",
                                           "hydra.launcher.max_num_timeout=3"], return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher")
    assert cfg.hydra.launcher.partition == "gpu" and cfg.hydra.launcher.max_num_timeout == 3


def test_missing_dataset_says_how_to_download_it(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match="minari download D4RL/kitchen/complete-v2"):
        run_in_process(["dataset=D4RL/kitchen/complete-v2"], tmp_path / "run")


def test_env_that_does_not_match_the_dataset_is_a_clear_error(tmp_path, minari_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    with pytest.raises(ValueError, match=r"obs_stats has shape \(8,\), but 'Hopper-v5' gives 11-dim"):
        run_in_process(["env.name=Hopper-v5"], tmp_path / "run")


def test_hdf5_dataset_needs_an_env_name(tmp_path):
    with pytest.raises(ValueError, match="is a D4RL HDF5 file, which names no environment: set env.name"):
        run_in_process([f"dataset={tmp_path / 'hopper-medium-v2.hdf5'}"], tmp_path / "run")


def test_compile_with_the_contraction_term_is_a_clear_error(tmp_path, minari_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    with pytest.raises(ValueError, match="compile.compile=true needs contraction.coef=0"):
        run_in_process(["compile.compile=true"], tmp_path / "run")


def test_fql_row_trains_and_evaluates(tmp_path, minari_root):
    """algo=fql: TorchRL 0.15's FQLLoss through the same buffers, loop, logs and evaluation (skipped on 0.14)."""
    from torchrl_cdp.modules.offline_baselines import fql_unavailable

    reason = fql_unavailable()
    if reason:
        pytest.skip(reason)
    run_dir = tmp_path / "fql"
    proc = run_script([f"hydra.run.dir={run_dir}", "algo=fql", "optim.gradient_steps=20", "logger.log_interval=10",
                       "logger.eval_iter=20", "fql.hidden_dim=32", "fql.critic_hidden_dim=32", "fql.num_layers=2",
                       "fql.critic_num_layers=2", *TINY], minari_root)
    assert proc.returncode == 0, proc.stderr[-3000:]
    scalars = read_scalars(run_dir)
    for name in ("train/loss_flow", "train/loss_actor", "train/loss_qvalue", "eval/normalized_score"):
        assert name in scalars, f"{name} not logged; logged {sorted(scalars)}"
        assert all(math.isfinite(v) for _, v in scalars[name]), (name, scalars[name])
    assert [step for step, _ in scalars["eval/normalized_score"]] == [20]


def test_compiled_networks_train_cdp_and_evaluate(tmp_path, minari_root):
    """compile.networks=true: the actor's backbone and the Q ensemble compiled, the contraction term (the default
    run is CDP) on the eager backbone; the run trains, logs finite losses and evaluates."""
    run_dir = tmp_path / "compiled"
    proc = run_script([f"hydra.run.dir={run_dir}", "compile.networks=true", "optim.gradient_steps=20",
                       "logger.log_interval=10", "logger.eval_iter=20"], minari_root)
    assert proc.returncode == 0, proc.stderr[-3000:]
    scalars = read_scalars(run_dir)
    for name in ("train/loss_actor", "train/loss_contraction", "train/loss_qvalue", "eval/normalized_score"):
        assert name in scalars, f"{name} not logged; logged {sorted(scalars)}"
        assert all(math.isfinite(v) for _, v in scalars[name]), (name, scalars[name])
    assert scalars["train/loss_contraction"][-1][1] > 0
