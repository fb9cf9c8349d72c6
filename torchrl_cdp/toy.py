"""The paper's 2-D toy (section 3, Figure 3): a state-conditioned multimodal action distribution.

A scalar state ``s in [-1, 1]`` picks ``num_modes`` Gaussian modes on a circle, rotated by
``s * pi / 4``; a finite dataset of ``(s, a)`` pairs sits in a TorchRL replay buffer, a
:class:`ContractiveDiffusionActor` is trained with :class:`DBCLoss`, and :func:`evaluate_toy`
measures what contraction should change: mode coverage against the truth, within-mode spread,
sampler sensitivity, ``lambda_max`` along the sampling trajectories, and a distance to the true
distribution. ``examples/toy_2d/toy_2d.py`` sweeps losses, coefficients and seeds with it.

Example:
    >>> from torchrl_cdp.toy import ToyMixture, ToyRunConfig, train_toy
    >>> result = train_toy(ToyRunConfig(steps=20, dataset_size=256, eval_samples=64, hidden_dim=32))
    >>> sorted(result.metrics)[:3]
    ['centre_error', 'coverage_error', 'distance']
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from tqdm.auto import tqdm

from .contraction.diagnostics import actor_sensitivity, lambda_profile, mode_statistics
from .contraction.config import ContractionConfig
from .contraction.losses import DEFAULT_CONTRACTION_TYPE
from .modules.actor import ContractiveDiffusionActor
from .objectives.dbc import DBCLoss

__all__ = ["ToyMixture", "ToyRunConfig", "ToyResult", "make_toy_buffer", "train_toy", "evaluate_toy",
           "sliced_wasserstein", "flow_lines"]


@dataclass
class ToyMixture:
    """``a | s ~ sum_k w_k N(c_k(s), mode_std^2 I)`` with ``c_k(s) = radius (cos th_k, sin th_k)``,
    ``th_k = 2 pi k / num_modes + s pi / 4``, equal weights."""

    num_modes: int = 4
    radius: float = 0.6
    mode_std: float = 0.08

    def centres(self, state: torch.Tensor) -> torch.Tensor:
        """Mode centres ``[S, num_modes, 2]`` for states ``[S, 1]``."""
        k = torch.arange(self.num_modes, dtype=state.dtype, device=state.device)
        theta = 2 * math.pi * k / self.num_modes + state * math.pi / 4
        return self.radius * torch.stack([theta.cos(), theta.sin()], dim=-1)

    def sample_actions(self, state: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One action per state row, ``[S, 2]``."""
        centres = self.centres(state)
        k = torch.randint(self.num_modes, (state.shape[0],), generator=generator)
        noise = torch.randn((state.shape[0], 2), generator=generator, dtype=state.dtype)
        return centres[torch.arange(state.shape[0]), k] + self.mode_std * noise

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` pairs ``(state [n, 1], action [n, 2])`` with ``s ~ U(-1, 1)``."""
        state = 2 * torch.rand((n, 1), generator=generator) - 1
        return state, self.sample_actions(state, generator)


def make_toy_buffer(mixture: ToyMixture, size: int, batch_size: int, seed: int = 0) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer holding ``size`` toy transitions (``observation``, ``action``)."""
    g = torch.Generator().manual_seed(seed)
    state, action = mixture.sample(size, g)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)
    buffer.extend(TensorDict({"observation": state, "action": action}, batch_size=[size]))
    return buffer


def sliced_wasserstein(x: torch.Tensor, y: torch.Tensor, num_projections: int = 64, seed: int = 0) -> torch.Tensor:
    """Sliced 2-Wasserstein distance between equal-size point clouds ``[N, d]``."""
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn((x.shape[-1], num_projections), generator=g, dtype=x.dtype)
    dirs = dirs / dirs.norm(dim=0, keepdim=True)
    px, _ = (x @ dirs).sort(0)
    py, _ = (y @ dirs).sort(0)
    return (px - py).pow(2).mean().sqrt()


@dataclass
class ToyRunConfig:
    """One toy training run. ``contraction_coef = 0`` is plain DBC."""

    contraction_type: str = DEFAULT_CONTRACTION_TYPE
    contraction_coef: float = 0.0
    contraction_threshold: float = 0.1
    contraction_time_fraction: float = 1.0
    contraction_batch_size: int | None = None  # penalise a sub-batch (chain runs the sampler per sample)
    contraction_power_iterations: int = 3
    contraction_every: int = 1  # amortised term: one step in this many (ContractionConfig.every)
    contraction_amortise: str = "weight"  # ... and how (ContractionConfig.amortise: "weight" or "reuse")
    seed: int = 0
    steps: int = 3000
    # the recipe of docs/recipe.md ('Toy'): with uniform times, lr 1e-3 and batch 256 plain DBC's spread is 3x the
    # truth at 1200 steps; lognormal times with lr 1e-2 decaying to 0 and batch 512 bring it to 1.3x
    batch_size: int = 512
    dataset_size: int = 2000
    lr: float = 1e-2
    lr_schedule: str = "cosine"  # "cosine" (to 0 at ``steps``) or "constant"
    hidden_dim: int = 128
    prediction: str = "epsilon"  # what the denoiser predicts: "epsilon" or "sample"
    time_distribution: str = "lognormal:-1.6,1.2"  # training times, see torchrl_cdp.diffusion.training_times
    loss_weighting: str = "none"
    solver: str = "dpmsolver++_2m"
    num_steps: int = 15
    eval_states: tuple = (-0.5, 0.0, 0.5)
    eval_samples: int = 512
    log_every: int = 0  # 0: only at the end
    snapshot_steps: tuple = ()
    mixture: ToyMixture = field(default_factory=ToyMixture)

    @property
    def contraction(self) -> ContractionConfig:
        """The run's ``contraction_*`` fields as the :class:`ContractionConfig` the loss gets (the flat fields
        stay because every study's results file records them by these names)."""
        return ContractionConfig(**{_contraction_field(f.name): getattr(self, f.name)
                                    for f in fields(self) if f.name.startswith("contraction_")})


def _contraction_field(name: str) -> str:
    """``ToyRunConfig``'s ``contraction_<x>`` -> ``ContractionConfig``'s field name."""
    name = name.removeprefix("contraction_")
    return "num_power_iterations" if name == "power_iterations" else name


@dataclass
class ToyResult:
    config: ToyRunConfig
    metrics: dict
    history: list
    snapshots: dict
    actor: ContractiveDiffusionActor

    def row(self) -> dict:
        cfg = asdict(self.config)
        keep = ("contraction_type", "contraction_coef", "contraction_time_fraction", "seed", "steps")
        return {**{k: cfg[k] for k in keep}, **{k: float(v) for k, v in self.metrics.items()}}


def make_toy_actor(cfg: ToyRunConfig) -> ContractiveDiffusionActor:
    return ContractiveDiffusionActor(
        action_dim=2, obs_dim=1, spec=Bounded(-1.0, 1.0, shape=(2,)), solver=cfg.solver,
        num_steps=cfg.num_steps, denoiser_kwargs={"hidden_dim": cfg.hidden_dim}, prediction=cfg.prediction,
    )


@torch.no_grad()
def _samples(actor, states, n, seed):
    g = torch.Generator().manual_seed(seed)
    return actor.sample(states, num_samples=n, generator=g)


def evaluate_toy(actor: ContractiveDiffusionActor, mixture: ToyMixture, eval_states=(-0.5, 0.0, 0.5),
                 num_samples: int = 512, seed: int = 1234) -> dict:
    """Coverage, spread, sensitivity, ``lambda_max`` and distance to the truth for fixed states."""
    states = torch.tensor(eval_states, dtype=torch.float32).reshape(-1, 1)
    acts = _samples(actor, states, num_samples, seed)  # [S, N, 2]
    g = torch.Generator().manual_seed(seed + 1)
    truth = torch.stack([mixture.sample_actions(s.expand(num_samples, 1), g) for s in states])
    centres = mixture.centres(states)
    stats = [mode_statistics(acts[i], centres[i]) for i in range(len(states))]
    true_stats = [mode_statistics(truth[i], centres[i]) for i in range(len(states))]
    g = torch.Generator().manual_seed(seed + 2)
    sens = actor_sensitivity(actor, states, num_samples=32, num_iterations=6, generator=g)
    profile = lambda_profile(actor, states, num_samples=16)
    mean = lambda key, rows: torch.stack([r[key] for r in rows]).nanmean()  # noqa: E731
    return {
        "coverage_error": mean("coverage_error", stats),
        "min_mode_share": torch.stack([r["share"].min() for r in stats]).mean(),
        "within_mode_spread": mean("within_mode_spread", stats),
        "true_within_mode_spread": mean("within_mode_spread", true_stats),
        "centre_error": mean("centre_error", stats),
        "distance": torch.stack([sliced_wasserstein(acts[i], truth[i]) for i in range(len(states))]).mean(),
        "sensitivity": sens.median(),
        "lambda_step_max": profile["lambda_step"].amax(0).median(),
        "lambda_eps_max": profile["lambda_eps"].amax(0).median(),
    }


@torch.no_grad()
def flow_lines(actor: ContractiveDiffusionActor, state: float = 0.0, grid_size: int = 12, extent: float = 2.0):
    """Solver trajectories ``[num_steps + 1, grid_size^2, 2]`` from a grid of initial noises, one state."""
    axis = torch.linspace(-extent, extent, grid_size)
    z = torch.stack(torch.meshgrid(axis, axis, indexing="xy"), -1).reshape(-1, 2)
    obs = torch.full((1, 1), float(state))
    _, traj = actor.sample(obs, noise=z, num_samples=z.shape[0], return_trajectory=True)
    return traj.xs


def train_toy(cfg: ToyRunConfig, progress: bool = False) -> ToyResult:
    """Train one actor on the toy with :class:`DBCLoss`; returns metrics, history and snapshots."""
    torch.manual_seed(cfg.seed)
    buffer = make_toy_buffer(cfg.mixture, cfg.dataset_size, cfg.batch_size, seed=cfg.seed)
    actor = make_toy_actor(cfg)
    loss_fn = DBCLoss(actor, contraction=cfg.contraction,
                      time_distribution=cfg.time_distribution, loss_weighting=cfg.loss_weighting)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.lr)
    if cfg.lr_schedule not in ("constant", "cosine"):
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {cfg.lr_schedule!r}")
    cosine = lambda step: 0.5 * (1 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(optim, cosine if cfg.lr_schedule == "cosine" else lambda _: 1.0)
    history, snapshots, step_time = [], {}, 0.0
    snap_states = torch.tensor(cfg.eval_states, dtype=torch.float32).reshape(-1, 1)
    bar = tqdm(range(1, cfg.steps + 1), disable=not progress, desc=f"{cfg.contraction_type} g={cfg.contraction_coef}")
    for step in bar:
        batch = buffer.sample()
        start = time.perf_counter()
        out = loss_fn(batch)
        loss = out["loss_diffusion"] + out["loss_contraction"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        scheduler.step()
        step_time += time.perf_counter() - start
        if step in cfg.snapshot_steps:
            snapshots[step] = _samples(actor, snap_states, 256, seed=0)
        if (cfg.log_every and step % cfg.log_every == 0) or step == cfg.steps:
            g = torch.Generator().manual_seed(0)
            sens = actor_sensitivity(actor, snap_states[:1], num_samples=16, num_iterations=4, generator=g)
            lam_step = lambda_profile(actor, snap_states[:1], num_samples=8)["lambda_step"].amax(0).median()
            acts = _samples(actor, snap_states, 256, seed=0)
            centres = cfg.mixture.centres(snap_states)
            stats = [mode_statistics(acts[i], centres[i]) for i in range(len(snap_states))]
            history.append({"step": step, "loss_diffusion": float(out["loss_diffusion"].detach()),
                            "lambda_max": float(out["lambda_max"]), "lambda_step_max": float(lam_step),
                            "sensitivity": float(sens.median()),
                            "within_mode_spread": float(torch.stack([r["within_mode_spread"] for r in stats]).nanmean()),
                            "min_mode_share": float(torch.stack([r["share"].min() for r in stats]).mean())})
            bar.set_postfix(loss=f"{float(out['loss_diffusion'].detach()):.3f}", sens=f"{float(sens.median()):.2f}")
    metrics = evaluate_toy(actor, cfg.mixture, cfg.eval_states, cfg.eval_samples)
    metrics["step_ms"] = torch.tensor(1000 * step_time / cfg.steps)
    return ToyResult(cfg, metrics, history, snapshots, actor)
