"""The imitation rows of examples/imitation/dbc_cdp.py (``algo=NAME``, examples/imitation/algo/): every name composes
and builds its actor and loss with its own settings; BC-GMM, DP-Unet and CDP-DiT train a few seeded steps and are
evaluated in robosuite; BC-GMM resumes exactly; contraction on BC-GMM and unknown names are clear errors; the
sota-check runs the requested Table 2 rows with their own settings (checked on the dry-run commands, composed).

The scripted demos are generated once per session (4 demos, about 10 s) in a temporary folder, or taken from
``$TORCHRL_CDP_TEST_ROBOMIMIC_PATH`` when it is set (a folder reused between sessions)."""
import importlib.util
import json
import math
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.errors import MissingConfigException
from omegaconf import open_dict
from tensordict import TensorDict

from torchrl_cdp.checkpoint import load_checkpoint
from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.runs import LEGACY_CONTRACTION_KEYS
from torchrl_cdp.training import check_scalars, config_differences, read_scalars

pytest.importorskip("robosuite")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "imitation" / "dbc_cdp.py"
NUM_DEMOS = 4
# tiny networks for every row, a few solver steps, 2 evaluation episodes of 20 steps
TINY = [
    f"replay_buffer.scripted_demos={NUM_DEMOS}", "replay_buffer.batch_size=16", "network.hidden_dim=32",
    "network.dit.d_model=32", "network.dit.num_layers=1", "network.dit.num_heads=2", "network.unet.down_dims=[16,32]",
    "network.unet.step_embed_dim=16", "gmm.hidden_dim=32", "network.num_steps=3", "contraction.batch_size=4",
    "loss.ema_start=2", "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=20",
    "logger.diagnostic_states=2", "logger.progress_bar=false", "logger.log_interval=5",
]

# what each row is, written out here (not read from the yaml files): denoiser, solver / steps / schedule /
# grid / Diffusion-X steps, (obs_steps, horizon, action_steps), gamma; bc_gmm: no sampler
ROWS = {
    "cdp": ("residual_mlp", ("dpmsolver++_2m", 15, "linear", "logsnr", 8), (2, 8, 4), 0.01),
    "dbc": ("residual_mlp", ("dpmsolver++_2m", 15, "linear", "logsnr", 8), (2, 8, 4), 0.0),
    "dbc_dit": ("dit", ("dpmsolver++_2m", 15, "linear", "logsnr", 8), (2, 16, 8), 0.0),
    "cdp_dit": ("dit", ("dpmsolver++_2m", 15, "linear", "logsnr", 8), (2, 16, 8), 0.01),
    "dp_dit": ("dit", ("ddpm", 100, "cosine", "uniform", 0), (2, 16, 8), 0.0),
    "dp_unet": ("unet", ("ddpm", 100, "cosine", "uniform", 0), (2, 16, 8), 0.0),
    "cdp_unet": ("unet", ("ddpm", 100, "cosine", "uniform", 0), (2, 16, 8), 0.01),
    "bc_gmm": (None, None, (1, 1, 1), 0.0),
}
DENOISER_CLASSES = {"residual_mlp": "ResidualMLPDenoiser", "dit": "DiT1dDenoiser", "unet": "ConditionalUnet1d"}


def load_module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # the script's dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


EXAMPLE = load_module(SCRIPT, "dbc_cdp_baselines_example")


def compose_config(overrides, *, hydra_config=False):
    with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_config)


@pytest.fixture(scope="session")
def robomimic_root(tmp_path_factory):
    """A folder holding the scripted Lift dataset of ``NUM_DEMOS`` demos, generated once per session."""
    from torchrl_cdp.experts import ensure_robomimic_dataset

    root = Path(os.environ.get("TORCHRL_CDP_TEST_ROBOMIMIC_PATH") or tmp_path_factory.mktemp("robomimic"))
    ensure_robomimic_dataset("lift", NUM_DEMOS, root=root, progress=False)
    return root


