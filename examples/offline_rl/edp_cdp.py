"""Offline RL on TorchRL: CDP (EDP with the contraction loss, Abyaneh et al., ICLR 2026) and the baselines
of the paper's Table 1 (BC, IQL, Diffusion-QL, EDP, IDQL), one switch ``algo=...`` on the same data and
evaluation.

Reads top to bottom: the row (``algo/<name>.yaml`` declares it) and the contraction term (one
``ContractionConfig`` from the ``contraction`` group) -> run folder and resume -> dataset -> evaluation env ->
the algorithm's networks, loss, optimiser groups, target updater and evaluation policy (one ``build_*``
function per loss, picked by ``algo.loss``) -> cosine schedule -> logger and checkpoints -> training loop with
periodic evaluation -> plot and summary; the run scaffolding is ``torchrl_cdp.runs``, shared with the
imitation example. Config: ``config.yaml`` beside it, ``algo/<name>.yaml`` for what each row sets and
``contraction/<preset>.yaml`` for the term's form (docs/examples.md).

    python examples/offline_rl/edp_cdp.py                              # CDP on local PointMaze UMaze, CPU
    python examples/offline_rl/edp_cdp.py algo=edp                     # plain EDP (CDP with contraction.coef=0)
    python examples/offline_rl/edp_cdp.py algo=iql iql.expectile=0.9   # a baseline: bc, iql, dql, edp, idql
    python examples/offline_rl/edp_cdp.py algo=dql contraction.coef=0.1  # CDP on top of Diffusion-QL
    python examples/offline_rl/edp_cdp.py contraction=frobenius_x0       # the authors' loss (contraction/)
    python examples/offline_rl/edp_cdp.py dataset=D4RL/kitchen/complete-v2      # after `minari download ...`
    python examples/offline_rl/edp_cdp.py dataset=/data/hopper_medium_replay-v2.hdf5 env.name=Hopper-v5
    bash sota-check/run_edp_cdp_kitchen_complete.sh                    # the paper's settings for a task
    python examples/offline_rl/edp_cdp.py hydra.run.dir=runs/a resume=true       # continue a killed run
    python examples/offline_rl/edp_cdp.py -m hydra/launcher=joblib algo=bc,iql,dql,edp,idql,cdp seed=0,1,2
    python examples/offline_rl/aggregate.py multirun/edp_cdp/<date>/<time>       # mean +- std tables

A run folder (``hydra.run.dir``) holds ``logs/<exp_name>/scalars/*.csv`` (CSV backend),
``checkpoints/ckpt_<step>.pt``, ``training_curves.png`` and ``summary.json``.
"""
from __future__ import annotations

import fcntl
import re
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import CudaGraphModule
from torch.optim.lr_scheduler import LambdaLR
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import BCLoss, IQLLoss, ValueEstimators, group_optimizers
from tqdm.auto import tqdm

from torchrl_cdp import ContractiveDiffusionActor, EDPLoss, QSelectionActor, make_qvalue_network
from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.checkpoint import RunningSums, get_rng_state, load_state_into, set_rng_state, state_of
from torchrl_cdp.data import (
    ObservationNormStats,
    add_action_noise,
    datasets_root,
    ensure_pointmaze_dataset,
    load_d4rl_transitions,
    load_minari_transitions,
    make_offline_replay_buffer,
    normalize_observations,
    prepare_transitions,
)
from torchrl_cdp.diffusion import make_schedule
from torchrl_cdp.envs import evaluate_policy, make_eval_env, reference_scores
from torchrl_cdp.modules.idql import IDQLSelectionActor, make_value_network
from torchrl_cdp.modules.offline_baselines import make_bc_actor, make_fql_loss, make_fql_policy, make_iql_actor
from torchrl_cdp.objectives import SoftUpdate
from torchrl_cdp.objectives.idql import IDQLLoss
from torchrl_cdp import runs

# settings a resumed run may change; any other difference from the checkpoint's config is an error
RESUMABLE_KEYS = ("resume", "optim.gradient_steps", "logger.", "compile.", "network.device", "network.num_threads",
                  "env.serial", "replay_buffer.root")
