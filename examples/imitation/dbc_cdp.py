"""DBC and CDP (DBC with the contraction loss, Abyaneh et al., ICLR 2026) for imitation on Robomimic, on TorchRL,
and the other imitation rows of the paper's Table 2 (Diffusion Policy with a UNet or a DiT, DBC-DiT, BC-GMM).

Reads top to bottom: processes (one, or a torchrun job) -> dataset (scripted demos made on first use, or a
robomimic HDF5 file) -> replay buffer of observation-history / action-chunk windows -> evaluation envs built
from the dataset's env_args -> the row's actor and loss (``algo=NAME``, :func:`make_actor_and_loss`: a
diffusion actor with a residual-MLP, DiT-1d or UNet denoiser and ``DBCLoss`` with the contraction term, or a
Gaussian-mixture actor and TorchRL's ``BCLoss``; one ResNet-18 per camera with ``obs=image``) -> optimiser,
schedule, EMA -> logger and checkpoints -> training loop with periodic evaluation (EMA actor, action chunks
executed with a receding horizon, success rate) -> plot and summary; the run scaffolding (run folder, resume,
logger, history, checkpoint entries, plot, summary) is ``torchrl_cdp.runs``, shared with the offline example.
Config: ``config.yaml`` beside it, the rows in ``algo/`` (each declares what it is), the contraction term's
form in ``contraction/`` (one ``ContractionConfig`` per run; docs/examples.md).

    python examples/imitation/dbc_cdp.py                               # CDP on scripted Lift demos, CPU, no network
    python examples/imitation/dbc_cdp.py algo=dbc                      # plain DBC (gamma 0)
    python examples/imitation/dbc_cdp.py algo=dp_unet                  # Diffusion Policy (UNet); also dp_dit, bc_gmm, ...
    python examples/imitation/dbc_cdp.py dataset=$ROBOMIMIC_DIR/can/ph/low_dim_v15.hdf5 contraction.coef=0.1
    python examples/imitation/dbc_cdp.py dataset=$ROBOMIMIC_DIR/lift/ph/image_v15.hdf5 obs=image network.denoiser=dit
    torchrun --standalone --nproc_per_node 2 examples/imitation/dbc_cdp.py hydra.run.dir=runs/ddp  # data-parallel
    python examples/imitation/dbc_cdp.py hydra.run.dir=runs/a resume=true     # continue a killed run
    bash sota-check/run_dbc_cdp_lift_lowdim_mlp.sh                     # the paper's settings for a task

A run folder (``hydra.run.dir``) holds ``logs/<exp_name>/scalars/*.csv`` (CSV backend),
``checkpoints/ckpt_<step>.pt``, ``training_curves.png``, ``summary.json`` and, under torchrun,
``ranks/rank<r>.json`` (each process's parameter digests and evaluation share).
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import numpy as np
import torch
import torch.distributed as dist
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.lr_scheduler import LambdaLR
from torchrl.objectives import BCLoss
from tqdm.auto import tqdm

from torchrl_cdp import EMA, ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.checkpoint import RunningSums, get_rng_state, load_state_into, set_rng_state, state_of
from torchrl_cdp.data import (
    ActionNormalizer,
    EpisodeWindowTransform,
    ObservationNormStats,
    load_robomimic,
    make_robomimic_replay_buffer,
)
from torchrl_cdp.experts import SCRIPTED_TASKS, ensure_robomimic_dataset, robomimic_datasets_root
from torchrl_cdp.envs.robosuite import (
    ROBOMIMIC_TASKS,
    evaluate_chunked_policy,
    make_robomimic_env,
    offscreen_rendering_problem,
    parse_env_args,
)
from torchrl_cdp.modules.gmm import make_gmm_actor
from torchrl_cdp.nn import ObservationEncoder
from torchrl_cdp import runs
from torchrl_cdp.training import config_value as _get
from torchrl_cdp.training import contraction_coef

# settings a resumed run may change; any other difference from the checkpoint's config is an error
RESUMABLE_KEYS = ("resume", "optim.gradient_steps", "logger.", "compile.", "network.device", "network.num_threads",
                  "env.serial", "replay_buffer.root", "replay_buffer.scratch_dir")
# the panels of training_curves.png: (title, metrics drawn in it)
PANELS = (
    ("success rate", ["eval/success_rate"]),
    ("loss_diffusion (loss_bc: BC-GMM's NLL)", ["train/loss_diffusion", "train/loss_bc"]),
    ("loss_contraction", ["train/loss_contraction"]),
    ("lambda_max (training batch)", ["train/lambda_max"]),
    ("sampler sensitivity |da0/da1| (EMA actor)", ["eval/sampler_sensitivity"]),
    ("episode length", ["eval/episode_length"]),
)
DOWNLOAD_HINT = (
    "Robomimic's datasets: `python -m robomimic.scripts.download_datasets --tasks lift --dataset_types ph "
    "--hdf5_types low_dim` (or the HuggingFace mirror robomimic/robomimic_datasets, v1.5/<task>/ph/low_dim_v15.hdf5), "
    "kept as $ROBOMIMIC_DIR/<task>/ph/low_dim_v15.hdf5; image_v15.hdf5 beside it is made with robomimic's "
    "dataset_states_to_obs.py (examples/imitation/README.md); or dataset=scripted/lift for local scripted demos"
)


# --- processes: one, or a torchrun job (torch.distributed) ----------------------------------------------

@dataclass(frozen=True)
class Processes:
    """Where this process sits in a torchrun job (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")  # where collectives run: nccl needs CUDA tensors

    @property
    def main(self) -> bool:
        return self.rank == 0

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every process (any picklable value)."""
        if self.world_size == 1:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, obj) -> list:
        """``[obj of rank 0, obj of rank 1, ...]`` on every process."""
        if self.world_size == 1:
            return [obj]
        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """Element-wise sum of ``values`` over the processes (on the CPU)."""
        if self.world_size > 1:
            values = values.to(self.device, copy=True)
            dist.all_reduce(values)
        return values.cpu()

    def broadcast_module(self, module: nn.Module) -> None:
        """Copy rank 0's parameters and buffers into ``module`` on every process."""
        if self.world_size > 1:
            with torch.no_grad():
                for tensor in module.state_dict().values():
                    dist.broadcast(tensor, src=0)


def init_processes(device_name) -> tuple[Processes, torch.device]:
    """The process group of a torchrun job (gloo on CPU, nccl on CUDA) and this process's device."""
    world_size, local_rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(device_name or (f"cuda:{local_rank}" if cuda else "cpu"))
    if world_size == 1:
        return Processes(), device
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Processes(dist.get_rank(), dist.get_world_size(), device), device


def process_seed(seed: int, rank: int) -> int:
    """A seed per (run seed, rank): each process draws its own batches, noise and crops."""
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


# --- data -------------------------------------------------------------------------------------------------

def dataset_file(cfg: DictConfig, procs: Processes) -> Path:
    """The robomimic HDF5 file of ``cfg.dataset``; a missing scripted dataset is generated (once, under a lock)."""
    name = str(cfg.dataset)
    if name.startswith("scripted/"):
        task = name.split("/", 1)[1]
        if task not in SCRIPTED_TASKS:
            raise ValueError(f"dataset={name!r}: the scripted demos cover the tasks {sorted(SCRIPTED_TASKS)}, "
                             f"not {task!r} (dataset=scripted/lift or scripted/can)")
        images = cfg.obs == "image"
        if images:
            require_rendering("generating scripted image demos")
        root = robomimic_datasets_root(cfg.replay_buffer.root)
        root.mkdir(parents=True, exist_ok=True)
        # one process generates a missing dataset, the others (a sweep, the ranks of a torchrun job) wait for it
        with open(root / ".torchrl_cdp_robomimic.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            return ensure_robomimic_dataset(task, cfg.replay_buffer.scripted_demos, root=root,
                                            seed=cfg.replay_buffer.scripted_seed, images=images,
                                            progress=cfg.logger.progress_bar and procs.main)
    if name.endswith((".hdf5", ".h5")):
        path = Path(name).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"dataset={name!r}: no such file. {DOWNLOAD_HINT}")
        return path
    raise ValueError(f"dataset={name!r}: expected scripted/<task> ({', '.join(sorted(SCRIPTED_TASKS))}) or the "
                     f"path of a robomimic .hdf5 file. {DOWNLOAD_HINT}")


