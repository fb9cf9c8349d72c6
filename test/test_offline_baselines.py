"""The baselines of the paper's Table 1 in examples/offline_rl/edp_cdp.py (issue 6): ``algo=bc|iql|dql|edp|idql|cdp``
builds each row's loss and policy; every row trains a few seeded steps on a local PointMaze dataset and is
evaluated in the simulator; BC and IQL (TorchRL's losses on torchrl_cdp.modules.offline_baselines) learn on
generated data; Diffusion-QL differentiates its Q term through the whole sampling chain; a contraction term
on BC is a clear error; an IQL run resumes exactly; sota-check's ALGOS knob gives each row its settings."""
import doctest
import importlib.util
import json
import math
import os
import subprocess
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import BCLoss, IQLLoss, SoftUpdate, ValueEstimators

from torchrl_cdp import EDPLoss, QSelectionActor
from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.checkpoint import load_checkpoint
from torchrl_cdp.modules import make_qvalue_network
from torchrl_cdp.modules import offline_baselines
from torchrl_cdp.modules.idql import IDQLSelectionActor, make_value_network
from torchrl_cdp.modules.offline_baselines import make_bc_actor, make_iql_actor
from torchrl_cdp.objectives.idql import IDQLLoss
from torchrl_cdp.training import check_scalars, read_scalars

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "offline_rl" / "edp_cdp.py"
SOTA = ROOT / "sota-check"
ALGOS = ("bc", "iql", "dql", "edp", "idql", "cdp")
DIFFUSION = ("dql", "edp", "idql", "cdp")  # the rows with a diffusion sampler
TINY = [
    "replay_buffer.pointmaze_steps=2000", "replay_buffer.pointmaze_reference_episodes=2", "replay_buffer.batch_size=32",
    "network.hidden_dim=16", "network.critic_hidden_dim=16", "network.num_candidates=4", "bc.hidden_dim=16",
    "iql.hidden_dim=16", "idql.value_hidden_dim=16", "idql.num_candidates=4", "logger.eval_episodes=2",
    "logger.eval_envs=2", "env.max_episode_steps=30", "logger.diagnostic_states=2", "logger.progress_bar=false",
    "optim.gradient_steps=20", "logger.log_interval=10", "logger.eval_iter=20", "logger.checkpoint_interval=10",
]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


example = _load(SCRIPT, "edp_cdp_example_baselines")
smoke = _load(SOTA / "smoke.py", "sota_smoke_baselines")


def composed(overrides, run_dir=None):
    """The example's config for ``overrides`` (after TINY), with Hydra's runtime set when ``run_dir`` is given."""
    with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
        extra = [f"hydra.run.dir={run_dir}"] if run_dir is not None else []
        cfg = compose("config", overrides=[*TINY, *extra, *overrides], return_hydra_config=run_dir is not None)
    if run_dir is not None:
        with open_dict(cfg):
            cfg.hydra.runtime.output_dir = str(run_dir)
            HydraConfig.instance().set_config(cfg)
            del cfg["hydra"]
    return cfg


def spec_of(cfg):
    """The example's row for a composed config (and the contraction term it is checked against)."""
    return example.algo_spec(cfg, ContractionConfig.from_dict(cfg.contraction))


def run_in_process(overrides, run_dir):
    """``main`` of the script in this process on the composed config (no interpreter start-up)."""
    return example.main.__wrapped__(composed(overrides, run_dir))


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    return tmp_path_factory.mktemp("minari")