# the panels of training_curves.png: (title, metrics drawn in it)
PANELS = (
    ("success rate", ["eval/success_rate"]),
    ("lambda_max (training batch)", ["train/lambda_max"]),
    ("loss_contraction", ["train/loss_contraction"]),
    ("Q and V", ["train/q_mean", "train/state_action_value", "train/target_value", "train/state_value"]),
    ("sampler sensitivity |da0/da1| (EMA actor)", ["eval/sampler_sensitivity"]),
)


def load_transitions(cfg: DictConfig):
    """``(transitions, dataset name, what to build the eval env from)`` for ``cfg.dataset``."""
    name, root = str(cfg.dataset), cfg.replay_buffer.root
    if name.endswith((".hdf5", ".h5")):
        if not cfg.env.name:
            raise ValueError(f"dataset={name!r} is a D4RL HDF5 file, which names no environment: "
                             "set env.name, e.g. env.name=Hopper-v5")
        return load_d4rl_transitions(name), Path(name).name, cfg.env.name
    if name.startswith("pointmaze/"):
        # one process generates a missing dataset, the others of a sweep wait for it
        lock_dir = datasets_root(root)
        lock_dir.mkdir(parents=True, exist_ok=True)
        with open(lock_dir / ".torchrl_cdp_pointmaze.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            name = ensure_pointmaze_dataset(
                name.split("/", 1)[1], cfg.replay_buffer.pointmaze_steps, root,
                num_reference_episodes=cfg.replay_buffer.pointmaze_reference_episodes,
                progress=cfg.logger.progress_bar)
    return load_minari_transitions(name, root=root), name, cfg.env.name or name




def _slug(name) -> str:
    """A dataset id or file path as one folder-safe word: ``D4RL/kitchen/complete-v2`` -> ``kitchen-complete-v2``."""
    name = str(name)
    if name.endswith((".hdf5", ".h5")):
        name = Path(name).stem
    return re.sub(r"[^A-Za-z0-9.]+", "-", name.removeprefix("D4RL/")).strip("-")


def evaluate(agent: "Agent", env, cfg, step, ref, diagnostic_obs) -> dict[str, float]:
    """Roll the algorithm's evaluation policy and, for a diffusion actor, measure its EMA sampler's sensitivity."""
    actor = agent.diffusion_actor
    if actor is not None:
        actor.temperature = cfg.network.sampling_temperature
    try:
        result = evaluate_policy(agent.policy, env, cfg.logger.eval_episodes, seed=cfg.seed + step,
                                 ref_min=None if ref is None else ref[0], ref_max=None if ref is None else ref[1],
                                 exploration_type=agent.exploration_type)
    finally:
        if actor is not None:
            actor.temperature = 1.0
    metrics = {"eval/return": result["return_mean"], "eval/episode_length": result["length_mean"],
               "eval/wall_time_s": result["wall_time_s"]}
    if "normalized_score_mean" in result:
        metrics["eval/normalized_score"] = result["normalized_score_mean"]
        metrics["eval/normalized_score_std"] = result["normalized_score_std"]
    if "success_rate" in result:
        metrics["eval/success_rate"] = result["success_rate"]
    if "tasks_completed_mean" in result:
        metrics["eval/tasks_completed"] = result["tasks_completed_mean"]
    if diagnostic_obs is not None and actor is not None:
        # DDPM (dql, idql) along one draw of its step noises, the same in every call
        with agent.loss.target_actor_network_params.to_module(actor):
            metrics["eval/sampler_sensitivity"] = runs.median_sampler_sensitivity(
                actor, diagnostic_obs, len(diagnostic_obs), seed=step, step_noise_seed=step + 1)
    return metrics


def plot_curves(history: runs.MetricHistory, path: Path, title: str) -> None:
    """The score (normalized score, else return) and :data:`PANELS` over training."""
    score = "eval/normalized_score" if "eval/normalized_score" in history.rows else "eval/return"
    runs.plot_history(history.rows, path, title, [(score.split("/")[1].replace("_", " "), [score]), *PANELS])


