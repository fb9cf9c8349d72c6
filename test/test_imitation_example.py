"""Runs of examples/imitation/dbc_cdp.py with tiny settings on scripted Lift demos (CPU, no network): logs,
checkpoint, plot and summary; exact resume after a stop and after SIGKILL; data-parallel training under torchrun
(2 CPU processes, gloo); the evaluation policy's normalisation; bad inputs.

The scripted demos are generated once per session (4 demos, about 10 s) in a temporary folder, or taken from
``$TORCHRL_CDP_TEST_ROBOMIMIC_PATH`` when it is set (a folder reused between sessions)."""
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict
from tensordict import TensorDict

from torchrl_cdp.checkpoint import CheckpointManager, load_checkpoint
from torchrl_cdp.training import check_scalars, read_scalars, scalar_files

pytest.importorskip("robosuite")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "imitation" / "dbc_cdp.py"
NUM_DEMOS = 4
TINY = [
    f"replay_buffer.scripted_demos={NUM_DEMOS}", "replay_buffer.batch_size=32", "network.hidden_dim=32",
    "network.num_steps=4", "network.num_extra_steps=2", "contraction.batch_size=16", "loss.ema_start=5",
    "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=20", "logger.diagnostic_states=4",
    "logger.progress_bar=false",
]


def load_module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # the script's dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


SMOKE = load_module(ROOT / "sota-check" / "smoke.py", "sota_smoke")  # the metrics a run must log


@pytest.fixture(scope="session")
def robomimic_root(tmp_path_factory):
    """A folder holding the scripted Lift dataset of ``NUM_DEMOS`` demos, generated once per session."""
    from torchrl_cdp.experts import ensure_robomimic_dataset

    root = Path(os.environ.get("TORCHRL_CDP_TEST_ROBOMIMIC_PATH") or tmp_path_factory.mktemp("robomimic"))
    ensure_robomimic_dataset("lift", NUM_DEMOS, root=root, progress=False)
    return root


