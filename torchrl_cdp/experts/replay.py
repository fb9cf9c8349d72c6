"""Robosuite envs rebuilt from a robomimic file's ``env_args``, and observations replayed from states.

As in robomimic's pipeline, scripted episodes are rolled out without cameras and their
observations are then extracted from the recorded states (:func:`observations_from_states`), so
``obs[t]`` is exactly the observation of ``states[t]`` (robosuite's object-to-eef poses of
PickPlaceCan and Square lag one step, as in a rollout). Observation keys follow robomimic's
``EnvRobosuite.get_observation`` (:func:`robomimic_observation`).

Offscreen rendering (camera images) needs an OpenGL backend for MuJoCo: EGL (Debian
``libegl1 libgl1-mesa-dri``, ``MUJOCO_GL=egl``, robosuite's default on Linux) or OSMesa
(``libosmesa6``, ``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa``); both render on the CPU with
Mesa's llvmpipe. :func:`check_offscreen_rendering` raises a clear error when neither works.
"""
from __future__ import annotations

import copy
from typing import Any, Mapping, Sequence

import numpy as np

from torchrl_cdp.envs import robosuite as robosuite_env
from torchrl_cdp.envs.robosuite import parse_env_args

__all__ = [
    "check_offscreen_rendering",
    "load_model_file",
    "make_robosuite_env",
    "observations_from_states",
    "robomimic_observation",
]

_INSTALL_HINT = (
    "install the Debian packages libegl1 libgl1-mesa-dri and set MUJOCO_GL=egl, or install "
    "libosmesa6 and set MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa (before importing robosuite)"
)


def check_offscreen_rendering() -> None:
    """Raise ``RuntimeError`` naming what to install when robosuite cannot render offscreen.

    The probe is :func:`torchrl_cdp.envs.robosuite.offscreen_rendering_problem` (a test render
    through robosuite's own offscreen context, in a subprocess so that a broken GL library cannot
    abort this process; cached).

    Examples:
        >>> try:
        ...     check_offscreen_rendering()
        ... except RuntimeError as error:
        ...     assert "MUJOCO_GL" in str(error)
    """
    problem = robosuite_env.offscreen_rendering_problem()
    if problem is not None:
        raise RuntimeError(f"offscreen rendering is unavailable ({problem}); images need an OpenGL backend: "
                           f"{_INSTALL_HINT}")


def make_robosuite_env(env_args: Mapping[str, Any] | str, *, seed: int | None = None):
    """Build the robosuite env described by robomimic ``env_args`` (a dict or its JSON string).

    ``seed`` goes to ``robosuite.make`` (it seeds the generator behind object sizes, placements
    and the robot's initial joint noise) but is not part of ``env_args``, as in robomimic files.

    Examples:
        >>> from torchrl_cdp.envs.robosuite import robomimic_env_args
        >>> env = make_robosuite_env(robomimic_env_args("lift"), seed=0)
        >>> env.action_dim, sorted(robomimic_observation(env.reset()))[:2]
        (7, ['object', 'robot0_eef_pos'])
    """
    robosuite = robosuite_env._import_robosuite()  # also drops robosuite's per-reset controller warning

    env_name, kwargs = parse_env_args(env_args)
    kwargs = copy.deepcopy(kwargs)
    if kwargs.get("has_offscreen_renderer") or kwargs.get("use_camera_obs"):
        check_offscreen_rendering()
    if seed is not None:
        kwargs["seed"] = int(seed)
    return robosuite.make(env_name, **kwargs)


def _seed_env(env: Any, seed: int | Sequence[int]) -> None:
    # the placement samplers and the robots share env.rng: reseed that one object in place
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state


def robomimic_observation(raw: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Robosuite observation dict -> robomimic keys (as ``EnvRobosuite.get_observation``).

    ``object-state`` becomes ``object``; every ``robot0_*`` key but ``robot0_proprio-state`` and
    every ``*_image`` key are kept, copied; per-object keys (``cube_pos``, ...) are dropped.

    Examples:
        >>> raw = {"object-state": np.zeros(3), "cube_pos": np.zeros(3), "robot0_eef_pos": np.ones(3),
        ...        "robot0_proprio-state": np.zeros(9), "agentview_image": np.zeros((4, 4, 3), np.uint8)}
        >>> sorted(robomimic_observation(raw))
        ['agentview_image', 'object', 'robot0_eef_pos']
    """
    if "object-state" not in raw:
        raise KeyError(f"robosuite observation lacks 'object-state' (keys: {sorted(raw)}); use_object_obs must be on")
    obs = {"object": np.array(raw["object-state"])}
    for key, value in raw.items():
        robot_key = key.startswith("robot0_") and not key.endswith("proprio-state")
        if robot_key or key.endswith("_image"):
            obs[key] = np.array(value)
    return obs


def load_model_file(env: Any, model_file: str) -> None:
    """Load a demo's MJCF ``model_file`` into ``env`` unless it already runs that model.

    The same step as robomimic's ``EnvRobosuite.reset_to({"model": ...})``.
    """
    if env.sim.model.get_xml() != model_file:
        env.reset_from_xml_string(env.edit_model_xml(model_file))
        env.sim.reset()


def observations_from_states(
    env: Any, model_file: str, states: np.ndarray, *, prime_cache: bool = False
) -> dict[str, np.ndarray]:
    """Robomimic observations of each flattened sim state, ``[len(states), ...]`` per key.

    Loads ``model_file``, then for each state ``sim.set_state_from_flattened``, ``sim.forward``
    and robosuite's observables with ``force_update=True`` (robomimic's ``dataset_states_to_obs``).
    ``env`` decides the keys: with camera observations on, the images are rendered here. Every key
    is a function of the state except ``robot0_joint_acc``, computed with zero actuator commands
    (as in a fresh env; robomimic's extraction has the same limitation).

    robosuite 1.5 computes PickPlaceCan's and Square's object-to-eef poses (``object`` entries
    0-6) before the object's own pose, from the object pose cached by the previous update: in a
    rollout they lag one control step, and so do they here from the second state on. For the
    first state the cache holds whatever the env saw last; ``prime_cache=True`` updates the
    observables twice there, so that the first observation is that state's own, as
    :class:`~torchrl_cdp.envs.robosuite.RobosuiteEnv` returns it after a reset (Square files
    are written with it; Lift computes the cube's pose first).

    Examples:
        >>> from torchrl_cdp.envs.robosuite import robomimic_env_args
        >>> env = make_robosuite_env(robomimic_env_args("lift"), seed=0)
        >>> _ = env.reset()
        >>> obs = observations_from_states(env, env.sim.model.get_xml(), env.sim.get_state().flatten()[None])
        >>> obs["object"].shape, obs["robot0_eef_pos"].dtype
        ((1, 10), dtype('float64'))
    """
    load_model_file(env, model_file)
    # a flattened state holds time, qpos and qvel only: clear the last step's actuator commands so
    # that qacc (robot0_joint_acc) is that of a freshly built env, whichever env extracts
    env.sim.data.ctrl[:] = 0.0
    env.sim.data.qfrc_applied[:] = 0.0
    env.sim.data.xfrc_applied[:] = 0.0
    frames = []
    for index, state in enumerate(np.asarray(states)):
        env.sim.set_state_from_flattened(state)
        env.sim.forward()
        if prime_cache and index == 0:
            env._get_observations(force_update=True)
        frames.append(robomimic_observation(env._get_observations(force_update=True)))
    return {key: np.stack([frame[key] for frame in frames]) for key in frames[0]}

