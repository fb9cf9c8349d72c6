"""Pure functions over a TensorDict of offline transitions, applied before storage.

Every function takes a flat TensorDict of transitions with batch size ``[N]`` (keys
``observation``, ``action``, ``("next", "observation")``, ``("next", "reward")`` [N, 1],
done flags [N, 1] and ``episode`` [N]) and returns a new one; inputs are never modified.

Reward scaling per task family follows the CleanDiffuser EDP pipelines (docs/method.md,
'Baseline settings'): MuJoCo ``r * 1000 / (max_return - min_return)`` over dataset episodes,
AntMaze ``r - 1``, Kitchen and PointMaze raw.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = [
    "REWARD_FAMILIES",
    "ObservationNormStats",
    "add_action_noise",
    "episode_returns",
    "normalize_observations",
    "reward_family",
    "scale_rewards",
    "select_episodes",
]

REWARD_FAMILIES = ("mujoco", "antmaze", "kitchen", "pointmaze")
# name tokens (split on / _ - .) that identify a family
_FAMILY_TOKENS = {
    "antmaze": {"antmaze"},
    "kitchen": {"kitchen"},
    "pointmaze": {"pointmaze", "maze2d"},
    "mujoco": {"mujoco", "hopper", "walker2d", "halfcheetah", "ant"},
}
_OBSERVATION_KEYS: tuple[NestedKey, ...] = ("observation", ("next", "observation"))


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


@dataclass(frozen=True)
class ObservationNormStats:
    """Per-dimension observation mean and std; normalise with ``(x - mean) / (std + eps)``.

    Travels with a checkpoint through :meth:`state_dict` / :meth:`from_state_dict`, and
    gives the evaluation env the same normalisation through :meth:`to_transform`.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.tensor([[0.0, 1.0], [2.0, 1.0]])}, [2])
        >>> stats = ObservationNormStats.from_transitions(td)
        >>> stats.mean, stats.std
        (tensor([1., 1.]), tensor([1., 0.]))
        >>> stats.normalize(torch.tensor([3.0, 1.0]))
        tensor([1.9980, 0.0000])
        >>> ObservationNormStats.from_state_dict(stats.state_dict()) == stats
        True
    """

    mean: torch.Tensor
    std: torch.Tensor
    eps: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("mean", "std"):  # numbers and (nested) lists become float32 tensors
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                try:
                    value = torch.as_tensor(value, dtype=torch.float32)
                except (TypeError, ValueError, RuntimeError) as err:
                    raise TypeError(f"{name} must be a tensor or a sequence of numbers, got {type(value).__name__}: "
                                    f"{err}") from None
                object.__setattr__(self, name, value)
        if self.mean.shape != self.std.shape:
            raise ValueError(
                f"mean and std must have the same shape, got {tuple(self.mean.shape)} "
                f"and {tuple(self.std.shape)}"
            )
        if not (isinstance(self.eps, (int, float)) and self.eps > 0 and math.isfinite(self.eps)):
            raise ValueError(f"eps must be a finite number > 0, got {self.eps!r}")
        if not bool(torch.isfinite(self.mean).all()):
            raise ValueError(f"mean must be finite, got {self.mean} (NaN or inf in the observations?)")
        if not bool((torch.isfinite(self.std) & (self.std >= 0)).all()):
            raise ValueError(f"std must be finite and >= 0, got {self.std}")

    @classmethod
    def from_transitions(
        cls, transitions: TensorDictBase, key: NestedKey = "observation", eps: float = 1e-3
    ) -> ObservationNormStats:
        """Mean and (population) std of ``transitions[key]`` over the batch dimension.

        Raises ``KeyError`` for a missing ``key`` and ``ValueError`` for no rows or non-finite values.
        """
        values = transitions.get(key, None)
        if values is None:
            raise KeyError(f"transitions have no {key!r} entry to take statistics of; found "
                           f"{sorted(map(str, transitions.keys(True, True)))}")
        if transitions.batch_size.numel() == 0:
            raise ValueError(f"cannot take observation statistics of empty transitions (batch size "
                             f"{list(transitions.batch_size)})")
        if not bool(torch.isfinite(values).all()):
            raise ValueError(f"{key!r} holds NaN or inf values: clean the dataset before taking its statistics")
        values = values.to(torch.float64).flatten(0, transitions.batch_dims - 1)
        mean = values.mean(0).to(torch.float32)
        std = values.std(0, correction=0).to(torch.float32)
        return cls(mean=mean, std=std, eps=eps)

    @property
    def scale(self) -> torch.Tensor:
        """Divisor used by :meth:`normalize`: ``std + eps``."""
        return self.std + self.eps

    def _checked(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` as a float tensor (integer observations become float32) ending with the stats' shape."""
        n = self.mean.ndim
        if x.ndim < n or tuple(x.shape[x.ndim - n:]) != tuple(self.mean.shape):
            raise ValueError(f"observations must end with the stats' shape {tuple(self.mean.shape)}, "
                             f"got {tuple(x.shape)}")
        return x if x.is_floating_point() else x.to(torch.float32)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        x = self._checked(x)
        return (x - self.mean.to(x)) / self.scale.to(x)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        x = self._checked(x)
        return x * self.scale.to(x) + self.mean.to(x)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"mean": self.mean.clone(), "std": self.std.clone(), "eps": torch.tensor(self.eps, dtype=torch.float64)}

    @classmethod
    def from_state_dict(cls, state_dict: dict[str, torch.Tensor]) -> ObservationNormStats:
        missing = {"mean", "std", "eps"} - set(state_dict)
        if missing:
            raise KeyError(f"state_dict lacks {sorted(missing)}; expected mean, std, eps")
        return cls(
            mean=state_dict["mean"].clone(),
            std=state_dict["std"].clone(),
            eps=float(state_dict["eps"]),
        )

    def to_transform(self, in_keys: Sequence[NestedKey] = ("observation",)):
        """TorchRL ``ObservationNorm`` applying the same normalisation (for an eval env)."""
        from torchrl.envs.transforms import ObservationNorm

        return ObservationNorm(
            loc=self.mean.clone(), scale=self.scale.clone(), in_keys=list(in_keys), standard_normal=True
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObservationNormStats):
            return NotImplemented
        return (
            self.eps == other.eps
            and torch.equal(self.mean, other.mean)
            and torch.equal(self.std, other.std)
        )

    __hash__ = None  # mutable tensors inside


