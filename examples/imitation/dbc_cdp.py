"""DBC and CDP (DBC with the contraction loss, Abyaneh et al., ICLR 2026) for imitation on Robomimic, on TorchRL,
and the other imitation rows of the paper's Table 2 (Diffusion Policy with a UNet or a DiT, DBC-DiT, BC-GMM).

Reads top to bottom: processes (one, or a torchrun job) -> dataset (scripted demos made on first use, or a
robomimic HDF5 file) -> replay buffer of observation-history / action-chunk windows -> evaluation envs built
from the dataset's env_args -> the row's actor and loss (``algo=NAME``, :func:`make_actor_and_loss`: a
diffusion actor with a residual-MLP, DiT-1d or UNet denoiser and ``DBCLoss`` with the contraction term, or a
Gaussian-mixture actor and TorchRL's ``BCLoss``; one ResNet-18 per camera with ``obs=image``) -> optimiser,
schedule, EMA -> logger and checkpoints -> training loop with periodic evaluation (EMA actor, action chunks
executed with a receding horizon, success rate) -> plot and summary. Config: ``config.yaml`` beside it, the
rows in ``algo/``.

    python examples/imitation/dbc_cdp.py                               # CDP on scripted Lift demos, CPU, no network
    python examples/imitation/dbc_cdp.py algo=dbc                      # plain DBC (gamma 0)
    python examples/imitation/dbc_cdp.py algo=dp_unet                  # Diffusion Policy (UNet); also dp_dit, bc_gmm, ...
    python examples/imitation/dbc_cdp.py dataset=$ROBOMIMIC_DIR/can/ph/low_dim_v15.hdf5 loss.contraction_coef=0.1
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
import math
import os
import random
import re
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import hydra
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn.parallel import DistributedDataParallel  # noqa: E402
from torch.optim.lr_scheduler import LambdaLR  # noqa: E402
from torchrl.objectives import BCLoss  # noqa: E402
from torchrl.record.loggers import get_logger  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_cdp import EMA, ContractiveDiffusionActor, DBCLoss  # noqa: E402
from torchrl_cdp.checkpoint import (  # noqa: E402
    CheckpointManager,
    get_rng_state,
    load_checkpoint,
    load_state_into,
    set_rng_state,
    state_of,
)
from torchrl_cdp.contraction import sampler_sensitivity  # noqa: E402
from torchrl_cdp.data import (  # noqa: E402
    ActionNormalizer,
    EpisodeWindowTransform,
    ObservationNormStats,
    load_robomimic,
    make_robomimic_replay_buffer,
)
from torchrl_cdp.experts import SCRIPTED_TASKS, ensure_robomimic_dataset, robomimic_datasets_root  # noqa: E402
from torchrl_cdp.modules.gmm import make_gmm_actor  # noqa: E402
from torchrl_cdp.envs.robosuite import (  # noqa: E402
    ROBOMIMIC_TASKS,
    evaluate_chunked_policy,
    make_robomimic_env,
    offscreen_rendering_problem,
    parse_env_args,
)
from torchrl_cdp.nn import ObservationEncoder  # noqa: E402
from torchrl_cdp.training import config_differences, truncate_scalars  # noqa: E402
from torchrl_cdp.training import config_value as _get  # noqa: E402

# settings a resumed run may change; any other difference from the checkpoint's config is an error
RESUMABLE_KEYS = ("resume", "optim.gradient_steps", "logger.", "network.device", "network.num_threads",
                  "env.serial", "replay_buffer.root", "replay_buffer.scratch_dir")
# the rows selected with algo=NAME (algo/NAME.yaml); the paper's Table 2 column of each: README.md beside this file
DIFFUSION_ALGOS = ("cdp", "dbc", "dbc_dit", "cdp_dit", "dp_dit", "dp_unet", "cdp_unet")  # DBCLoss
LIKELIHOOD_ALGOS = ("bc_gmm",)  # BCLoss on a Gaussian mixture: no sampler, nothing to contract
ALGOS = DIFFUSION_ALGOS + LIKELIHOOD_ALGOS
BASELINE_OF = {"cdp": "dbc", "cdp_dit": "dbc_dit", "cdp_unet": "dp_unet"}  # each CDP row is its baseline + gamma
# metrics without meaning when contraction_coef is 0 (the loss returns NaN for them)
CONTRACTION_ONLY = ("lambda_max", "contraction_violation")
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

def make_actor_and_loss(cfg: DictConfig, action_shape: tuple[int, ...], obs_dim: int,
                        observation_encoder: nn.Module | None = None,
                        device: torch.device | str = "cpu") -> tuple[nn.Module, nn.Module]:
    """``(actor, loss_module)`` of the row ``cfg.algo.name``, on ``device``.

    Every diffusion row (:data:`DIFFUSION_ALGOS`) is a :class:`ContractiveDiffusionActor` with the
    ``network.denoiser`` backbone (``residual_mlp``, ``dit`` or ``unet``, sized by ``network.*``) trained
    by ``DBCLoss`` (gamma = ``loss.contraction_coef``); the rows differ in the settings their
    ``algo/NAME.yaml`` sets. ``bc_gmm`` is robomimic's Gaussian-mixture policy (``gmm.*``) trained by
    TorchRL's ``BCLoss`` (negative log-likelihood). Both read ``"observation"`` ``[B, obs_steps,
    obs_dim]`` (or ``observation_encoder``'s keys) and write ``"action"`` ``[B, *action_shape]``, with
    ``action_shape = (horizon, action_dim)`` in the normalised units [-1, 1]. The actor is moved to
    ``device`` before the loss takes its parameters, so that the two share them (the EMA follows the actor).
    """
    rb, net = cfg.replay_buffer, cfg.network
    obs_shape = None if observation_encoder is not None else (rb.obs_steps, obs_dim)
    if cfg.algo.name == "bc_gmm":
        gmm = cfg.gmm
        actor = make_gmm_actor(action_shape, obs_shape, obs_steps=rb.obs_steps, observation_encoder=observation_encoder,
                               num_modes=gmm.num_modes, hidden_dim=gmm.hidden_dim, num_layers=gmm.num_layers,
                               min_std=gmm.min_std, low_noise_eval=gmm.low_noise_eval, action_low=-1.0,
                               action_high=1.0).to(device)
        return actor, BCLoss(actor)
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
    loss_module = DBCLoss(
        actor, contraction_coef=cfg.loss.contraction_coef, contraction_type=cfg.loss.contraction_type,
        contraction_threshold=cfg.loss.contraction_threshold,
        contraction_time_fraction=cfg.loss.contraction_time_fraction,
        num_power_iterations=cfg.loss.num_power_iterations, contraction_estimator=cfg.loss.contraction_estimator,
        contraction_batch_size=cfg.loss.contraction_batch_size)
    return actor, loss_module


def loss_terms(cfg: DictConfig) -> tuple[str, ...]:
    """The entries of the loss module's output summed into the training loss; the first is the one reported."""
    return ("loss_bc",) if cfg.algo.name in LIKELIHOOD_ALGOS else ("loss_diffusion", "loss_contraction")


def legacy_algo_name(config: dict) -> str:
    """The row of a run made before ``algo=`` existed: ``cdp`` / ``dbc`` by its gamma, ``_dit`` with a DiT."""
    name = "cdp" if float(_get(config, "loss.contraction_coef") or 0) > 0 else "dbc"
    return f"{name}_dit" if _get(config, "network.denoiser") == "dit" else name


def upgrade_legacy_config(saved: dict, current: dict) -> dict:
    """A checkpoint's config from before ``algo=`` existed, with the keys added since at the values that
    reproduce what it ran, so that a resume compares the settings it had: DPM-Solver's log-SNR grid, the
    unused UNet / GMM sizes, and the row's name: the current one for a diffusion row (that script trained
    DBCLoss only, so every real difference shows in the other keys), else :func:`legacy_algo_name`.
    Configs that have ``algo`` come back as they are."""
    if "algo" in saved:
        return saved
    name = _get(current, "algo.name")
    name = name if name in DIFFUSION_ALGOS else legacy_algo_name(saved)
    saved = {**saved, "algo": {"name": name}, "network": {**saved.get("network", {})}}
    saved["network"].setdefault("time_spacing", "logsnr")
    saved["network"].setdefault("unet", _get(current, "network.unet"))
    saved.setdefault("gmm", current.get("gmm"))
    return saved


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
            # median over dataset windows x 4 noises of the largest singular value of d a0 / d a1 through the solver
            num_noises = 4
            generator = torch.Generator(device=actor.action_low.device).manual_seed(step)
            noise = torch.randn(diagnostic.batch_size[0] * num_noises, actor.action_numel, generator=generator,
                                device=actor.action_low.device)
            obs = actor.read_observation(diagnostic)

            def sample(z):  # the same noise at every call: DDPM's per-step draws too (the map must be deterministic)
                steps_noise = torch.Generator(device=z.device).manual_seed(step)
                return actor.sample(obs, noise=z, num_samples=num_noises, generator=steps_noise).reshape(z.shape)

            sensitivity = sampler_sensitivity(sample, noise)
            metrics["eval/sampler_sensitivity"] = float(sensitivity.median())
    finally:
        if diffusion:
            actor.temperature = 1.0
        set_rng_state(rng)
    return metrics, result["num_episodes"]


def plot_history(history: dict, path: Path, title: str) -> None:
    """Success rate, losses and contraction metrics over training, one panel each."""
    panels = [
        ("success rate", ["eval/success_rate"]),
        ("loss_diffusion (loss_bc: BC-GMM's NLL)", ["train/loss_diffusion", "train/loss_bc"]),
        ("loss_contraction", ["train/loss_contraction"]),
        ("lambda_max (training batch)", ["train/lambda_max"]),
        ("sampler sensitivity |da0/da1| (EMA actor)", ["eval/sampler_sensitivity"]),
        ("episode length", ["eval/episode_length"]),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    for ax, (label, names) in zip(axes.flat, panels):
        drawn = False
        for name in names:
            rows = history.get(name)
            if rows:
                steps, values = zip(*rows)
                ax.plot(steps, values, marker="o" if name.startswith("eval/") else None, ms=3)
                drawn = True
        if not drawn:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, color="gray")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("gradient step")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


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


def check_config(cfg: DictConfig, procs: Processes) -> None:
    """Settings that cannot work, named before any data is read or network built."""
    algo = _get(cfg, "algo.name")
    if algo not in ALGOS:
        raise ValueError(f"algo.name must be one of {list(ALGOS)} (algo=NAME picks examples/imitation/algo/NAME.yaml), "
                         f"got {algo!r}")
    if algo in LIKELIHOOD_ALGOS and cfg.loss.contraction_coef != 0:
        raise ValueError(f"algo={algo} has no diffusion sampler to contract: loss.contraction_coef must be 0, got "
                         f"{cfg.loss.contraction_coef} (the contraction term belongs to the diffusion rows "
                         f"{list(DIFFUSION_ALGOS)})")
    if algo in BASELINE_OF and cfg.loss.contraction_coef == 0:
        warnings.warn(f"algo={algo} with loss.contraction_coef=0 trains {BASELINE_OF[algo]} but records the run as "
                      f"{algo}: select algo={BASELINE_OF[algo]} (e.g. a sweep algo={BASELINE_OF[algo]},{algo}) so that "
                      "tables label it as the baseline", stacklevel=2)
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
    check_config(cfg, procs)
    algo, coef = cfg.algo.name, float(cfg.loss.contraction_coef)
    diffusion = algo in DIFFUSION_ALGOS
    terms = loss_terms(cfg)
    rb_cfg = cfg.replay_buffer

    # --- run folder: rank 0's; a resume brings its checkpoint's folder, statistics and history ---
    own_dir = Path(HydraConfig.get().runtime.output_dir)
    run_dir = Path(procs.broadcast(str(own_dir)))
    if own_dir != run_dir and set(os.listdir(own_dir)) <= {".hydra", "dbc_cdp.log"}:
        shutil.rmtree(own_dir, ignore_errors=True)  # a rank whose clock gave another time-stamped folder
    resume_path = CheckpointManager(run_dir / "checkpoints").resolve_resume(cfg.resume)  # the same on every rank
    state = None
    if resume_path is not None:
        state = load_checkpoint(resume_path)
        state["config"] = upgrade_legacy_config(state["config"], config)
        run_dir = resume_path.parent.parent
        changed = [key for key in config_differences(state["config"], config)
                   if not any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUMABLE_KEYS)]
        if changed:
            values = ", ".join(f"{k}: {_get(state['config'], k)!r} -> {_get(config, k)!r}" for k in changed)
            raise ValueError(f"resume={cfg.resume!r}: the checkpoint {resume_path} was trained with other settings "
                             f"({values}); resume with the same settings or start a new run")
        if state["world_size"] != procs.world_size:
            raise ValueError(f"resume={cfg.resume!r}: the checkpoint {resume_path} was trained by "
                             f"{state['world_size']} process(es), this job has {procs.world_size}: each process's "
                             "sample stream continues exactly only with the same number of processes")
    manager = CheckpointManager(run_dir / "checkpoints", keep_last=cfg.logger.keep_checkpoints)

    # the same seed everywhere first: every process builds the same initial networks
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)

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
    if diffusion and cfg.logger.diagnostic_states and cfg.logger.eval_episodes:  # the sampler's sensitivity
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
    actor, loss_module = make_actor_and_loss(cfg, (rb_cfg.horizon, dataset.action_dim), dataset.obs_dim, encoder,
                                             device)
    ema = EMA(actor, decay=cfg.loss.ema_decay, update_after_step=cfg.loss.ema_start, update_every=cfg.loss.ema_every)
    ema.module.eval()  # no random crops when acting
    policy = EnvUnitsPolicy(ema.module, obs_stats, action_normalizer)

    # --- optimiser: Adam, warm-up then cosine decay to 0 at gradient_steps (closed form in the step) ---
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.optim.lr, fused=True)
    total_steps, warmup = cfg.optim.gradient_steps, cfg.optim.warmup_steps

    def lr_factor(step: int) -> float:
        factor = min(1.0, (step + 1) / warmup) if warmup else 1.0
        if cfg.optim.lr_schedule == "cosine":
            factor *= 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))
        return factor

    scheduler = LambdaLR(optimizer, lr_factor)

    # --- logger, history, restored state ---
    exp_name = state["exp_name"] if state is not None else (
        cfg.logger.exp_name or f"{algo}_{_slug(cfg.dataset)}_{cfg.obs}_seed{cfg.seed}")
    step, history = 0, {}
    if state is not None:
        load_state_into(state, loss=loss_module, ema=ema, optimizer=optimizer, scheduler=scheduler)
        step, history = state["step"], {k: [tuple(r) for r in v] for k, v in state["history"].items()}
        if procs.main:
            print(f"resuming from {resume_path} at step {step}")
            truncate_scalars(run_dir / "logs", step)  # rows a killed run logged after its last checkpoint
    logger = None
    if cfg.logger.backend and procs.main:
        saved_logger = state.get("logger") if state is not None else None
        logger = get_logger(
            cfg.logger.backend, logger_name=str(run_dir / "logs"), experiment_name=exp_name,
            # a resumed W&B run continues the same run id; CSV and TensorBoard append to the same folder
            state_dict=saved_logger if cfg.logger.backend == "wandb" and saved_logger else None,
            wandb_kwargs={"project": cfg.logger.project_name, "group": cfg.logger.group_name,
                          "mode": cfg.logger.mode, "config": config})
    # from here on each process draws its own stream (batches, diffusion times and noise, crops)
    if state is not None:
        mine = state["process_states"][procs.rank]
        sample_generator.set_state(mine["sample_generator"])
        set_rng_state(mine["rng"])  # last, so that nothing above shifts the draws that follow
    else:
        seed = process_seed(cfg.seed, procs.rank)
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
    # gradients are averaged over the processes in backward (gloo on CPU, nccl on CUDA)
    train_module = loss_module if procs.world_size == 1 else DistributedDataParallel(
        loss_module, device_ids=[device.index] if device.type == "cuda" else None)

    def log(metrics: dict[str, float]) -> None:
        for name, value in metrics.items():
            history.setdefault(name, []).append((step, float(value)))
            if logger is not None:
                logger.log_scalar(name, float(value), step=step)

    def save_checkpoint() -> None:
        # every process's random streams travel in rank 0's checkpoint, so each continues exactly
        streams = procs.gather({"rng": get_rng_state(), "sample_generator": sample_generator.get_state()})
        if procs.main:
            manager.save(step, {
                **state_of(loss=loss_module, ema=ema, optimizer=optimizer, scheduler=scheduler),
                "step": step, "world_size": procs.world_size, "process_states": streams, "config": config,
                "obs_stats": obs_stats.state_dict(), "action_normalizer": action_normalizer.state_dict(),
                "exp_name": exp_name, "history": {k: [list(r) for r in v] for k, v in history.items()},
                "logger": logger.state_dict() if logger is not None else None,
            })

    # --- training loop ---
    start_step, start_time, session_train_time = step, time.perf_counter(), 0.0
    postfix, sums, count, train_time = {}, None, 0, 0.0
    local_loss, episodes_run = None, []  # this process's own numbers, for its digest under torchrun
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
        loss_td = loss_td.detach()
        sums = loss_td if sums is None else sums + loss_td
        count += 1
        train_time += time.perf_counter() - tic
        progress.update(1)

        if step % cfg.logger.log_interval == 0 or step == total_steps:
            names = sorted(k for k in sums.keys() if not (coef == 0 and k in CONTRACTION_ONLY))
            local_loss = float(sums[terms[0]]) / count
            means = procs.sum(torch.stack([sums[k] for k in names]).double().cpu()) / (count * procs.world_size)
            log({**{f"train/{k}": float(v) for k, v in zip(names, means)}, "train/lr": scheduler.get_last_lr()[0],
                 "train/steps_per_s": count / train_time})
            postfix["loss"] = f"{float(means[names.index(terms[0])]):.3g}"
            progress.set_postfix(postfix)
            session_train_time += train_time
            sums, count, train_time = None, 0, 0.0
        if cfg.logger.eval_episodes and (step % cfg.logger.eval_iter == 0 or step == total_steps):
            procs.broadcast_module(ema.module)
            metrics, episodes = evaluate(policy, eval_env, cfg, step, procs, shares[procs.rank], diagnostic)
            episodes_run.append(episodes)
            log(metrics)
            postfix["success"] = f"{metrics['eval/success_rate']:.2f}"
            progress.set_postfix(postfix)
            if procs.main:
                plot_history(history, run_dir / "training_curves.png", f"{exp_name} ({path.name})")
        if step % cfg.logger.checkpoint_interval == 0 or step == total_steps:
            save_checkpoint()
    progress.close()

    # --- summary: rank 0's, and each process's digest under torchrun ---
    wall_time = time.perf_counter() - start_time
    steps_this_session = step - start_step
    if procs.world_size > 1:
        (run_dir / "ranks").mkdir(parents=True, exist_ok=True)
        # the EMA of ranks > 0 is the copy received at the last evaluation (rank 0 alone updates it)
        record = {"rank": procs.rank, "world_size": procs.world_size, "step": step,
                  "params_sha256": digest(actor), "ema_sha256": digest(ema.module),
                  "eval_episodes_share": shares[procs.rank], "eval_episodes_run": episodes_run,
                  # the last logged interval: this process's own batches, and the mean over the processes
                  f"local_{terms[0]}": local_loss,
                  f"mean_{terms[0]}": history.get(f"train/{terms[0]}", [(0, None)])[-1][1]}
        (run_dir / "ranks" / f"rank{procs.rank}.json").write_text(json.dumps(record, indent=2) + "\n")
    final = {name: rows[-1][1] for name, rows in history.items() if name.startswith("eval/") and rows}
    if procs.main:
        if not (run_dir / "training_curves.png").exists():  # resumed at the last step, or no evaluation
            plot_history(history, run_dir / "training_curves.png", f"{exp_name} ({path.name})")
        summary = {
            "algo": algo, "dataset": str(cfg.dataset), "dataset_file": str(path),
            "env_name": (dataset.env_args or {}).get("env_name"),
            "obs": cfg.obs, "denoiser": cfg.network.denoiser if diffusion else None, "contraction_coef": coef,
            "seed": cfg.seed,
            "world_size": procs.world_size, "num_demos": len(dataset.demos), "num_samples": len(dataset),
            "gradient_steps": step, "steps_this_session": steps_this_session, "wall_time_s": wall_time,
            "train_steps_per_s": steps_this_session / session_train_time if session_train_time else None,
            "final": final,
        }
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"{exp_name}: {step} steps in {wall_time:.0f} s; final " +
              ", ".join(f"{k.split('/')[1]} {v:.3g}" for k, v in final.items()))
    if eval_env is not None:
        eval_env.close()
    if logger is not None:
        logger.close()
    return final.get("eval/success_rate")


if __name__ == "__main__":
    main()