class Agent(NamedTuple):
    """What the training loop needs of an algorithm, whichever it is."""

    loss: torch.nn.Module          # a TorchRL LossModule
    loss_keys: tuple[str, ...]     # the entries of its output summed and back-propagated
    optim_groups: list             # (parameters, learning rate, decays with the cosine schedule)
    target_updater: SoftUpdate | None
    policy: torch.nn.Module        # what evaluate_policy rolls
    exploration_type: ExplorationType  # ... under this exploration type
    diffusion_actor: ContractiveDiffusionActor | None = None  # the sampler (its EMA parameters in loss.target_*)


def compile_networks(agent: Agent) -> None:
    """``compile.networks=true``: the diffusion actor's backbone and the loss's Q ensemble through
    ``torch.compile`` (``ContractiveDiffusionActor.compile_denoiser``, ``QValueMLP.compile_ensemble``)."""
    if agent.diffusion_actor is not None:
        agent.diffusion_actor.compile_denoiser()
    q_module = getattr(getattr(agent.loss, "qvalue_network", None), "module", None)
    if callable(getattr(q_module, "compile_ensemble", None)):
        q_module.compile_ensemble()


def make_diffusion_actor(cfg, obs_dim, action_dim, action_spec, device) -> ContractiveDiffusionActor:
    """The diffusion actor of dql, edp, idql and cdp: Diffusion-QL's MLP denoiser and the ``network.*`` sampler."""
    if cfg.network.schedule == "linear":
        schedule = make_schedule("linear", beta_max=float(cfg.network.beta_max))
    elif float(cfg.network.beta_max) != 20.0:
        raise ValueError(f"network.beta_max sets the linear schedule only; got network.schedule="
                         f"{cfg.network.schedule!r} with network.beta_max={cfg.network.beta_max}")
    else:
        schedule = cfg.network.schedule
    return ContractiveDiffusionActor(
        action_dim, obs_dim, spec=action_spec, schedule=schedule, prediction=cfg.network.prediction,
        solver=cfg.network.solver, num_steps=cfg.network.num_steps, time_spacing=cfg.network.time_spacing,
        denoiser_kwargs={"hidden_dim": cfg.network.hidden_dim, "num_layers": cfg.network.num_layers}).to(device)


def build_edp(cfg, contraction: ContractionConfig, obs_dim, action_dim, action_spec, device) -> Agent:
    """edp, cdp and dql: ``EDPLoss`` (one-step or whole-chain Q term), twin Q, EMA actor through ``QSelectionActor``."""
    actor = make_diffusion_actor(cfg, obs_dim, action_dim, action_spec, device)
    qvalue = make_qvalue_network(obs_dim, action_dim, hidden_dim=cfg.network.critic_hidden_dim).to(device)
    loss = EDPLoss(actor, qvalue, eta=cfg.loss.eta, action_approximation=cfg.loss.action_approximation,
                   max_q_backup=cfg.loss.max_q_backup, contraction=contraction,
                   time_distribution=cfg.loss.get("time_distribution", "uniform"),
                   loss_weighting=cfg.loss.get("loss_weighting", "none"),
                   check_values=False)  # the replay buffer checked every value at load (check_transitions)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.loss.gamma)
    policy = QSelectionActor.from_loss(loss, use_target=True, num_candidates=cfg.network.num_candidates,
                                       temperature=cfg.network.weight_temperature,
                                       selection_start=cfg.network.get("selection_start", 0))
    return Agent(loss, ("loss_actor", "loss_qvalue"),
                 [(loss.actor_network_params, cfg.optim.actor_lr, True),
                  (loss.qvalue_network_params, cfg.optim.critic_lr, True)],
                 SoftUpdate(loss, tau=1.0 - cfg.loss.ema_decay), policy, ExplorationType.RANDOM,
                 loss.actor_network)