def require_rendering(why: str) -> None:
    """RuntimeError naming what to install when robosuite cannot render camera images here."""
    problem = offscreen_rendering_problem()
    if problem is not None:
        raise RuntimeError(f"obs=image: {why} needs offscreen rendering, which is unavailable here: {problem}. "
                           "To train on a robomimic image file without evaluating, set logger.eval_episodes=0")


def observation_keys(cfg: DictConfig, env_name: str | None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(low-dim keys, image keys)`` of the task: robomimic's low-dim keys, or its cameras + proprioception."""
    task = next((t for t in ROBOMIMIC_TASKS.values() if t.env_name == env_name), ROBOMIMIC_TASKS["lift"])
    if cfg.obs == "lowdim":
        return task.lowdim_keys, ()
    # robomimic's image configs condition on the cameras and the robot's own state, not the object's pose
    return tuple(k for k in task.lowdim_keys if k != "object"), tuple(f"{c}_image" for c in task.camera_names)


def load_dataset(cfg: DictConfig, path: Path, action_normalizer: ActionNormalizer | None):
    """The demos of ``path`` with the task's observation keys (from ``env.name`` or the file's ``env_args``)."""
    import h5py

    try:
        with h5py.File(path, "r") as file:
            raw_env_args = file["data"].attrs.get("env_args") if "data" in file else None
    except OSError:
        raw_env_args = None  # not HDF5: load_robomimic says so
    if cfg.env.name:  # the task evaluated in decides the observation keys
        env_name = ROBOMIMIC_TASKS[cfg.env.name].env_name
    else:
        env_name = parse_env_args(raw_env_args)[0] if raw_env_args is not None else None
    obs_keys, image_keys = observation_keys(cfg, env_name)
    try:
        dataset = load_robomimic(path, obs_keys=obs_keys, image_keys=image_keys, split=cfg.replay_buffer.split,
                                 data_fraction=cfg.replay_buffer.data_fraction,
                                 action_noise=cfg.replay_buffer.action_noise, seed=cfg.seed,
                                 scratch_dir=cfg.replay_buffer.scratch_dir, action_normalizer=action_normalizer)
    except KeyError as err:
        if any(repr(key) in str(err) for key in image_keys):
            raise ValueError(f"obs=image needs the camera images {list(image_keys)} in {path}, a robomimic image "
                             f"dataset (image_v15.hdf5, see examples/imitation/README.md): {err}") from None
        raise
    return dataset


# --- the rows: actor and loss per algo --------------------------------------------------------------------

def make_actor_and_loss(cfg: DictConfig, contraction: ContractionConfig, action_shape: tuple[int, ...],
                        obs_dim: int, observation_encoder: nn.Module | None = None,
                        device: torch.device | str = "cpu") -> tuple[nn.Module, nn.Module]:
    """``(actor, loss_module)`` of the row ``cfg.algo``, on ``device``.

    Every ``algo.loss: dbc`` row is a :class:`ContractiveDiffusionActor` with the ``network.denoiser``
    backbone (``residual_mlp``, ``dit`` or ``unet``, sized by ``network.*``) trained by ``DBCLoss`` with
    the run's ``contraction`` term; the rows differ in the settings their ``algo/NAME.yaml`` sets. An
    ``algo.loss: bc`` row (``bc_gmm``) is robomimic's Gaussian-mixture policy (``gmm.*``) trained by
    TorchRL's ``BCLoss`` (negative log-likelihood). Both read ``"observation"`` ``[B, obs_steps,
    obs_dim]`` (or ``observation_encoder``'s keys) and write ``"action"`` ``[B, *action_shape]``, with
    ``action_shape = (horizon, action_dim)`` in the normalised units [-1, 1]. The actor is moved to
    ``device`` before the loss takes its parameters, so that the two share them (the EMA follows the actor).
    """
    rb, net = cfg.replay_buffer, cfg.network
    obs_shape = None if observation_encoder is not None else (rb.obs_steps, obs_dim)
    spec = runs.AlgoSpec.from_config(cfg.algo, family="imitation")
    if spec.loss == "bc":
        gmm = cfg.gmm
        actor = make_gmm_actor(action_shape, obs_shape, obs_steps=rb.obs_steps, observation_encoder=observation_encoder,
                               num_modes=gmm.num_modes, hidden_dim=gmm.hidden_dim, num_layers=gmm.num_layers,
                               min_std=gmm.min_std, low_noise_eval=gmm.low_noise_eval, action_low=-1.0,
                               action_high=1.0).to(device)
        return actor, BCLoss(actor)
    if spec.loss != "dbc":
        raise ValueError(f"algo={spec.name}: algo.loss must be 'dbc' (diffusion actor) or 'bc' (Gaussian mixture), "
                         f"got {spec.loss!r}")
    if net.denoiser == "dit":
        denoiser_kwargs = dict(net.dit)
    elif net.denoiser == "unet":
        denoiser_kwargs = {**net.unet, "down_dims": tuple(net.unet.down_dims)}
    else:  # the MLPs
        denoiser_kwargs = {"hidden_dim": net.hidden_dim, "num_layers": net.num_layers}
    actor = ContractiveDiffusionActor(
        action_shape, obs_shape, observation_encoder=observation_encoder, action_low=-1.0, action_high=1.0,
        schedule=net.schedule, prediction=net.prediction, solver=net.solver, num_steps=net.num_steps,
        time_spacing=net.time_spacing, num_extra_steps=net.num_extra_steps, denoiser_type=net.denoiser,
        denoiser_kwargs=denoiser_kwargs).to(device)
    return actor, DBCLoss(actor, contraction=contraction,
                          time_distribution=cfg.loss.get("time_distribution", "uniform"),
                          loss_weighting=cfg.loss.get("loss_weighting", "none"))


def loss_terms(spec: runs.AlgoSpec) -> tuple[str, ...]:
    """The entries of the loss module's output summed into the training loss; the first is the one reported."""
    return ("loss_bc",) if spec.loss == "bc" else ("loss_diffusion", "loss_contraction")


def legacy_algo_name(config: dict) -> str:
    """The row of a run made before ``algo=`` existed: ``cdp`` / ``dbc`` by its gamma, ``_dit`` with a DiT."""
    name = "cdp" if contraction_coef(config) > 0 else "dbc"
    return f"{name}_dit" if _get(config, "network.denoiser") == "dit" else name


def upgrade_legacy_config(saved: dict, current: dict) -> dict:
    """A checkpoint's config from before ``algo=`` existed, with the keys added since at the values that
    reproduce what it ran, so that a resume compares the settings it had: DPM-Solver's log-SNR grid, the
    unused UNet / GMM sizes, and the row: the current one for a diffusion row (that script trained DBCLoss
    only, so every real difference shows in the other keys), else :func:`legacy_algo_name`. Then
    :func:`torchrl_cdp.runs.upgrade_saved_config` (keys added to every example since)."""
    if "algo" not in saved:
        diffusion = _get(current, "algo.actor") == "diffusion"
        algo = dict(current["algo"]) if diffusion else {"name": legacy_algo_name(saved)}
        saved = {**saved, "algo": algo, "network": {**saved.get("network", {})}}
        saved["network"].setdefault("time_spacing", "logsnr")
        saved["network"].setdefault("unet", _get(current, "network.unet"))
        saved.setdefault("gmm", current.get("gmm"))
    if "compile" not in saved:  # before compile.networks existed every run was eager
        saved = {**saved, "compile": {"networks": False}}
    return runs.upgrade_saved_config(saved, current)


def compile_networks(actor: nn.Module, ema_actor: nn.Module) -> None:
    """``compile.networks=true``: the diffusion actor's backbone through ``torch.compile``
    (``ContractiveDiffusionActor.compile_denoiser``): the training actor's (the loss's forward and backward) and the
    EMA copy's, whose sampler runs the evaluation (the copy is made before, and copies are not compiled). The
    observation encoder stays eager; ``bc_gmm`` rows have no backbone to compile and run as they are."""
    for module in (actor, ema_actor):
        if isinstance(module, ContractiveDiffusionActor):
            module.compile_denoiser()


# --- evaluation -------------------------------------------------------------------------------------------

class EnvUnitsPolicy(nn.Module):
    """Robomimic observations in env units -> the actor's inputs -> action chunks in env units.

    ``"observation"`` ``[n, obs_steps, obs_dim]`` is normalised with the dataset's statistics, image keys
    (uint8) pass as they are; the actor samples a chunk in [-1, 1], mapped back by the ActionNormalizer.
    """

    def __init__(self, actor: nn.Module, obs_stats: ObservationNormStats, action_normalizer: ActionNormalizer):
        super().__init__()
        self.actor, self.obs_stats, self.action_normalizer = actor, obs_stats, action_normalizer

    def forward(self, tensordict):
        inputs = tensordict.select(*self.actor.in_keys).to(self.actor.action_low.device)  # bounds: on the actor
        inputs.set("observation", self.obs_stats.normalize(inputs.get("observation")))
        action = self.actor(inputs).get("action")
        return tensordict.set("action", self.action_normalizer.unnormalize(action).to(tensordict.device))


def episode_shares(num_episodes: int, world_size: int) -> list[int]:
    """Evaluation episodes per process: as even as possible, the first ones one more."""
    return [num_episodes // world_size + (rank < num_episodes % world_size) for rank in range(world_size)]


def evaluate(policy, env, cfg, step, procs, num_episodes, diagnostic) -> tuple[dict[str, float], int]:
    """Success rate of the EMA policy over every process's episodes, its sampler's sensitivity, and the
    number of episodes this process ran."""
    rng = get_rng_state()  # evaluation draws must not shift the training stream (exact resume)
    actor = policy.actor
    diffusion = isinstance(actor, ContractiveDiffusionActor)
    if diffusion:
        actor.temperature = cfg.network.sampling_temperature
    try:
        result = evaluate_chunked_policy(env, policy, num_episodes=num_episodes, obs_steps=cfg.replay_buffer.obs_steps,
                                         action_steps=cfg.replay_buffer.action_steps,
                                         seed=cfg.seed + 1_000_003 * procs.rank + step)
        totals = procs.sum(torch.tensor([sum(result["episode_successes"]), result["num_episodes"],
                                         sum(result["episode_returns"]), sum(result["episode_lengths"])],
                                        dtype=torch.float64))
        metrics = {"eval/success_rate": float(totals[0] / totals[1]), "eval/return": float(totals[2] / totals[1]),
                   "eval/episode_length": float(totals[3] / totals[1]), "eval/num_episodes": float(totals[1]),
                   "eval/wall_time_s": result["wall_time_s"]}
        if diagnostic is not None and procs.main:
            # over dataset windows; DDPM's per-step draws the same at every call (the map must be deterministic)
            metrics["eval/sampler_sensitivity"] = runs.median_sampler_sensitivity(
                actor, actor.read_observation(diagnostic), diagnostic.batch_size[0], seed=step, step_noise_seed=step)
    finally:
        if diffusion:
            actor.temperature = 1.0
        set_rng_state(rng)
    return metrics, result["num_episodes"]


# --- config and run-folder helpers ------------------------------------------------------------------------



def _slug(name) -> str:
    """A dataset name or path as one folder-safe word: ``/data/lift/ph/low_dim_v15.hdf5`` -> ``lift-ph-low_dim_v15``."""
    name = str(name)
    if name.endswith((".hdf5", ".h5")):
        path = Path(name)
        name = "-".join([*path.parent.parts[-2:], path.stem])
    return re.sub(r"[^A-Za-z0-9._]+", "-", name).strip("-")


def digest(module: nn.Module) -> str:
    """SHA-256 of a module's parameters and buffers, in name order: equal digests, equal weights."""
    hasher = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        hasher.update(name.encode())
        hasher.update(tensor.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return hasher.hexdigest()


def algo_spec(cfg: DictConfig, contraction: ContractionConfig) -> runs.AlgoSpec:
    """The row of ``algo/<name>.yaml`` (picked by ``algo=<name>``), checked against gamma."""
    spec = runs.resolve_algo(cfg.algo, Path(__file__).parent / "algo", "imitation")
    spec.check_coef(contraction.coef)
    return spec


def check_config(cfg: DictConfig, procs: Processes) -> tuple[runs.AlgoSpec, ContractionConfig]:
    """Settings that cannot work, named before any data is read or network built; the row's spec and the
    contraction term's settings (built here, once)."""
    contraction = ContractionConfig.from_dict(cfg.contraction)
    spec = algo_spec(cfg, contraction)
    rb = cfg.replay_buffer
    if cfg.obs not in ("lowdim", "image"):
        raise ValueError(f"obs must be 'lowdim' or 'image', got {cfg.obs!r}")
    for name in ("obs_steps", "horizon", "action_steps", "batch_size"):
        if not (isinstance(rb[name], int) and rb[name] >= 1):
            raise ValueError(f"replay_buffer.{name} must be an int >= 1, got {rb[name]!r}")
    if rb.action_steps > rb.horizon:
        raise ValueError(f"replay_buffer.action_steps={rb.action_steps} exceeds the predicted chunk "
                         f"replay_buffer.horizon={rb.horizon}: a policy call must cover the steps it executes")
    if rb.batch_size % procs.world_size:
        raise ValueError(f"replay_buffer.batch_size={rb.batch_size} (the global batch) must be divisible by the "
                         f"{procs.world_size} processes of this torchrun job")
    episodes = cfg.logger.eval_episodes
    if episodes and episodes < procs.world_size:
        raise ValueError(f"logger.eval_episodes={episodes} is split over {procs.world_size} processes: give at "
                         "least one per process (or 0 for no evaluation)")
    if cfg.optim.lr_schedule not in ("cosine", "constant"):
        raise ValueError(f"optim.lr_schedule must be 'cosine' or 'constant', got {cfg.optim.lr_schedule!r}")
    if cfg.env.name is not None and cfg.env.name not in ROBOMIMIC_TASKS:
        raise ValueError(f"env.name must be one of {sorted(ROBOMIMIC_TASKS)} or null, got {cfg.env.name!r}")
    if cfg.obs == "image" and episodes:
        require_rendering("evaluating camera-image policies in robosuite")
    return spec, contraction


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig) -> float | None:
    config = OmegaConf.to_container(cfg, resolve=True)
    procs, device = init_processes(cfg.network.device)
    try:
        return train(cfg, config, procs, device)
    finally:
        if procs.world_size > 1:
            dist.destroy_process_group()


def train(cfg: DictConfig, config: dict, procs: Processes, device: torch.device) -> float | None:
    if cfg.network.num_threads:
        torch.set_num_threads(cfg.network.num_threads)
    spec, contraction = check_config(cfg, procs)
    terms = loss_terms(spec)
    rb_cfg = cfg.replay_buffer

    # --- run folder: rank 0's; a resume brings its checkpoint's folder, statistics and history ---
    own_dir = Path(HydraConfig.get().runtime.output_dir)
    run_dir = Path(procs.broadcast(str(own_dir)))
    if own_dir != run_dir and set(os.listdir(own_dir)) <= {".hydra", "dbc_cdp.log"}:
        shutil.rmtree(own_dir, ignore_errors=True)  # a rank whose clock gave another time-stamped folder
    run = runs.open_run_folder(run_dir, cfg.resume, config, resumable_keys=RESUMABLE_KEYS,  # the same on every rank
                          keep_checkpoints=cfg.logger.keep_checkpoints, upgrade_config=upgrade_legacy_config)
    state = run.state
    if state is not None and state["world_size"] != procs.world_size:
        raise ValueError(f"resume={cfg.resume!r}: the checkpoint {run.resume_path} was trained by "
                         f"{state['world_size']} process(es), this job has {procs.world_size}: each process's "
                         "sample stream continues exactly only with the same number of processes")
    runs.seed_everything(cfg.seed)  # the same seed everywhere first: every process builds the same initial networks

    # --- data: robomimic demos -> data_fraction, action noise -> windows of normalised observations / actions ---
    path = dataset_file(cfg, procs)
    dataset = load_dataset(cfg, path, None if state is None else ActionNormalizer.from_state_dict(
        state["action_normalizer"]))
    obs_stats = dataset.obs_stats if state is None else ObservationNormStats.from_state_dict(state["obs_stats"])
    action_normalizer = dataset.action_normalizer
    replay_buffer = make_robomimic_replay_buffer(
        dataset, batch_size=rb_cfg.batch_size // procs.world_size, obs_steps=rb_cfg.obs_steps, horizon=rb_cfg.horizon,
        device=device, observation_normalizer=obs_stats)
    sample_generator = torch.Generator().manual_seed(process_seed(cfg.seed, procs.rank))
    replay_buffer.set_rng(sample_generator)
    diagnostic = None
    if spec.diffusion and cfg.logger.diagnostic_states and cfg.logger.eval_episodes:  # the sampler's sensitivity
        windows = EpisodeWindowTransform(dataset.data, obs_steps=rb_cfg.obs_steps, horizon=rb_cfg.horizon,
                                         obs_keys=("observation", *dataset.image_keys),
                                         observation_normalizer=obs_stats, device=device)
        rows = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(cfg.seed))
        rows = rows[: cfg.logger.diagnostic_states]
        diagnostic = windows(TensorDict({"row": rows}, [len(rows)]))

    # --- evaluation envs: the dataset's env (robosuite, Panda, OSC_POSE), this process's share of episodes ---
    shares = episode_shares(cfg.logger.eval_episodes, procs.world_size)
    eval_env = None
    if shares[procs.rank]:
        source = cfg.env.name or dataset.env_args
        if source is None:
            raise ValueError(f"{path} has no data.attrs['env_args'] to build the evaluation env from: set env.name "
                             f"(one of {sorted(ROBOMIMIC_TASKS)}) or logger.eval_episodes=0")
        eval_env = make_robomimic_env(source, obs_keys=dataset.obs_keys, image_keys=dataset.image_keys,
                                      max_episode_steps=cfg.env.max_episode_steps, seed=cfg.seed + procs.rank,
                                      num_envs=min(cfg.logger.eval_envs, shares[procs.rank]),
                                      parallel=not cfg.env.serial)
        env_dim = eval_env.observation_spec["observation"].shape[-1]
        if env_dim != dataset.obs_dim:
            raise ValueError(f"the dataset's observation ({', '.join(dataset.obs_keys)}) has {dataset.obs_dim} dims, "
                             f"the evaluation env's {env_dim}: set env.name to the dataset's task")

    # --- actor and loss of the row: the chunk [horizon, action_dim] given the observation history ---
    encoder = None
    if dataset.image_keys:
        encoder = ObservationEncoder(dataset.obs_dim, dataset.image_keys, obs_steps=rb_cfg.obs_steps,
                                     image_size=dataset.image_shape[:2], crop_size=cfg.network.crop_size,
                                     width=cfg.network.image_width, image_features=cfg.network.image_features)
    actor, loss_module = make_actor_and_loss(cfg, contraction, (rb_cfg.horizon, dataset.action_dim),
                                             dataset.obs_dim, encoder, device)
    ema = EMA(actor, decay=cfg.loss.ema_decay, update_after_step=cfg.loss.ema_start, update_every=cfg.loss.ema_every)
    ema.module.eval()  # no random crops when acting
    if cfg.compile.networks:
        compile_networks(actor, ema.module)
    policy = EnvUnitsPolicy(ema.module, obs_stats, action_normalizer)

    # --- optimiser: Adam, warm-up then cosine decay to 0 at gradient_steps (closed form in the step) ---
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.optim.lr, fused=True)
    total_steps, warmup = cfg.optim.gradient_steps, cfg.optim.warmup_steps

    def lr_factor(step: int) -> float:
        factor = min(1.0, (step + 1) / warmup) if warmup else 1.0
        if cfg.optim.lr_schedule == "cosine":
            factor *= runs.cosine_decay(step, total_steps)
        return factor

    scheduler = LambdaLR(optimizer, lr_factor)

    # --- logger, history, log sums, restored state ---
    exp_name = state["exp_name"] if state is not None else (
        cfg.logger.exp_name or f"{spec.name}_{_slug(cfg.dataset)}_{cfg.obs}_seed{cfg.seed}")
    step, log_sums = 0, RunningSums()  # this process's loss outputs since the last log row
    if state is not None:
        load_state_into(state, loss=loss_module, ema=ema, optimizer=optimizer, scheduler=scheduler)
        step = state["step"]
        run.resumed(step, main=procs.main)
    logger = runs.make_logger(cfg.logger, run.path, exp_name, config, state) if procs.main else None
    history = runs.MetricHistory(logger, state["history"] if state is not None else None)
    # from here on each process draws its own stream (batches, diffusion times and noise, crops)
    if state is not None:
        mine = state["process_states"][procs.rank]
        sample_generator.set_state(mine["sample_generator"])
        if "log_sums" in mine:  # checkpoints made before they were saved restart the sums
            log_sums.load_state_dict(mine["log_sums"])
        set_rng_state(mine["rng"])  # last, so that nothing above shifts the draws that follow
    else:
        runs.seed_everything(process_seed(cfg.seed, procs.rank))
    # gradients are averaged over the processes in backward (gloo on CPU, nccl on CUDA)
    train_module = loss_module if procs.world_size == 1 else DistributedDataParallel(
        loss_module, device_ids=[device.index] if device.type == "cuda" else None)

    def save_checkpoint() -> None:
        # every process's random streams and log sums travel in rank 0's checkpoint, so each continues exactly
        streams = procs.gather({"rng": get_rng_state(), "sample_generator": sample_generator.get_state(),
                                "log_sums": log_sums.state_dict()})
        if procs.main:
            run.manager.save(step, {
                **state_of(loss=loss_module, ema=ema, optimizer=optimizer, scheduler=scheduler),
                **runs.run_checkpoint_entries(step, config, exp_name, history, logger),
                "world_size": procs.world_size, "process_states": streams,
                "obs_stats": obs_stats.state_dict(), "action_normalizer": action_normalizer.state_dict(),
            })

    # --- training loop ---
    start_step, start_time, session_train_time, postfix = step, time.perf_counter(), 0.0, {}
    local_loss, episodes_run = None, []  # this process's own numbers, for its digest under torchrun
    curves, title = run.path / "training_curves.png", f"{exp_name} ({path.name})"
    progress = tqdm(total=total_steps, initial=step, desc=exp_name, dynamic_ncols=True,
                    disable=not (cfg.logger.progress_bar and procs.main))
    while step < total_steps:
        tic = time.perf_counter()
        loss_td = train_module(replay_buffer.sample())
        sum(loss_td[name] for name in terms).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        scheduler.step()
        step += 1
        if procs.main:  # the EMA lives on rank 0; the others receive it before each evaluation
            ema.update()
        log_sums.add(loss_td.detach(), seconds=time.perf_counter() - tic)
        progress.update(1)

        if runs.due(step, cfg.logger.log_interval, total_steps):
            sums, count = log_sums.sums, log_sums.count
            names = sorted(k for k in sums.keys() if contraction.enabled or k not in runs.CONTRACTION_ONLY)
            local_loss = float(sums[terms[0]]) / count
            means = procs.sum(torch.stack([sums[k] for k in names]).double().cpu()) / (count * procs.world_size)
            history.log(step, {**{f"train/{k}": float(v) for k, v in zip(names, means)},
                               "train/lr": scheduler.get_last_lr()[0], "train/steps_per_s": count / log_sums.seconds})
            postfix["loss"] = f"{float(means[names.index(terms[0])]):.3g}"
            progress.set_postfix(postfix)
            session_train_time += log_sums.seconds
            log_sums.reset()
        if cfg.logger.eval_episodes and runs.due(step, cfg.logger.eval_iter, total_steps):
            procs.broadcast_module(ema.module)
            metrics, episodes = evaluate(policy, eval_env, cfg, step, procs, shares[procs.rank], diagnostic)
            episodes_run.append(episodes)
            history.log(step, metrics)
            postfix["success"] = f"{metrics['eval/success_rate']:.2f}"
            progress.set_postfix(postfix)
            if procs.main:
                runs.plot_history(history.rows, curves, title, PANELS)
        if runs.due(step, cfg.logger.checkpoint_interval, total_steps):
            save_checkpoint()
    progress.close()

    # --- summary: rank 0's, and each process's digest under torchrun ---
    wall_time = time.perf_counter() - start_time
    steps_this_session = step - start_step
    if procs.world_size > 1:
        (run.path / "ranks").mkdir(parents=True, exist_ok=True)
        # the EMA of ranks > 0 is the copy received at the last evaluation (rank 0 alone updates it)
        record = {"rank": procs.rank, "world_size": procs.world_size, "step": step,
                  "params_sha256": digest(actor), "ema_sha256": digest(ema.module),
                  "eval_episodes_share": shares[procs.rank], "eval_episodes_run": episodes_run,
                  # the last logged interval: this process's own batches, and the mean over the processes
                  f"local_{terms[0]}": local_loss, f"mean_{terms[0]}": history.last(f"train/{terms[0]}")}
        (run.path / "ranks" / f"rank{procs.rank}.json").write_text(json.dumps(record, indent=2) + "\n")
    final = history.final_eval()
    if procs.main:
        if not curves.exists():  # resumed at the last step, or no evaluation
            runs.plot_history(history.rows, curves, title, PANELS)
        runs.write_summary(run.path, exp_name, {
            "algo": spec.name, "dataset": str(cfg.dataset), "dataset_file": str(path),
            "env_name": (dataset.env_args or {}).get("env_name"),
            "obs": cfg.obs, "denoiser": cfg.network.denoiser if spec.diffusion else None,
            "contraction_coef": contraction.coef, "contraction": contraction.to_dict(),
            "seed": cfg.seed,
            "world_size": procs.world_size, "num_demos": len(dataset.demos), "num_samples": len(dataset),
            "gradient_steps": step, "steps_this_session": steps_this_session, "wall_time_s": wall_time,
            "train_steps_per_s": steps_this_session / session_train_time if session_train_time else None,
            "final": final,
        })
    if eval_env is not None:
        eval_env.close()
    if logger is not None:
        logger.close()
    return final.get("eval/success_rate")


if __name__ == "__main__":
    main()