def run_in_process(overrides, run_dir, root):
    """``main`` of the script on the composed config, in this process (no interpreter start-up)."""
    cfg = compose_config([*TINY, f"replay_buffer.root={root}", f"hydra.run.dir={run_dir}", *overrides],
                         hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(run_dir)
        HydraConfig.instance().set_config(cfg)
        del cfg["hydra"]
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    return EXAMPLE.main.__wrapped__(cfg)


@pytest.mark.parametrize("algo", list(ROWS))
def test_every_algo_composes_and_builds_its_row(algo):
    from torchrl.objectives import BCLoss

    from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
    from torchrl_cdp.modules.gmm import GaussianMixtureActor

    row = compose_config([f"algo={algo}"])
    denoiser, sampler, (obs_steps, horizon, action_steps), gamma = ROWS[algo]
    rb, net = row.replay_buffer, row.network
    assert row.algo.name == algo and (rb.obs_steps, rb.horizon, rb.action_steps) == (obs_steps, horizon, action_steps)
    assert row.contraction.coef == gamma
    if sampler is not None:
        assert (net.denoiser, net.prediction) == (denoiser, "epsilon")
        assert (net.solver, net.num_steps, net.schedule, net.time_spacing, net.num_extra_steps) == sampler
    cfg = compose_config([f"algo={algo}", *TINY])  # the same row with tiny networks and 3 solver steps
    torch.manual_seed(0)
    contraction = ContractionConfig.from_dict(cfg.contraction)
    actor, loss = EXAMPLE.make_actor_and_loss(cfg, contraction, (horizon, 7), 19)
    batch = TensorDict({"observation": torch.randn(6, obs_steps, 19), "action": torch.rand(6, horizon, 7) * 2 - 1}, [6])
    out = loss(batch)
    spec = EXAMPLE.algo_spec(cfg, contraction)
    assert (spec.name, spec.family, spec.diffusion) == (algo, "imitation", algo != "bc_gmm")
    assert spec.uses_contraction == algo.startswith("cdp") and (spec.baseline is None) == (not spec.uses_contraction)
    assert EXAMPLE.loss_terms(spec) == tuple(k for k in out.keys() if k.startswith("loss_"))
    total = sum(out[name] for name in EXAMPLE.loss_terms(spec))
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None for p in loss.parameters() if p.requires_grad)
    if algo == "bc_gmm":
        assert isinstance(actor, GaussianMixtureActor) and isinstance(loss, BCLoss)
        assert actor.num_modes == 5 and (row.optim.lr, row.optim.lr_schedule, row.loss.ema_decay) == (1e-4, "constant",
                                                                                                       0.0)
        # BCLoss's likelihood path: the loss is the chunk's negative log-likelihood under the mixture
        nll = -actor.get_dist(batch.clone()).log_prob(batch["action"]).mean()
        torch.testing.assert_close(out["loss_bc"], nll)
    else:
        assert isinstance(actor, ContractiveDiffusionActor) and isinstance(loss, DBCLoss)
        assert type(actor.denoiser).__name__ == DENOISER_CLASSES[denoiser]
        assert (actor.solver, type(actor.schedule).__name__.removesuffix("VPSchedule").lower(), actor.time_spacing,
                actor.num_extra_steps) == (sampler[0], *sampler[2:]) and actor.num_steps == 3
        assert actor.prediction == "epsilon" and loss.contraction.coef == gamma
        assert torch.isnan(out["lambda_max"]) == (gamma == 0)
    with torch.no_grad():
        acted = actor.eval()(TensorDict({"observation": torch.randn(3, obs_steps, 19)}, [3]))["action"]
    assert acted.shape == (3, horizon, 7) and bool((acted.abs() <= 1).all())


@pytest.mark.parametrize("preset, kind", [("default", "frobenius_x0"), ("none", "frobenius_x0"),
                                          ("step_map", "step_map"), ("frobenius", "frobenius"),
                                          ("eigen", "eigen"), ("frobenius_x0", "frobenius_x0"),
                                          ("rayleigh_x0", "rayleigh_x0")])
def test_contraction_presets_keep_the_imitation_settings_and_the_rows_gamma(preset, kind):
    for algo, gamma in (("cdp", 0.01), ("cdp_unet", 0.01), ("dbc_dit", 0.0)):
        contraction = ContractionConfig.from_dict(compose_config([f"algo={algo}", f"contraction={preset}"]).contraction)
        assert contraction.type == kind and contraction.coef == (0.0 if preset == "none" else gamma)
        assert (contraction.time_fraction, contraction.batch_size) == (0.1, 64)  # the late 10%; CPU cost