def build_idql(cfg, contraction: ContractionConfig, obs_dim, action_dim, action_spec, device) -> Agent:
    """idql: ``IDQLLoss`` (IQL critic and V, diffusion BC actor), EMA actor through ``IDQLSelectionActor``."""
    actor = make_diffusion_actor(cfg, obs_dim, action_dim, action_spec, device)
    qvalue = make_qvalue_network(obs_dim, action_dim, hidden_dim=cfg.network.critic_hidden_dim).to(device)
    value = make_value_network(obs_dim, hidden_dim=cfg.idql.value_hidden_dim,
                               num_layers=cfg.idql.value_num_layers).to(device)
    loss = IDQLLoss(actor, qvalue, value, expectile=cfg.idql.expectile, contraction=contraction,
                    time_distribution=cfg.loss.get("time_distribution", "uniform"),
                    loss_weighting=cfg.loss.get("loss_weighting", "none"),
                    check_values=False)  # as above
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.loss.gamma)
    policy = IDQLSelectionActor.from_loss(loss, use_target=True, num_candidates=cfg.idql.num_candidates,
                                          weighting=cfg.idql.weighting, temperature=cfg.idql.temperature)
    # IQL's schedules: the actor's learning rate decays, the critic's and the value's stay constant
    return Agent(loss, ("loss_actor", "loss_qvalue", "loss_value"),
                 [(loss.actor_network_params, cfg.optim.actor_lr, True),
                  (loss.qvalue_network_params, cfg.optim.critic_lr, False),
                  (loss.value_network_params, cfg.optim.critic_lr, False)],
                 SoftUpdate(loss, tau=1.0 - cfg.loss.ema_decay), policy, ExplorationType.RANDOM,
                 loss.actor_network)


def build_iql(cfg, contraction: ContractionConfig, obs_dim, action_dim, action_spec, device) -> Agent:
    """iql: TorchRL's ``IQLLoss`` on a Tanh-Gaussian actor, twin Q and V, evaluated at the actor's deterministic
    sample. The loss shares the actor's parameters (TorchRL's functional copy holds none), so the policy is the
    actor itself, as in TorchRL's IQL example."""
    width, depth = cfg.iql.hidden_dim, cfg.iql.num_layers
    actor = make_iql_actor(obs_dim, action_dim, action_spec, hidden_dim=width, num_layers=depth).to(device)
    qvalue = make_qvalue_network(obs_dim, action_dim, hidden_dim=width, num_layers=depth).to(device)
    value = make_value_network(obs_dim, hidden_dim=width, num_layers=depth).to(device)
    loss = IQLLoss(actor, qvalue, value, loss_function=cfg.iql.loss_function, temperature=cfg.iql.temperature,
                   expectile=cfg.iql.expectile)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.loss.gamma)
    return Agent(loss, ("loss_actor", "loss_qvalue", "loss_value"),
                 [(loss.actor_network_params, cfg.optim.actor_lr, True),
                  (loss.qvalue_network_params, cfg.optim.critic_lr, False),
                  (loss.value_network_params, cfg.optim.critic_lr, False)],
                 SoftUpdate(loss, tau=1.0 - cfg.loss.ema_decay), actor, ExplorationType.DETERMINISTIC)


def build_bc(cfg, contraction: ContractionConfig, obs_dim, action_dim, action_spec, device) -> Agent:
    """bc: TorchRL's ``BCLoss`` (MSE) on a deterministic tanh MLP, evaluated as it is (it shares the loss's
    parameters, as the IQL actor does)."""
    actor = make_bc_actor(obs_dim, action_dim, action_spec, hidden_dim=cfg.bc.hidden_dim,
                          num_layers=cfg.bc.num_layers).to(device)
    loss = BCLoss(actor, loss_function="l2")
    return Agent(loss, ("loss_bc",), [(loss.actor_network_params, cfg.optim.actor_lr, True)], None, actor,
                 ExplorationType.DETERMINISTIC)