def run_script(args, root, *, timeout=300, popen=False, torchrun=False):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"] if torchrun \
        else [sys.executable]
    cmd = [*launcher, str(SCRIPT), *TINY, f"replay_buffer.root={root}", *args]
    if popen:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def run_in_process(overrides, run_dir, root):
    """``main`` of the script called in this process on the composed config (no interpreter start-up):
    for the runs that must fail before training."""
    module = load_module(SCRIPT, "dbc_cdp_example")
    with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
        cfg = compose("config", overrides=[*TINY, f"replay_buffer.root={root}", f"hydra.run.dir={run_dir}",
                                           *overrides], return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(run_dir)
        HydraConfig.instance().set_config(cfg)
        del cfg["hydra"]
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    return module.main.__wrapped__(cfg)


def lowdim_file(root: Path) -> Path:
    from torchrl_cdp.experts import robomimic_dataset_path

    return robomimic_dataset_path("lift", NUM_DEMOS, root=root)


def final_state(run_dir: Path) -> dict:
    return load_checkpoint(CheckpointManager(run_dir / "checkpoints").latest())


def assert_same_tensors(a, b, where="state"):
    """Every tensor equal (bitwise) in two nested checkpoint states."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same_tensors(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tensors(x, y, f"{where}[{i}]")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, robomimic_root):
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    proc = run_script([f"hydra.run.dir={run_dir}", "optim.gradient_steps=40", "logger.log_interval=10",
                       "logger.eval_iter=20", "logger.checkpoint_interval=20", "seed=0"], robomimic_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return run_dir, proc


@pytest.mark.slow
def test_short_run_writes_logs_checkpoint_plot_and_summary(smoke_run, robomimic_root):
    run_dir, proc = smoke_run
    state = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000040.pt")
    required = SMOKE.run_required_metrics(state["config"])
    assert {"train/lambda_max", "eval/success_rate", "eval/sampler_sensitivity"} <= set(required)  # CDP, evaluated
    scalars = read_scalars(run_dir)
    assert check_scalars(scalars, required, final_step=40) == []
    assert [step for step, _ in scalars["eval/success_rate"]] == [20, 40]
    assert all(value == 2 for _, value in scalars["eval/num_episodes"])
    assert {"loss", "ema", "optimizer", "scheduler", "step", "world_size", "process_states", "config", "obs_stats",
            "action_normalizer", "history", "logger"} <= set(state)
    assert state["step"] == 40 and state["config"]["contraction"]["coef"] == 0.01
    assert state["obs_stats"]["mean"].shape == (19,) and state["action_normalizer"]["low"].shape == (7,)
    assert [path.name for path in CheckpointManager(run_dir / "checkpoints").checkpoints()] == [
        "ckpt_00000020.pt", "ckpt_00000040.pt"]
    assert (run_dir / "training_curves.png").stat().st_size > 10_000
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["dataset_file"] == str(lowdim_file(robomimic_root)) and summary["env_name"] == "Lift"
    assert summary["num_demos"] == NUM_DEMOS and summary["gradient_steps"] == 40 and summary["world_size"] == 1
    assert 0.0 <= summary["final"]["eval/success_rate"] <= 1.0
    assert all(math.isfinite(value) for value in summary["final"].values())
    assert summary["train_steps_per_s"] > 0 and "success_rate" in proc.stdout


@pytest.mark.slow
def test_the_ema_actor_is_the_one_evaluated_and_it_lags_the_actor(smoke_run):
    state = load_checkpoint(smoke_run[0] / "checkpoints" / "ckpt_00000040.pt")
    actor = {k.removeprefix("actor_network_params."): v for k, v in state["loss"].items()}
    ema = {k.removeprefix("module."): v for k, v in state["ema"].items() if k.startswith("module.")}
    weight = "denoiser.inp.weight"
    assert int(state["ema"]["num_updates"]) == 40
    # 35 updates with decay 0.995 after loss.ema_start=5: close to, but not equal to, the actor
    assert not torch.equal(actor[weight], ema[weight])
    assert (actor[weight] - ema[weight]).abs().max() < 0.1


@pytest.mark.slow
def test_compiled_networks_train_like_the_eager_run_and_evaluate(smoke_run, tmp_path, robomimic_root):
    """compile.networks=true (the default row is CDP: the compiled backbone, the contraction term's compiled
    tangent Jacobian, the EMA actor's compiled sampler at evaluation): the same seed as the eager smoke run logs
    the same first losses to float rounding, finite values throughout, and evaluates."""
    run_dir = tmp_path / "compiled"
    proc = run_script([f"hydra.run.dir={run_dir}", "optim.gradient_steps=40", "logger.log_interval=10",
                       "logger.eval_iter=20", "logger.checkpoint_interval=20", "seed=0", "compile.networks=true"],
                      robomimic_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    compiled, eager = read_scalars(run_dir), read_scalars(smoke_run[0])
    for name in ("train/loss_diffusion", "train/loss_contraction"):
        assert [step for step, _ in compiled[name]] == [step for step, _ in eager[name]] == [10, 20, 30, 40]
        assert all(math.isfinite(value) for _, value in compiled[name]), (name, compiled[name])
        # the first 10 steps: the same batches, times and noise; only the kernels differ
        assert compiled[name][0][1] == pytest.approx(eager[name][0][1], rel=1e-3), name
    assert [step for step, _ in compiled["eval/success_rate"]] == [20, 40]
    assert all(math.isfinite(value) for _, value in compiled["eval/sampler_sensitivity"])
    state = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000040.pt")
    assert state["config"]["compile"] == {"networks": True}
    assert not any("compiled" in key or "_orig_mod" in key for key in state["loss"])  # the modules' own parameters


def _resume_common(run_dir):
    return [f"hydra.run.dir={run_dir}", "seed=1", "optim.lr_schedule=constant", "logger.log_interval=10",
            "logger.eval_iter=60", "logger.checkpoint_interval=10"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, robomimic_root):
    run_dir = tmp_path_factory.mktemp("resume") / "straight"
    proc = run_script([*_resume_common(run_dir), "optim.gradient_steps=60"], robomimic_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return final_state(run_dir)


def _assert_same_run(state, reference):
    assert state["step"] == reference["step"] == 60
    for key in ("loss", "ema", "optimizer", "scheduler", "process_states"):
        assert_same_tensors(state[key], reference[key], key)
    assert state["history"]["train/loss_diffusion"] == reference["history"]["train/loss_diffusion"]


@pytest.mark.slow
def test_stopped_run_resumed_to_2n_equals_an_uninterrupted_2n_run(tmp_path, robomimic_root, uninterrupted):
    run_dir = tmp_path / "run"
    # N steps (the first run ends with an evaluation at step N, which the uninterrupted run does not have:
    # evaluation must leave the training stream untouched), then resumed to 2N
    first = run_script([*_resume_common(run_dir), "optim.gradient_steps=30"], robomimic_root)
    assert first.returncode == 0, first.stderr[-4000:]
    second = run_script([*_resume_common(run_dir), "optim.gradient_steps=60", "resume=true"], robomimic_root)
    assert second.returncode == 0, second.stderr[-4000:]
    assert "resuming from" in second.stdout and "at step 30" in second.stdout
    _assert_same_run(final_state(run_dir), uninterrupted)


@pytest.mark.slow
def test_run_killed_mid_way_and_resumed_equals_an_uninterrupted_run(tmp_path, robomimic_root, uninterrupted):
    run_dir = tmp_path / "run"
    proc = run_script([*_resume_common(run_dir), "optim.gradient_steps=60"], robomimic_root, popen=True)
    first_checkpoint = run_dir / "checkpoints" / "ckpt_00000010.pt"
    deadline = time.monotonic() + 240
    while not first_checkpoint.exists():
        assert proc.poll() is None, proc.communicate()[1][-4000:]
        assert time.monotonic() < deadline, "no checkpoint at step 10"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    killed_at = final_state(run_dir)["step"]
    assert 10 <= killed_at < 60  # the final evaluation, then the last checkpoint, come after step 60
    last = run_script([*_resume_common(run_dir), "optim.gradient_steps=60", "resume=true"], robomimic_root)
    assert last.returncode == 0, last.stderr[-4000:]
    assert f"at step {killed_at}" in last.stdout
    _assert_same_run(final_state(run_dir), uninterrupted)
    # the rows the killed run logged after its last checkpoint were cut, not repeated
    raw = scalar_files(run_dir)["train/loss_diffusion"].read_text().split()
    assert [int(line.split(",")[0]) for line in raw] == list(range(10, 61, 10))


@pytest.mark.slow
def test_resume_between_two_log_rows_logs_what_an_uninterrupted_run_logs(tmp_path, robomimic_root):
    # a checkpoint every 15 steps, a log row every 10: the resumed row at step 20 averages steps 11-20, as the
    # uninterrupted run's does (each process's log sums travel in the checkpoint's process_states)
    common = ["seed=1", "optim.gradient_steps=40", "logger.log_interval=10", "logger.checkpoint_interval=15",
              "logger.eval_episodes=0", "logger.keep_checkpoints=5"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_in_process([*common, f"hydra.run.dir={straight}"], straight, robomimic_root)
    run_in_process([*common, f"hydra.run.dir={split}"], split, robomimic_root)
    for step in (30, 40):  # as if killed after the checkpoint at step 15
        (split / "checkpoints" / f"ckpt_{step:08d}.pt").unlink()
    run_in_process([*common, f"hydra.run.dir={split}", "resume=true"], split, robomimic_root)
    a, b = read_scalars(straight), read_scalars(split)
    train = [name for name in a if name.startswith("train/") and name != "train/steps_per_s"]
    assert {"train/loss_diffusion", "train/loss_contraction", "train/lambda_max"} <= set(train)
    for name in train:
        assert [step for step, _ in b[name]] == [10, 20, 30, 40], name
        assert b[name] == a[name], name
    assert final_state(split)["process_states"][0]["log_sums"]["count"] == 0


@pytest.mark.slow
def test_data_parallel_under_torchrun_on_two_cpu_processes(tmp_path, robomimic_root):
    run_dir = tmp_path / "ddp"
    overrides = [f"hydra.run.dir={run_dir}", "optim.gradient_steps=20", "logger.log_interval=10",
                 "logger.eval_iter=10", "logger.checkpoint_interval=10", "logger.eval_episodes=3"]
    proc = run_script(overrides, robomimic_root, torchrun=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    ranks = [json.loads((run_dir / "ranks" / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["world_size"] for r in ranks] == [2, 2] and [r["step"] for r in ranks] == [20, 20]
    # gradients averaged in backward: the same weights on both processes; rank 0's EMA (which lags the
    # weights) was sent to rank 1 for the evaluation at the last step ...
    assert ranks[0]["params_sha256"] == ranks[1]["params_sha256"]
    assert ranks[0]["ema_sha256"] == ranks[1]["ema_sha256"] != ranks[0]["params_sha256"]
    # ... from each process's own seeded batches
    assert ranks[0]["local_loss_diffusion"] != ranks[1]["local_loss_diffusion"]
    assert all(math.isfinite(r["local_loss_diffusion"]) for r in ranks)
    # 3 evaluation episodes per evaluation, split 2 + 1, summed over the processes
    assert [r["eval_episodes_run"] for r in ranks] == [[2, 2], [1, 1]]
    scalars = read_scalars(run_dir)
    assert [value for _, value in scalars["eval/num_episodes"]] == [3.0, 3.0]
    state = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000020.pt")
    assert check_scalars(scalars, SMOKE.run_required_metrics(state["config"]), final_step=20) == []
    # one checkpoint series (rank 0's), holding both processes' random streams
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["ckpt_00000010.pt", "ckpt_00000020.pt"]
    assert state["world_size"] == 2 and len(state["process_states"]) == 2
    streams = [s["sample_generator"] for s in state["process_states"]]
    assert not torch.equal(*streams)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["final"]["eval/num_episodes"] == 3
    # each process's stream continues exactly only with as many processes
    with pytest.raises(ValueError, match=r"trained by 2 process\(es\), this job has 1"):
        run_in_process([*overrides, "resume=true"], run_dir, robomimic_root)


@pytest.mark.slow
def test_image_observations_with_a_dit_denoiser(tmp_path):
    from torchrl_cdp.envs.robosuite import offscreen_rendering_problem

    problem = offscreen_rendering_problem()
    if problem is not None:
        pytest.skip(f"needs offscreen rendering: {problem}")
    run_dir = tmp_path / "run"
    # 2 scripted demos with 84x84 agentview + eye-in-hand images, a CPU-sized ResNet-18 per camera, a small DiT
    proc = run_script([f"hydra.run.dir={run_dir}", "obs=image", "network.denoiser=dit",
                       "replay_buffer.scripted_demos=2", "network.image_width=0.125", "replay_buffer.batch_size=4", "contraction.batch_size=2",
                       "optim.gradient_steps=6", "logger.log_interval=3", "logger.eval_iter=6",
                       "logger.checkpoint_interval=6", "logger.eval_episodes=1", "logger.eval_envs=1",
                       "env.max_episode_steps=10", "logger.diagnostic_states=2", "network.num_steps=3",
                       "network.num_extra_steps=1"], tmp_path / "robomimic")
    assert proc.returncode == 0, proc.stderr[-4000:]
    state = final_state(run_dir)
    assert check_scalars(read_scalars(run_dir), SMOKE.run_required_metrics(state["config"]), final_step=6) == []
    weights = state["loss"]
    assert any(".image_encoders.agentview_image.trunk." in k for k in weights)
    assert any(".image_encoders.robot0_eye_in_hand_image." in k for k in weights)
    assert any(".denoiser.blocks.1.adaln." in k for k in weights)  # the DiT's second block
    assert state["obs_stats"]["mean"].shape == (9,)  # proprioception only: eef pos, quat, gripper
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["obs"], summary["denoiser"], summary["num_demos"]) == ("image", "dit", 2)
    assert summary["dataset_file"].endswith("image84-2demos-seed0-v0.hdf5")


def test_policy_maps_env_observations_and_actions_through_the_dataset_normalisers():
    from torchrl_cdp.data import ActionNormalizer, ObservationNormStats

    module = load_module(SCRIPT, "dbc_cdp_example")
    seen = {}

    class Actor(torch.nn.Module):  # records its input, returns the chunk of normalised actions [0.5, ..]
        in_keys = ["observation"]
        action_low = torch.tensor([-1.0])

        def forward(self, td):
            seen["observation"] = td["observation"]
            return td.set("action", torch.full((*td.batch_size, 3, 2), 0.5))

    stats = ObservationNormStats(mean=torch.tensor([1.0, 2.0]), std=torch.tensor([2.0, 4.0]), eps=1e-3)
    normalizer = ActionNormalizer(low=torch.tensor([0.0, -4.0]), high=torch.tensor([2.0, 4.0]))
    policy = module.EnvUnitsPolicy(Actor(), stats, normalizer)
    td = policy(TensorDict({"observation": torch.tensor([[[3.0, 6.0], [1.0, 2.0]]])}, [1]))
    expected = (torch.tensor([[[3.0, 6.0], [1.0, 2.0]]]) - stats.mean) / (stats.std + 1e-3)
    torch.testing.assert_close(seen["observation"], expected)
    torch.testing.assert_close(td["action"], torch.tensor([1.5, 2.0]).expand(1, 3, 2))
    assert module.episode_shares(5, 2) == [3, 2] and module.episode_shares(3, 3) == [1, 1, 1]


def test_unknown_dataset_path_says_how_to_download(tmp_path, robomimic_root):
    with pytest.raises(FileNotFoundError, match=r"no such file. Robomimic's datasets: `python -m "
                                                r"robomimic.scripts.download_datasets"):
        run_in_process([f"dataset={tmp_path / 'lift' / 'ph' / 'low_dim_v15.hdf5'}"], tmp_path / "run", robomimic_root)
    with pytest.raises(ValueError, match=r"dataset='lift': expected scripted/<task> \(can, lift, square\) or the path"):
        run_in_process(["dataset=lift"], tmp_path / "run", robomimic_root)
    with pytest.raises(ValueError,
                       match="the scripted demos cover the tasks \\['can', 'lift', 'square'\\], not 'transport'"):
        run_in_process(["dataset=scripted/transport"], tmp_path / "run", robomimic_root)


def test_a_file_that_is_not_robomimic_format_is_a_clear_error(tmp_path, robomimic_root):
    path = tmp_path / "notes.hdf5"
    path.write_text("not an HDF5 file")
    with pytest.raises(ValueError, match="is not an HDF5 file .*expected a robomimic dataset"):
        run_in_process([f"dataset={path}"], tmp_path / "run", robomimic_root)


def test_image_observations_without_offscreen_rendering_are_a_clear_error(tmp_path, robomimic_root, monkeypatch):
    from torchrl_cdp.envs.robosuite import offscreen_rendering_problem

    monkeypatch.setenv("MUJOCO_GL", "glx")  # GLX with no X display: robosuite cannot render offscreen
    monkeypatch.delenv("DISPLAY", raising=False)
    offscreen_rendering_problem.cache_clear()
    try:
        with pytest.raises(RuntimeError, match="obs=image: evaluating camera-image policies in robosuite needs "
                                               "offscreen rendering, which is unavailable here: .*MUJOCO_GL=glx"):
            run_in_process(["obs=image"], tmp_path / "run", robomimic_root)
    finally:
        offscreen_rendering_problem.cache_clear()


def test_image_observations_need_an_image_dataset(tmp_path, robomimic_root):
    with pytest.raises(ValueError, match=r"obs=image needs the camera images \['agentview_image', "
                                         r"'robot0_eye_in_hand_image'\] in .*low_dim-4demos"):
        run_in_process([f"dataset={lowdim_file(robomimic_root)}", "obs=image", "logger.eval_episodes=0"],
                       tmp_path / "run", robomimic_root)


@pytest.mark.parametrize("overrides, match", [
    (["replay_buffer.action_steps=9"], "action_steps=9 exceeds the predicted chunk replay_buffer.horizon=8"),
    (["obs=pixels"], "obs must be 'lowdim' or 'image', got 'pixels'"),
    (["env.name=stack"], "env.name must be one of \\['can', 'lift', 'square', 'transport'\\] or null"),
    (["network.denoiser=transformer", "logger.eval_episodes=0"], "unknown denoiser 'transformer'"),
    (["contraction.type=spectral", "logger.eval_episodes=0"], "unknown contraction type 'spectral'; expected"),
])
def test_bad_settings_are_clear_errors(tmp_path, robomimic_root, overrides, match):
    with pytest.raises(ValueError, match=match):
        run_in_process(overrides, tmp_path / "run", robomimic_root)


@pytest.mark.slow
def test_resume_with_other_settings_names_them(smoke_run, robomimic_root):
    run_dir = smoke_run[0]
    with pytest.raises(ValueError, match=r"other settings \(contraction.coef: 0.01 -> 0.1\)"):
        run_in_process([f"hydra.run.dir={run_dir}", "optim.gradient_steps=40", "logger.log_interval=10",
                        "logger.eval_iter=20", "logger.checkpoint_interval=20", "resume=true",
                        "contraction.coef=0.1"], run_dir, robomimic_root)