def test_the_mlp_rows_train_at_the_recipe_rate_the_others_at_their_own():
    # docs/recipe.md, "Imitation": 3e-3 for cdp / dbc (measured); the other rows keep theirs (not measured at 3e-3)
    rates = {algo: compose_config([f"algo={algo}"]).optim.lr for algo in ("cdp", "dbc", "dbc_dit", "dp_unet", "bc_gmm")}
    assert rates == {"cdp": 3e-3, "dbc": 3e-3, "dbc_dit": 1e-3, "dp_unet": 1e-3, "bc_gmm": 1e-4}


def test_command_line_overrides_beat_the_algo_files():
    assert compose_config(["algo=dbc", "contraction.coef=0.1"]).contraction.coef == 0.1
    cfg = compose_config(["algo=dp_unet", "network.num_steps=10", "replay_buffer.horizon=8"])
    assert (cfg.network.num_steps, cfg.replay_buffer.horizon, cfg.network.solver) == (10, 8, "ddpm")
    assert compose_config([]).algo.name == "cdp"  # the default row: the config as it was before the switch


def test_unknown_algo_and_contraction_on_bc_gmm_are_clear_errors(tmp_path, robomimic_root):
    with pytest.raises(MissingConfigException, match=r"Could not find 'algo/bc_gmn'(.|\n)*bc_gmm"):
        compose_config(["algo=bc_gmn"])
    with pytest.raises(ValueError, match=r"algo=bc_gmm has no diffusion sampler to contract: "
                                         r"contraction.coef must be 0, got 0.01"):
        run_in_process(["algo=bc_gmm", "contraction.coef=0.01"], tmp_path / "run", robomimic_root)
    with pytest.raises(ValueError, match=r"algo.name must be one of \['bc_gmm', 'dp_dit', .*'cdp'\].*got 'dp'"):
        run_in_process(["algo.name=dp"], tmp_path / "run", robomimic_root)
    # a CDP row without its term is its baseline under the CDP name: said, not forbidden (a gamma sweep may hold 0)
    with pytest.warns(UserWarning, match="algo=cdp_unet with contraction.coef=0 trains dp_unet but records"), \
            pytest.raises(ValueError, match="obs must be"):
        run_in_process(["algo=cdp_unet", "contraction.coef=0", "obs=depth"], tmp_path / "run", robomimic_root)


@pytest.mark.slow
@pytest.mark.parametrize("algo, extra", [
    ("bc_gmm", ["optim.lr=1e-3"]),
    ("dp_unet", []),
    ("cdp_dit", ["contraction.type=frobenius_x0"]),
])
def test_a_few_seeded_steps_and_an_evaluation_in_robosuite(tmp_path, robomimic_root, algo, extra):
    run_dir = tmp_path / "run"
    success = run_in_process([f"algo={algo}", "seed=0", "optim.gradient_steps=20", "logger.eval_iter=20",
                              "logger.checkpoint_interval=20", *extra], run_dir, robomimic_root)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == algo and summary["gradient_steps"] == 20
    assert success == summary["final"]["eval/success_rate"] and 0.0 <= success <= 1.0
    assert summary["final"]["eval/num_episodes"] == 2
    assert all(math.isfinite(value) for value in summary["final"].values())
    state = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000020.pt")
    assert state["config"]["algo"]["name"] == algo and state["exp_name"] == f"{algo}_scripted-lift_lowdim_seed0"
    scalars = read_scalars(run_dir)
    if algo == "bc_gmm":  # TorchRL's BCLoss; no sampler, so neither a contraction term nor a sensitivity
        required = ["train/loss_bc", "train/lr", "eval/success_rate"]
        assert not {"train/loss_diffusion", "train/loss_contraction", "eval/sampler_sensitivity"} & set(scalars)
        losses = [value for _, value in scalars["train/loss_bc"]]
        assert losses[-1] < losses[0]  # the negative log-likelihood falls in 20 steps
        assert summary["denoiser"] is None
    else:
        required = ["train/loss_diffusion", "train/loss_contraction", "eval/sampler_sensitivity", "eval/success_rate"]
        assert ("train/lambda_max" in scalars) == (algo == "cdp_dit")
    assert check_scalars(scalars, required, final_step=20) == []