# algo.loss -> the builder of that loss's networks, optimiser groups and evaluation policy, called as
# builder(cfg, contraction, obs_dim, action_dim, action_spec, device) -> Agent (contraction: the one
# ContractionConfig of the run; its coef is 0 for a row without a sampler, algo_spec sees to it). A new row is an
# algo/<name>.yaml naming its loss here (and a builder when the loss is new)
def build_fql(cfg, contraction: ContractionConfig, obs_dim, action_dim, action_spec, device) -> Agent:
    """fql (beyond the paper's table): TorchRL 0.15's ``FQLLoss`` (flow BC policy, one-step policy distilled
    from it under a Q term, twin Q); evaluated with the one-step policy. Needs torchrl >= 0.15."""
    f = cfg.fql
    loss = make_fql_loss(obs_dim, action_dim, action_spec, hidden_dim=f.hidden_dim, num_layers=f.num_layers,
                         critic_hidden_dim=f.critic_hidden_dim, critic_num_layers=f.critic_num_layers,
                         num_flow_steps=f.flow_steps, alpha=f.alpha, num_qvalue_nets=f.num_qvalue_nets,
                         q_aggregation=f.q_aggregation, normalize_q_loss=f.normalize_q_loss,
                         gamma=cfg.loss.gamma).to(device)
    return Agent(loss, ("loss_flow", "loss_actor", "loss_qvalue"),
                 [(loss.flow_policy_params, cfg.optim.actor_lr, False),
                  (loss.actor_network_params, cfg.optim.actor_lr, False),
                  (loss.qvalue_network_params, cfg.optim.critic_lr, False)],
                 SoftUpdate(loss, tau=1.0 - cfg.loss.ema_decay), make_fql_policy(loss), ExplorationType.DETERMINISTIC)


BUILDERS = {"bc": build_bc, "iql": build_iql, "edp": build_edp, "idql": build_idql, "fql": build_fql}