def normalize_observations(
    transitions: TensorDictBase,
    stats: ObservationNormStats,
    keys: Sequence[NestedKey] = _OBSERVATION_KEYS,
) -> TensorDictBase:
    """Normalise ``keys`` (default observation and next observation) with ``stats``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.ones(3, 2), ("next", "observation"): torch.ones(3, 2)}, [3])
        >>> stats = ObservationNormStats(mean=torch.ones(2), std=torch.ones(2))
        >>> normalize_observations(td, stats)["next", "observation"].abs().max()
        tensor(0.)
    """
    out = transitions.copy()
    for key in keys:
        value = transitions.get(key, None)
        if value is None:
            raise KeyError(f"normalize_observations: transitions have no {key!r} entry; found "
                           f"{sorted(map(str, transitions.keys(True, True)))} (pass keys=... to choose)")
        out.set(key, stats.normalize(value))
    return out


def episode_returns(transitions: TensorDictBase) -> torch.Tensor:
    """Undiscounted return of each episode, ordered by episode id.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"episode": torch.tensor([0, 0, 3]),
        ...                  ("next", "reward"): torch.tensor([[1.0], [2.0], [5.0]])}, [3])
        >>> episode_returns(td)
        tensor([3., 5.])
    """
    _, inverse = torch.unique(transitions.get("episode"), return_inverse=True)
    rewards = transitions.get(("next", "reward")).reshape(-1).to(torch.float64)
    returns = torch.zeros(int(inverse.max()) + 1, dtype=torch.float64)
    return returns.index_add_(0, inverse, rewards).to(torch.float32)