@pytest.mark.slow
def test_bc_gmm_resumed_from_a_checkpoint_continues_exactly(tmp_path, robomimic_root):
    run_dir = tmp_path / "run"
    common = ["algo=bc_gmm", "seed=3", "optim.gradient_steps=20", "logger.checkpoint_interval=10",
              "logger.eval_iter=20", "logger.eval_episodes=1", "logger.eval_envs=1"]
    run_in_process(common, run_dir, robomimic_root)
    straight = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000020.pt")
    # continue from step 10 of the same run: steps 11-20 again, from the saved weights, optimiser and streams
    run_in_process([*common, f"resume={run_dir / 'checkpoints' / 'ckpt_00000010.pt'}"], run_dir, robomimic_root)
    resumed = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000020.pt")
    for key in ("loss", "ema", "optimizer", "process_states"):
        for name, tensor in _tensors(straight[key]):
            other = dict(_tensors(resumed[key]))[name]
            assert torch.equal(tensor, other), f"{key}{name}"
    assert resumed["history"]["train/loss_bc"] == straight["history"]["train/loss_bc"]
    # a resume must keep the row
    with pytest.raises(ValueError, match=r"other settings \(.*algo.name: 'bc_gmm' -> 'cdp'"):
        run_in_process(["seed=3", "optim.gradient_steps=20", "logger.checkpoint_interval=10", "logger.eval_iter=20",
                        "logger.eval_episodes=1", "logger.eval_envs=1", "resume=true"], run_dir, robomimic_root)


def _tensors(state, prefix=""):
    if isinstance(state, torch.Tensor):
        yield prefix, state
    elif isinstance(state, dict):
        for key, value in state.items():
            yield from _tensors(value, f"{prefix}[{key!r}]")
    elif isinstance(state, (list, tuple)):
        for i, value in enumerate(state):
            yield from _tensors(value, f"{prefix}[{i}]")


def test_runs_made_before_the_switch_resume_under_their_row():
    current = EXAMPLE.OmegaConf.to_container(compose_config(["algo=cdp_dit"]), resolve=True)
    # the config of that script: no algo, GMM, UNet, time grid or compile keys, the contraction settings under loss
    old = {key: value for key, value in current.items() if key not in ("algo", "gmm", "contraction", "compile")}
    old["network"] = {k: v for k, v in current["network"].items() if k not in ("unet", "time_spacing")}
    legacy = {new: old_key for old_key, new in LEGACY_CONTRACTION_KEYS.items() if old_key != "num_probes"}
    old["loss"] = {**current["loss"], **{legacy[k]: v for k, v in current["contraction"].items() if k in legacy}}
    upgraded = EXAMPLE.upgrade_legacy_config(old, current)
    assert upgraded["algo"] == current["algo"] and upgraded["network"]["time_spacing"] == "logsnr"
    assert upgraded["compile"] == {"networks": False}  # it ran eagerly
    assert config_differences(upgraded, current) == []
    assert "algo" not in old  # the checkpoint's own dict is left as it was
    # a run labelled by its coefficient and denoiser when the current row is not a diffusion row
    gmm = EXAMPLE.OmegaConf.to_container(compose_config(["algo=bc_gmm"]), resolve=True)
    assert EXAMPLE.upgrade_legacy_config(old, gmm)["algo"] == {"name": "cdp_dit"}
    assert EXAMPLE.legacy_algo_name({"loss": {"contraction_coef": 0.0}, "network": {"denoiser": "residual_mlp"}}) == "dbc"
    assert EXAMPLE.legacy_algo_name({"loss": {"contraction_coef": 0.1}, "network": {"denoiser": "residual_mlp"}}) == "cdp"
    assert EXAMPLE.legacy_algo_name({"loss": {"contraction_coef": 0.0}, "network": {"denoiser": "dit"}}) == "dbc_dit"