def algo_spec(cfg: DictConfig, contraction: ContractionConfig) -> runs.AlgoSpec:
    """The algorithm of ``algo/<name>.yaml`` (picked by ``algo=<name>``), checked against gamma before any work."""
    spec = runs.resolve_algo(cfg.algo, Path(__file__).parent / "algo", "offline")
    if spec.loss not in BUILDERS:
        raise ValueError(f"algo={spec.name}: algo.loss={spec.loss!r} has no builder in this script; expected one "
                         f"of {sorted(BUILDERS)}")
    spec.check_coef(contraction.coef)
    return spec


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig) -> float | None:
    config = OmegaConf.to_container(cfg, resolve=True)
    device = torch.device(cfg.network.device or ("cuda:0" if torch.cuda.is_available() else "cpu"))
    if cfg.network.num_threads:
        torch.set_num_threads(cfg.network.num_threads)
    contraction = ContractionConfig.from_dict(cfg.contraction)  # the term's settings, for every loss
    spec = algo_spec(cfg, contraction)

    # --- run folder: a resumed checkpoint brings its folder, observation statistics and history ---
    run = runs.open_run_folder(HydraConfig.get().runtime.output_dir, cfg.resume, config, resumable_keys=RESUMABLE_KEYS,
                          keep_checkpoints=cfg.logger.keep_checkpoints, upgrade_config=runs.upgrade_saved_config)
    state = run.state
    runs.seed_everything(cfg.seed)

    # --- data: transitions -> data_fraction, reward scaling -> action noise -> normalised observations ---
    transitions, dataset_name, eval_source = load_transitions(cfg)
    transitions = prepare_transitions(
        transitions, dataset_name=dataset_name, data_fraction=cfg.replay_buffer.data_fraction,
        reward_scaling=cfg.replay_buffer.reward_scaling, seed=cfg.seed)
    if state is not None:
        obs_stats = ObservationNormStats.from_state_dict(state["obs_stats"])
    else:
        obs_stats = ObservationNormStats.from_transitions(transitions)
    # the evaluation env normalises with the same statistics; a dataset that does not match it fails here
    eval_env = make_eval_env(eval_source, obs_stats=obs_stats, num_envs=cfg.logger.eval_envs,
                             max_episode_steps=cfg.env.max_episode_steps, seed=cfg.seed, device=device,
                             root=cfg.replay_buffer.root, serial=cfg.env.serial)
    action_spec = eval_env.action_spec_unbatched
    obs_dim, action_dim = transitions["observation"].shape[-1], transitions["action"].shape[-1]
    if tuple(action_spec.shape) != (action_dim,):
        raise ValueError(f"dataset {cfg.dataset!r} has {action_dim}-dim actions but the eval env {eval_source!r} "
                         f"takes actions of shape {tuple(action_spec.shape)}: set env.name to the dataset's env")
    transitions = add_action_noise(transitions, cfg.replay_buffer.action_noise, seed=cfg.seed,
                                   low=action_spec.space.low, high=action_spec.space.high)
    transitions = normalize_observations(transitions, obs_stats)
    replay_buffer = make_offline_replay_buffer(transitions, batch_size=cfg.replay_buffer.batch_size, device=device)
    sample_generator = torch.Generator().manual_seed(cfg.seed)
    replay_buffer.set_rng(sample_generator)
    ref = reference_scores(dataset_name, cfg.replay_buffer.root)
    if ref is None and cfg.env.name:
        ref = reference_scores(cfg.env.name)
    diagnostic_obs = None
    if cfg.logger.diagnostic_states and spec.diffusion:
        pick = torch.randperm(len(transitions), generator=torch.Generator().manual_seed(cfg.seed))
        diagnostic_obs = transitions["observation"][pick[: cfg.logger.diagnostic_states]].to(device)

    # --- the algorithm: networks, loss, optimiser groups, target updater, evaluation policy ---
    agent = BUILDERS[spec.loss](cfg, contraction, obs_dim, action_dim, action_spec, device)
    loss_module = agent.loss
    if cfg.compile.networks:
        compile_networks(agent)

    # --- optimiser: Adam per network; the actor's lr (and EDP's critic's) decays with a cosine to 0 at the end ---
    # fused Adam (one kernel for all parameters; CPU and CUDA): part of the EDP iteration speed-up
    # measured by benchmarks/bench_edp.py
    optimizer = group_optimizers(*[torch.optim.Adam(params.parameters(), lr=lr, fused=True)
                                   for params, lr, _ in agent.optim_groups])
    total_steps = cfg.optim.gradient_steps
    def cosine(step):
        return runs.cosine_decay(step, total_steps)

    scheduler = LambdaLR(optimizer, [cosine if decays else (lambda step: 1.0) for _, _, decays in agent.optim_groups])

    # --- logger, history, log sums, restored state ---
    exp_name = state["exp_name"] if state is not None else (
        cfg.logger.exp_name or f"{spec.name}_{_slug(cfg.dataset)}_seed{cfg.seed}")
    step, log_sums = 0, RunningSums()  # the loss outputs since the last log row, part of the checkpoint
    run.manager.register_state("log_sums", log_sums)
    if state is not None:
        load_state_into(state, loss=loss_module, optimizer=optimizer, scheduler=scheduler,
                        sample_generator=sample_generator)
        step = state["step"]
        run.manager.restore_registered(state, strict=False)  # older checkpoints have none: the sums restart
        run.resumed(step)
    logger = runs.make_logger(cfg.logger, run.path, exp_name, config, state)
    history = runs.MetricHistory(logger, state["history"] if state is not None else None)
    if state is not None:
        set_rng_state(state["rng"])  # last, so that nothing above shifts the draws that follow

    def save_checkpoint() -> None:
        run.manager.save(step, {
            **state_of(loss=loss_module, optimizer=optimizer, scheduler=scheduler, sample_generator=sample_generator),
            **runs.run_checkpoint_entries(step, config, exp_name, history, logger),
            "rng": get_rng_state(), "obs_stats": obs_stats.state_dict(),
        })

    # --- one gradient step on every network (targets and schedule are stepped outside) ---
    def update(batch):
        loss_td = loss_module(batch)
        sum(loss_td[key] for key in agent.loss_keys).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return loss_td.detach()

    if cfg.compile.compile:
        if contraction.enabled:  # the contraction loss differentiates a Jacobian
            raise ValueError("compile.compile=true needs contraction.coef=0: the contraction term needs double "
                             "backward, which torch.compile (aot_autograd) does not support (torch "
                             f"{torch.__version__}); got contraction.coef={contraction.coef}")
        mode = cfg.compile.compile_mode or ("default" if cfg.compile.cudagraphs else "reduce-overhead")
        update = torch.compile(update, mode=mode)
    if cfg.compile.cudagraphs:
        if device.type != "cuda":
            raise ValueError(f"compile.cudagraphs needs a CUDA device, got network.device={device}")
        warnings.warn("CudaGraphModule is experimental and may lead to silently wrong results", UserWarning)
        update = CudaGraphModule(update, in_keys=[], out_keys=[], warmup=5)

    def update_targets() -> None:
        if agent.target_updater is not None and step % cfg.loss.ema_every == 0:
            agent.target_updater.step()
        if spec.diffusion and step < cfg.loss.ema_start:  # the EMA actor starts from the actor, as in Diffusion-QL
            with torch.no_grad():
                loss_module.target_actor_network_params.update_(loss_module.actor_network_params.detach())

    # --- training loop ---
    start_step, start_time, postfix = step, time.perf_counter(), {}
    curves, title = run.path / "training_curves.png", f"{exp_name} ({dataset_name})"
    progress = tqdm(total=total_steps, initial=step, desc=exp_name, disable=not cfg.logger.progress_bar,
                    dynamic_ncols=True)
    while step < total_steps:
        tic = time.perf_counter()
        batch = replay_buffer.sample().to(device)
        if cfg.compile.compile or cfg.compile.cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        loss_td = update(batch)
        step += 1
        update_targets()
        scheduler.step()
        # scalars (FQLLoss also returns per-sample values: their mean); a copy, as CUDA graphs reuse the outputs
        log_sums.add({k: v.detach().float().mean() for k, v in loss_td.items(True, True)},
                     seconds=time.perf_counter() - tic)
        progress.update(1)

        if runs.due(step, cfg.logger.log_interval, total_steps):
            means = {k: float(v / log_sums.count) for k, v in log_sums.sums.items()
                     if contraction.enabled or k not in runs.CONTRACTION_ONLY}
            history.log(step, {**{f"train/{k}": v for k, v in means.items()}, "train/lr": scheduler.get_last_lr()[0],
                               "train/steps_per_s": log_sums.count / log_sums.seconds})
            postfix["loss"] = f"{sum(means[key] for key in agent.loss_keys):.3g}"
            progress.set_postfix(postfix)
            log_sums.reset()
        if runs.due(step, cfg.logger.eval_iter, total_steps):
            if hasattr(agent.policy, "training_step"):  # Q-selection only once the critic has trained (selection_start)
                agent.policy.training_step = step
            metrics = evaluate(agent, eval_env, cfg, step, ref, diagnostic_obs)
            history.log(step, metrics)
            postfix["score"] = f"{metrics.get('eval/normalized_score', metrics['eval/return']):.1f}"
            progress.set_postfix(postfix)
            plot_curves(history, curves, title)
        if runs.due(step, cfg.logger.checkpoint_interval, total_steps):
            save_checkpoint()
    progress.close()

    # --- summary ---
    wall_time = time.perf_counter() - start_time
    if not curves.exists():  # resumed at the last step: nothing was plotted
        plot_curves(history, curves, title)
    final = history.final_eval()
    runs.write_summary(run.path, exp_name, {
        "algo": spec.name, "dataset": str(cfg.dataset), "dataset_id": dataset_name,
        "contraction_coef": contraction.coef, "contraction": contraction.to_dict(),
        "seed": cfg.seed, "gradient_steps": step, "steps_this_session": step - start_step, "wall_time_s": wall_time,
        "final": final})
    eval_env.close()
    if logger is not None:
        logger.close()
    return final.get("eval/normalized_score")


if __name__ == "__main__":
    main()
