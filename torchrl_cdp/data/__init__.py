"""Datasets as TorchRL replay buffers: Minari / D4RL (offline RL), local PointMaze datasets, and
Robomimic HDF5 demonstrations with observation history and action chunks (imitation).

Typical use::

    from torchrl_cdp.data import ensure_pointmaze_dataset, load_minari_replay_buffer
    dataset_id = ensure_pointmaze_dataset("medium", 1_000_000)
    rb = load_minari_replay_buffer(dataset_id, batch_size=256, reward_scaling="auto")
"""
from torchrl_cdp.data.d4rl import load_d4rl_replay_buffer, load_d4rl_transitions
from torchrl_cdp.data.minari import (
    flat_observation_keys,
    flatten_observation,
    load_minari_replay_buffer,
    load_minari_transitions,
    open_minari_dataset,
)
from torchrl_cdp.data.paths import datasets_root
from torchrl_cdp.data.pointmaze import (
    PointMazeExpert,
    ensure_pointmaze_dataset,
    generate_pointmaze_dataset,
    make_pointmaze_env,
    pointmaze_dataset_id,
)
from torchrl_cdp.data.robomimic import (
    ROBOMIMIC_IMAGE_KEYS,
    ROBOMIMIC_LOWDIM_KEYS,
    ActionNormalizer,
    EpisodeWindowTransform,
    RobomimicDataset,
    list_robomimic_demos,
    load_robomimic,
    make_robomimic_replay_buffer,
)
from torchrl_cdp.data.scripted_demos import (
    ensure_robomimic_dataset,
    generate_robomimic_dataset,
    robomimic_dataset_path,
)
from torchrl_cdp.data.replay_buffer import make_offline_replay_buffer, prepare_transitions
from torchrl_cdp.data.transforms import (
    REWARD_FAMILIES,
    ObservationNormStats,
    add_action_noise,
    episode_returns,
    normalize_observations,
    reward_family,
    scale_rewards,
    select_episodes,
)

__all__ = [
    "ROBOMIMIC_IMAGE_KEYS",
    "ROBOMIMIC_LOWDIM_KEYS",
    "ActionNormalizer",
    "EpisodeWindowTransform",
    "RobomimicDataset",
    "list_robomimic_demos",
    "load_robomimic",
    "make_robomimic_replay_buffer",
    "ensure_robomimic_dataset",
    "generate_robomimic_dataset",
    "robomimic_dataset_path",
    "REWARD_FAMILIES",
    "ObservationNormStats",
    "PointMazeExpert",
    "add_action_noise",
    "datasets_root",
    "ensure_pointmaze_dataset",
    "episode_returns",
    "flat_observation_keys",
    "flatten_observation",
    "generate_pointmaze_dataset",
    "load_d4rl_replay_buffer",
    "load_d4rl_transitions",
    "load_minari_replay_buffer",
    "load_minari_transitions",
    "make_offline_replay_buffer",
    "make_pointmaze_env",
    "normalize_observations",
    "open_minari_dataset",
    "pointmaze_dataset_id",
    "prepare_transitions",
    "reward_family",
    "scale_rewards",
    "select_episodes",
]