@pytest.fixture
def local_data(minari_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    return minari_root


def _spec(n=2):
    return Bounded(-torch.ones(n), torch.ones(n), (n,))


def _transitions(n=256, obs_dim=3, seed=0):
    """Generated transitions: actions a tanh of the observation, rewards a function of both."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    action = torch.tanh(obs[:, :2] - 0.5 * obs[:, 2:])
    return TensorDict({
        "observation": obs, "action": action,
        "next": {"observation": obs + 0.1 * torch.randn(n, obs_dim, generator=g),
                 "reward": (action * obs[:, :2]).sum(-1, keepdim=True),
                 "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])


# --- the switch ----------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_algo_switch_builds_each_rows_loss_and_policy(algo):
    cfg = composed([f"algo={algo}"])
    assert cfg.algo.name == algo
    spec = spec_of(cfg)
    assert (spec.name, spec.family, spec.diffusion, spec.uses_contraction) == (algo, "offline", algo in DIFFUSION,
                                                                              algo == "cdp")
    contraction = ContractionConfig.from_dict(cfg.contraction)
    agent = example.BUILDERS[spec.loss](cfg, contraction, 4, 2, _spec(), torch.device("cpu"))
    assert getattr(agent.loss, "contraction", contraction) == contraction  # the one config, passed down
    expected_loss = {"bc": BCLoss, "iql": IQLLoss, "dql": EDPLoss, "edp": EDPLoss, "idql": IDQLLoss, "cdp": EDPLoss}
    assert type(agent.loss) is expected_loss[algo]
    expected_policy = {"bc": torch.nn.Module, "iql": torch.nn.Module, "dql": QSelectionActor, "edp": QSelectionActor,
                       "idql": IDQLSelectionActor, "cdp": QSelectionActor}
    assert isinstance(agent.policy, expected_policy[algo])
    assert (agent.diffusion_actor is not None) == (algo in DIFFUSION)
    assert (agent.exploration_type is ExplorationType.DETERMINISTIC) == (algo in ("bc", "iql"))
    assert (float(cfg.contraction.coef) > 0) == (algo == "cdp")
    if algo == "dql":  # Diffusion-QL: the Q term on the chain, 5 DDPM steps, epsilon prediction, "vp" schedule
        assert agent.loss.action_approximation is False
        actor = agent.diffusion_actor
        assert (actor.solver, actor.num_steps, actor.prediction) == ("ddpm", 5, "epsilon")
        assert actor.time_spacing == "uniform"
        assert actor.schedule.beta_max == 10.0
    if algo in ("edp", "cdp"):
        assert agent.loss.action_approximation is True and agent.diffusion_actor.solver == "dpmsolver++_2m"
    if algo == "idql":  # the CPU recipe: clean-action prediction, actor lr 3e-3 (sota-check: the paper's epsilon)
        assert agent.diffusion_actor.prediction == "sample" and cfg.optim.actor_lr == 3e-3
        assert agent.loss.expectile == cfg.idql.expectile and agent.policy.weighting == "expectile"
        assert agent.policy.num_candidates == cfg.idql.num_candidates
    if algo == "iql":
        assert (agent.loss.expectile, agent.loss.temperature) == (0.7, 3.0)
    if algo in ("bc", "iql"):  # the policy is the actor itself: it holds the very tensors the loss trains and loads
        trained = {v.data_ptr() for v in agent.loss.actor_network_params.values(True, True)}
        assert {p.data_ptr() for p in agent.policy.parameters()} <= trained
    # the critics of IQL and IDQL keep a constant learning rate, EDP's decay with the actor's
    assert [decays for _, _, decays in agent.optim_groups] == {
        "bc": [True], "iql": [True, False, False], "idql": [True, False, False]}.get(algo, [True, True])


def test_the_algo_file_names_the_run_whatever_gamma_and_bad_rows_are_refused():
    assert spec_of(composed([])).name == "cdp"
    assert spec_of(composed(["algo=edp", "contraction.coef=0.1"])).name == "edp"
    assert spec_of(composed(["algo=dql", "contraction.coef=0.1"])).name == "dql"  # CDP on top of DQL
    # the CDP row without its term trains EDP under the CDP name: said, not renamed
    with pytest.warns(UserWarning, match="algo=cdp with contraction.coef=0 trains edp but records the run as cdp"):
        assert spec_of(composed(["contraction.coef=0"])).name == "cdp"
    with pytest.raises(ValueError, match=r"algo.name must be one of \['bc', 'iql', 'dql', 'edp', 'idql', 'cdp', 'fql'\]"):
        spec_of(composed(["algo.name=td3"]))
    with pytest.raises(ValueError, match=r"algo.loss='td3' has no builder in this script; expected one of \['bc', "
                                         r"'edp', 'fql', 'idql', 'iql'\]"):
        spec_of(composed(["algo.loss=td3"]))
    with pytest.raises(ValueError, match="algo.actor must be one of"):
        spec_of(composed(["algo.actor=transformer"]))


PRESETS = {"default": "frobenius_x0", "none": "frobenius_x0", "step_map": "step_map", "frobenius": "frobenius",
           "eigen": "eigen", "frobenius_x0": "frobenius_x0", "rayleigh_x0": "rayleigh_x0"}


@pytest.mark.parametrize("preset", list(PRESETS))
def test_contraction_presets_are_contraction_configs_with_the_offline_time_fraction(preset):
    cfg = composed([f"contraction={preset}"])
    contraction = ContractionConfig.from_dict(cfg.contraction)  # every key a field, nothing else
    assert contraction.type == PRESETS[preset] and contraction.time_fraction == 0.1  # the authors' offline setting
    assert contraction.coef == (0.0 if preset == "none" else 0.1)  # the form is the preset's, gamma the algo's
    assert (contraction.threshold, contraction.batch_size, contraction.estimator) == (0.1, None, "auto")
    assert ContractionConfig.from_dict(composed([f"contraction={preset}", "algo=edp"]).contraction).coef == 0.0


def test_every_contraction_field_is_an_override_and_bad_values_are_clear_errors(tmp_path):
    cfg = composed(["contraction.estimator=matrix_free", "contraction.num_probes=2", "contraction.coef=1.0",
                    "contraction.batch_size=16", "contraction.type=frobenius_x0"])
    assert ContractionConfig.from_dict(cfg.contraction) == ContractionConfig(
        coef=1.0, type="frobenius_x0", threshold=0.1, num_power_iterations=3, time_fraction=0.1, batch_size=16,
        estimator="matrix_free", num_probes=2)
    with pytest.raises(ValueError, match="unknown contraction type 'spectral'"):
        run_in_process(["contraction.type=spectral"], tmp_path / "run")
    with pytest.raises(ValueError, match=r"time_fraction must be in \(0, 1\], got 0.0"):
        run_in_process(["contraction.time_fraction=0"], tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoints").exists()  # refused before any work


@pytest.mark.parametrize("algo", ["bc", "iql"])
def test_contraction_on_a_policy_without_sampler_is_a_clear_error(algo, tmp_path):
    with pytest.raises(ValueError, match=f"algo={algo} has no diffusion sampler to contract: contraction.coef "
                                         "must be 0, got 0.1"):
        run_in_process([f"algo={algo}", "contraction.coef=0.1"], tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoints").exists()  # refused before any work


# --- every row end to end --------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_every_row_trains_and_is_evaluated_in_the_simulator(algo, tmp_path, local_data):
    run_dir = tmp_path / "run"
    score = run_in_process([f"algo={algo}", "seed=0"], run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == algo and summary["gradient_steps"] == 20
    assert math.isfinite(score) and summary["final"]["eval/normalized_score"] == score
    assert 0.0 <= summary["final"]["eval/success_rate"] <= 1.0
    assert (run_dir / "logs" / f"{algo}_pointmaze-umaze_seed0").is_dir()  # exp_name carries the algo
    config = load_checkpoint(run_dir / "checkpoints" / "ckpt_00000020.pt")["config"]
    required = smoke.run_required_metrics(config)
    scalars = read_scalars(run_dir)
    assert check_scalars(scalars, required + ["eval/normalized_score"], final_step=20) == []
    assert ("eval/sampler_sensitivity" in scalars) == (algo in DIFFUSION)
    assert ("train/lambda_max" in scalars) == (algo == "cdp")


@pytest.mark.slow
def test_an_iql_run_resumes_exactly(tmp_path, local_data):
    straight, split = tmp_path / "straight", tmp_path / "split"
    common = ["algo=iql", "seed=3", "logger.eval_iter=10"]
    run_in_process(common, straight)
    run_in_process(common, split)
    (split / "checkpoints" / "ckpt_00000020.pt").unlink()  # as if killed between steps 10 and 20
    run_in_process([*common, "resume=true"], split)
    a = load_checkpoint(straight / "checkpoints" / "ckpt_00000020.pt")
    b = load_checkpoint(split / "checkpoints" / "ckpt_00000020.pt")
    assert a["loss"].keys() == b["loss"].keys() and any("value_network_params" in k for k in a["loss"])
    for key, value in a["loss"].items():
        assert torch.equal(value, b["loss"][key]), key
    assert a["history"]["train/loss_value"] == b["history"]["train/loss_value"]
    assert json.loads((split / "summary.json").read_text())["steps_this_session"] == 10


# --- BC and IQL learn on generated data --------------------------------------------------------------


def test_bc_loss_decreases_on_generated_data():
    torch.manual_seed(0)
    data = _transitions()
    actor = make_bc_actor(3, 2, _spec(), hidden_dim=64)
    loss_fn = BCLoss(actor, loss_function="l2")
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = loss_fn(data)["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(float(loss))
    assert losses[-1] < 0.1 * losses[0], (losses[0], losses[-1])
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # the policy, not a copy, was trained
        predicted = actor(data.select("observation").clone())["action"]
    assert float((predicted - data["action"]).pow(2).mean()) == pytest.approx(losses[-1], rel=0.2)


def test_iql_losses_decrease_on_generated_data():
    torch.manual_seed(0)
    data = _transitions()
    actor = make_iql_actor(3, 2, _spec(), hidden_dim=64)
    loss_fn = IQLLoss(actor, make_qvalue_network(3, 2, hidden_dim=64, num_layers=2), make_value_network(3, 64),
                      loss_function="l2", expectile=0.7, temperature=3.0)
    loss_fn.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    updater = SoftUpdate(loss_fn, tau=0.05)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)

    def nll():
        with torch.no_grad():
            return -float(actor.get_dist(data.select("observation").clone()).log_prob(data["action"]).mean())

    first_nll, history = nll(), []
    for _ in range(150):
        out = loss_fn(data.clone())
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]).backward()
        optim.step()
        updater.step()
        history.append((float(out["loss_qvalue"]), float(out["loss_value"])))
    assert history[-1][0] < 0.3 * history[0][0], history[::30]  # Q fits its TD target
    assert all(math.isfinite(v) for row in history for v in row)
    assert nll() < first_nll - 1.0, (first_nll, nll())  # the advantage-weighted likelihood of the data rose


def test_offline_baselines_docstrings_and_bad_arguments():
    assert doctest.testmod(offline_baselines, optionflags=doctest.NORMALIZE_WHITESPACE).failed == 0
    with pytest.raises(TypeError, match="spec must be a torchrl.data.Bounded action spec"):
        make_bc_actor(3, 2, None)
    with pytest.raises(ValueError, match=r"spec has shape \(3,\) but action_dim is 2"):
        make_iql_actor(3, 2, _spec(3))
    with pytest.raises(ValueError, match="num_layers must be an int >= 1, got 0"):
        make_bc_actor(3, 2, _spec(), num_layers=0)


# --- Diffusion-QL backpropagates through the sampling chain ----------------------------------------------


def _dql_loss(num_steps, eta=1.0, action_approximation=False):
    cfg = composed(["algo=dql", f"network.num_steps={num_steps}"])
    torch.manual_seed(0)
    agent = example.build_edp(cfg, ContractionConfig.from_dict(cfg.contraction), 3, 2, _spec(), torch.device("cpu"))
    agent.loss.eta = eta
    agent.loss.action_approximation = action_approximation
    return agent.loss


def _actor_grads(loss, data, seed=1):
    torch.manual_seed(seed)
    value, _ = loss.actor_loss(data.clone())
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]  # not the bounds
    return torch.cat([g.flatten() for g in torch.autograd.grad(value, params)])


def test_dql_q_term_gradient_goes_through_the_chain_and_depends_on_its_length():
    data = _transitions(n=16)
    q_grads = {}
    for steps in (3, 5):
        with_q, without_q = _actor_grads(_dql_loss(steps), data), _actor_grads(_dql_loss(steps, eta=0.0), data)
        q_grads[steps] = with_q - without_q  # the same draws: what remains is the Q term's gradient
        assert q_grads[steps].abs().max() > 1e-6
    assert not torch.allclose(q_grads[3], q_grads[5])


@pytest.mark.parametrize("num_steps", [3, 5])
def test_dql_calls_the_denoiser_once_per_sampling_step_with_grad(num_steps):
    data = _transitions(n=8)
    for action_approximation, expected in ((False, 1 + num_steps), (True, 2)):  # DQL's chain, EDP's one step
        loss = _dql_loss(num_steps, action_approximation=action_approximation)
        calls = []
        hook = loss.actor_network.denoiser.register_forward_hook(
            lambda module, args, out: calls.append(torch.is_grad_enabled() and out.requires_grad))
        try:
            value, _ = loss.actor_loss(data.clone())
        finally:
            hook.remove()
        assert calls == [True] * expected  # the diffusion loss's call, then the Q term's
        value.backward()


# --- sota-check: ALGOS gives each row its settings ---------------------------------------------------------


def _dry_run(task, algos):
    env = {**os.environ, "DRY_RUN": "1", "D4RL_DIR": "/data/d4rl", "OUT": "/tmp/out"}
    env.pop("ALGOS", None)
    if algos:
        env["ALGOS"] = algos
    proc = subprocess.run(["bash", str(SOTA / f"run_edp_cdp_{task}.sh")], capture_output=True, text=True,
                          timeout=60, env=env)
    return proc


def _commands(stdout):
    """``{sweep folder: {key: value}}`` of the dry-run commands."""
    out = {}
    for line in stdout.splitlines():
        args = dict(arg.split("=", 1) for arg in line.split() if "=" in arg)
        out[args["hydra.sweep.dir"]] = args
    return out


@pytest.mark.parametrize("task,domain", [("antmaze_medium_play", "antmaze"), ("kitchen_mixed", "kitchen"),
                                         ("hopper_medium", "mujoco")])
def test_sota_check_algos_knob_runs_every_row_with_its_domain_settings(task, domain):
    proc = _dry_run(task, "bc,iql,dql,edp,idql,cdp")
    assert proc.returncode == 0, proc.stderr
    commands = _commands(proc.stdout)
    base = f"/tmp/out/{task}"
    assert list(commands) == [f"{base}/{a}" for a in ("bc", "iql", "dql", "edp", "idql", "cdp")]  # ALGOS's order
    edp, cdp = commands[f"{base}/edp"], commands[f"{base}/cdp"]
    assert float(cdp["contraction.coef"]) > 0 and "contraction.coef" not in edp  # algo/edp.yaml: 0
    assert {k: v for k, v in edp.items() if k not in ("hydra.sweep.dir", "algo")} == {
        k: v for k, v in cdp.items() if k not in ("hydra.sweep.dir", "algo", "contraction.coef")}
    expectile, temperature = {"antmaze": ("0.9", "10.0"), "kitchen": ("0.7", "0.5"), "mujoco": ("0.7", "3.0")}[domain]
    iql = commands[f"{base}/iql"]
    assert (iql["iql.expectile"], iql["iql.temperature"]) == (expectile, temperature)
    assert commands[f"{base}/idql"]["idql.expectile"] == expectile
    dql = commands[f"{base}/dql"]
    assert dql["loss.eta"] == edp["loss.eta"] and "network.solver" not in dql  # DQL keeps its 5 DDPM steps
    assert (dql.get("loss.max_q_backup") == "true") == (domain == "antmaze")
    for folder, args in commands.items():
        assert args["seed"] == "0,1,2" and args["optim.gradient_steps"] == "200000" and args["resume"] == "true"
        assert folder.endswith("/" + args["algo"]) and ("contraction.coef" in args) == (args["algo"] == "cdp")
        # every override names a key of the example's config: compose it (a sweep's first value)
        overrides = [f"{k}={v.split(',')[0]}" for k, v in args.items() if not k.startswith("hydra")]
        with initialize_config_dir(str(SCRIPT.parent), version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        assert cfg.algo.name == args["algo"]


def test_sota_check_default_pair_and_unknown_algo():
    proc = _dry_run("kitchen_mixed", "")  # unset: EDP and CDP
    assert proc.returncode == 0, proc.stderr
    assert list(_commands(proc.stdout)) == ["/tmp/out/kitchen_mixed/edp", "/tmp/out/kitchen_mixed/cdp"]
    assert _commands(proc.stdout)["/tmp/out/kitchen_mixed/cdp"]["contraction.coef"] == "100.0"  # Table 6
    proc = _dry_run("kitchen_mixed", "cdp,td3")
    assert proc.returncode != 0 and proc.stdout == ""
    assert "unknown algo td3 in ALGOS=cdp,td3 (expected a comma list of bc, iql, dql, edp, idql, cdp)" in proc.stderr