def sota_commands(script: str, algos: str | None = None) -> list[list[str]]:
    env = {**os.environ, "DRY_RUN": "1", "ROBOMIMIC_DIR": "/data/rm", "OUT": "/tmp/out"}
    env.pop("ALGOS", None)
    if algos is not None:
        env["ALGOS"] = algos
    proc = subprocess.run(["bash", str(ROOT / "sota-check" / script)], capture_output=True, text=True, timeout=60,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    return [shlex.split(line) for line in proc.stdout.splitlines()]


def sota_config(cmd: list[str]):
    """The config one seed of a dry-run multirun command composes to (launcher and sweep keys left out)."""
    overrides = [arg for arg in cmd[3:] if "=" in arg and not arg.startswith(("hydra", "seed="))]
    return compose_config([*overrides, "seed=0"])


def test_sota_check_runs_the_requested_table2_rows_with_their_own_settings():
    # the default rows of an entry: DBC and CDP with its denoiser (mlp: DBC's residual MLP, one action per call)
    mlp = sota_commands("run_dbc_cdp_square_lowdim_mlp.sh")
    assert [next(a for a in c if a.startswith("hydra.sweep.dir=")) for c in mlp] == [
        "hydra.sweep.dir=/tmp/out/square_lowdim_mlp/dbc", "hydra.sweep.dir=/tmp/out/square_lowdim_mlp/cdp"]
    dbc, cdp = (sota_config(c) for c in mlp)
    assert (dbc.algo.name, dbc.contraction.coef, cdp.algo.name, cdp.contraction.coef) == ("dbc", 0, "cdp", 1.0)
    assert (cdp.network.hidden_dim, cdp.replay_buffer.horizon, cdp.replay_buffer.batch_size, cdp.optim.lr) == (
        512, 1, 512, 1e-3)
    assert cdp.contraction.type == "frobenius_x0" and cdp.contraction.batch_size is None
    assert [sota_config(c).algo.name for c in sota_commands("run_dbc_cdp_lift_lowdim_dit.sh")] == ["dbc_dit", "cdp_dit"]
    # every Table 2 column of an entry, in the paper's order, each in its own folder of the entry's
    commands = sota_commands("run_dbc_cdp_can_lowdim_dit.sh", "table2")
    rows = {cfg.algo.name: cfg for cfg in map(sota_config, commands)}
    assert list(rows) == ["bc_gmm", "dp_dit", "dp_unet", "dbc_dit", "cdp_dit", "cdp_unet"]
    assert all(f"hydra.sweep.dir=/tmp/out/can_lowdim_dit/{name}" in cmd for name, cmd in zip(rows, commands))
    for name, cfg in rows.items():
        assert cfg.dataset == "/data/rm/can/ph/low_dim_v15.hdf5" and cfg.optim.gradient_steps == 200000
        assert cfg.logger.eval_episodes == 50 and cfg.resume is True
        assert cfg.contraction.coef == (0.1 if name.startswith("cdp") else 0.0)  # Table 5: can low-dim 0.1
    gmm = rows["bc_gmm"]  # robomimic's BC-GMM
    assert (gmm.gmm.hidden_dim, gmm.gmm.num_layers, gmm.gmm.num_modes, gmm.replay_buffer.batch_size) == (1024, 2, 5, 100)
    assert (gmm.replay_buffer.obs_steps, gmm.replay_buffer.horizon, gmm.optim.lr, gmm.loss.ema_decay) == (1, 1, 1e-4, 0)
    for name in ("dp_unet", "cdp_unet", "dp_dit"):  # Diffusion Policy's settings
        cfg = rows[name]
        assert (cfg.network.solver, cfg.network.num_steps, cfg.network.schedule, cfg.network.num_extra_steps) == (
            "ddpm", 100, "cosine", 0)
        assert (cfg.replay_buffer.horizon, cfg.replay_buffer.action_steps, cfg.optim.lr, cfg.optim.warmup_steps) == (
            16, 8, 1e-4, 500)
    assert list(rows["dp_unet"].network.unet.down_dims) == [256, 512, 1024] and rows["dp_unet"].network.denoiser == "unet"
    assert (rows["dp_dit"].network.denoiser, rows["dp_dit"].network.dit.d_model) == ("dit", 384)
    for name in ("dbc_dit", "cdp_dit"):  # DBC's sampler with the DiT
        cfg = rows[name]
        assert (cfg.network.solver, cfg.network.num_steps, cfg.network.num_extra_steps, cfg.network.dit.num_layers) == (
            "dpmsolver++_2m", 15, 8, 6)
    # image entries: Diffusion Policy's image UNet
    image = {sota_config(c).algo.name: sota_config(c) for c in sota_commands("run_dbc_cdp_lift_image_dit.sh",
                                                                             "dp_unet,bc_gmm")}
    assert list(image["dp_unet"].network.unet.down_dims) == [512, 1024, 2048] and image["bc_gmm"].obs == "image"
    proc = subprocess.run(["bash", str(ROOT / "sota-check" / "run_dbc_cdp_lift_lowdim_mlp.sh")], capture_output=True,
                          text=True, timeout=60, env={**os.environ, "DRY_RUN": "1", "ALGOS": "dbc,dp_unit"})
    assert proc.returncode == 1 and proc.stdout == "" and "unknown imitation algo dp_unit" in proc.stderr