def reward_family(dataset_name: str) -> str:
    """Task family of a dataset id or D4RL file name, for :func:`scale_rewards`.

    Examples:
        >>> reward_family("D4RL/antmaze/medium-play-v1"), reward_family("hopper-medium-replay-v2.hdf5")
        ('antmaze', 'mujoco')
    """
    tokens = set(re.split(r"[/_.\-]", dataset_name.lower()))
    for family, family_tokens in _FAMILY_TOKENS.items():
        if tokens & family_tokens:
            return family
    raise ValueError(
        f"cannot infer the reward family of {dataset_name!r}; pass one of {REWARD_FAMILIES}"
    )


def scale_rewards(transitions: TensorDictBase, family: str) -> TensorDictBase:
    """Scale ``("next", "reward")`` as the EDP pipelines do for ``family``.

    mujoco: ``r * 1000 / (max_return - min_return)`` (returns of dataset episodes);
    antmaze: ``r - 1``; kitchen and pointmaze: unchanged.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"episode": torch.tensor([0, 1]),
        ...                  ("next", "reward"): torch.tensor([[1.0], [3.0]])}, [2])
        >>> scale_rewards(td, "mujoco")["next", "reward"].flatten()
        tensor([ 500., 1500.])
        >>> scale_rewards(td, "antmaze")["next", "reward"].flatten()
        tensor([0., 2.])
    """
    if family not in REWARD_FAMILIES:
        raise ValueError(f"reward family must be one of {REWARD_FAMILIES}, got {family!r}")
    reward = transitions.get(("next", "reward"))
    if family in ("kitchen", "pointmaze"):
        return transitions
    if family == "antmaze":
        scaled = reward - 1.0
    else:
        returns = episode_returns(transitions)
        spread = float(returns.max() - returns.min())
        if not spread > 0:
            raise ValueError(
                "mujoco reward scaling needs episodes with different returns "
                f"(max_return - min_return = {spread}); got {returns.numel()} episode(s)"
            )
        scaled = reward * (1000.0 / spread)
    out = transitions.copy()
    out.set(("next", "reward"), scaled)
    return out


def select_episodes(
    transitions: TensorDictBase, fraction: float, seed: int = 0
) -> TensorDictBase:
    """Keep a seeded random subset of whole episodes: ``round(fraction * E)``, at least 1.

    Transitions keep their order and their original ``episode`` ids.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"episode": torch.arange(10).repeat_interleave(3)}, [30])
        >>> select_episodes(td, 0.2, seed=0)["episode"].unique().numel()
        2
    """
    if not (isinstance(fraction, (int, float)) and 0 < fraction <= 1):
        raise ValueError(f"data_fraction must be a number in (0, 1], got {fraction!r}")
    if fraction == 1:
        return transitions
    episodes = torch.unique(transitions.get("episode"))
    num_kept = max(1, math.floor(fraction * episodes.numel() + 0.5))
    order = torch.randperm(episodes.numel(), generator=_generator(seed))
    kept = episodes[order[:num_kept]]
    return transitions[torch.isin(transitions.get("episode"), kept)]


def add_action_noise(
    transitions: TensorDictBase,
    std: float,
    seed: int = 0,
    low: float | torch.Tensor = -1.0,
    high: float | torch.Tensor = 1.0,
) -> TensorDictBase:
    """Add seeded ``N(0, std^2)`` noise to ``action`` and clip to ``[low, high]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.zeros(10_000, 2)}, [10_000])
        >>> noisy = add_action_noise(td, 0.1, seed=0)["action"]
        >>> round(noisy.std().item(), 2), noisy.abs().max().item() <= 1
        (0.1, True)
    """
    if not (isinstance(std, (int, float)) and math.isfinite(std) and std >= 0):
        raise ValueError(f"action_noise must be a finite number >= 0, got {std!r}")
    action = transitions.get("action")
    low = torch.as_tensor(low, dtype=action.dtype, device=action.device)
    high = torch.as_tensor(high, dtype=action.dtype, device=action.device)
    if not bool((low < high).all()):
        raise ValueError(f"action bounds need low < high, got low={low} high={high}")
    if std == 0:
        return transitions
    noise = torch.randn(action.shape, generator=_generator(seed), dtype=action.dtype)
    out = transitions.copy()
    out.set("action", torch.clamp(action + std * noise.to(action.device), low, high))
    return out
