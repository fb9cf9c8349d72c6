"""robosuite tasks as TorchRL envs with Robomimic's observation layout, and chunked-policy evaluation.

:class:`RobosuiteEnv` wraps one robosuite env (Panda, OSC_POSE through the ``BASIC``
composite controller: a 7-D action per arm, ``[dx, dy, dz, dax, day, daz, gripper]`` in
``[-1, 1]``; robosuite scales the first six to 5 cm / 0.5 rad per step relative to the
achieved pose, and a positive gripper command closes). Its tensordicts hold:

- ``"observation"``: float32, the chosen low-dim keys concatenated in the given order
  (default :data:`ROBOMIMIC_LOWDIM_KEYS`; robomimic's ``"object"`` is robosuite's
  ``"object-state"``);
- image keys with the robomimic names (``"agentview_image"``, ...): uint8 ``[H, W, 3]``
  as robosuite renders them (upside down, as robomimic stores them);
- ``"success"``: the task's own ``_check_success()``; ``terminated`` on success,
  ``truncated`` at ``max_episode_steps``; sparse robosuite reward (1 on success).

:func:`make_robomimic_env` builds it from a task name (``"lift"``, ``"can"``,
``"square"``, ``"transport"``, with the paper's step limits) or from a dataset's
``env_args`` (dict or JSON, as robomimic writes ``data.attrs["env_args"]``), optionally as
a ``ParallelEnv``. :func:`evaluate_chunked_policy` runs a policy that returns action
chunks with receding-horizon execution and reports the success rate.

Seeding: robosuite draws some model sizes (Lift's cube) when the env is built, and object
placements and robot joint noise at each reset, all from one generator ``env.rng``. An env
built with ``seed=s`` and reset after ``env.set_seed(s)`` always starts from the same state.

robosuite 1.5 quirk kept as is (datasets recorded with robosuite have it too): in the first
observation after a reset, object-to-eef relative poses are zero (PickPlaceCan's
``object-state`` entries 0-6, ``Can_to_robot0_eef_pos``/``_quat``); they are filled from the
first step on.

robosuite is imported only when an env is made: it is an optional dependency
(``pip install --no-deps robosuite==1.5.2`` plus the ``robosuite`` extra).
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator  # the seed chain of EnvBase.set_seed / batched envs
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

__all__ = [
    "ROBOMIMIC_IMAGE_KEYS",
    "ROBOMIMIC_LOWDIM_KEYS",
    "ROBOMIMIC_TASKS",
    "ROBOMIMIC_TWO_ARM_LOWDIM_KEYS",
    "RobomimicTask",
    "RobosuiteEnv",
    "evaluate_chunked_policy",
    "make_robomimic_env",
    "offscreen_rendering_problem",
    "parse_env_args",
    "robomimic_env_args",
    "robomimic_env_kwargs",
]

ROBOMIMIC_LOWDIM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
ROBOMIMIC_TWO_ARM_LOWDIM_KEYS = (
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot1_eef_pos",
    "robot1_eef_quat",
    "robot1_gripper_qpos",
    "object",
)
ROBOMIMIC_IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
# robomimic file key -> robosuite observation key
_ROBOSUITE_KEY = {"object": "object-state"}
# robomimic's EnvType.ROBOSUITE_TYPE, the "type" of env_args
_ROBOSUITE_ENV_TYPE = 1
_IMAGE_SUFFIX = "_image"


@dataclass(frozen=True)
class RobomimicTask:
    """A Robomimic benchmark task: robosuite env name, robots, the paper's step limit, defaults."""

    env_name: str
    max_episode_steps: int
    robots: tuple[str, ...] = ("Panda",)
    lowdim_keys: tuple[str, ...] = ROBOMIMIC_LOWDIM_KEYS
    camera_names: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    extra_kwargs: Mapping[str, Any] = field(default_factory=dict)


# evaluation limits from the paper (docs/method.md, 'Baseline settings'): lift/can 400, square 500, transport 700
ROBOMIMIC_TASKS: dict[str, RobomimicTask] = {
    "lift": RobomimicTask("Lift", 400),
    "can": RobomimicTask("PickPlaceCan", 400),
    "square": RobomimicTask("NutAssemblySquare", 500),
    "transport": RobomimicTask(
        "TwoArmTransport",
        700,
        robots=("Panda", "Panda"),
        lowdim_keys=ROBOMIMIC_TWO_ARM_LOWDIM_KEYS,
        camera_names=("shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"),
        extra_kwargs={"env_configuration": "opposed"},
    ),
}
_TASK_NAME_BY_ENV_NAME = {task.env_name: name for name, task in ROBOMIMIC_TASKS.items()}
_TASK_BY_ENV_NAME = {task.env_name: task for task in ROBOMIMIC_TASKS.values()}

_INSTALL_RENDERING = (
    "offscreen rendering needs EGL or OSMesa: on Debian/Ubuntu `apt-get install libegl1 libegl-mesa0 "
    "libgl1-mesa-dri` (robosuite then uses MUJOCO_GL=egl), or `apt-get install libosmesa6` and set "
    "MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa; or drop the image keys for low-dim observations"
)


def _import_robosuite():
    try:
        import robosuite
    except ImportError as err:
        raise ImportError(
            "robosuite is not installed: pip install --no-deps robosuite==1.5.2 && "
            "pip install 'torchrl-cdp[robosuite]' (see pyproject.toml for why --no-deps)"
        ) from err
    _quiet_robosuite_logger()
    return robosuite


class _DropControllerNoise(logging.Filter):
    """robosuite 1.5 warns at every reset that BASIC configures body parts a Panda lacks."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "but the robot does not have this component" not in record.getMessage()


def _quiet_robosuite_logger() -> None:
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropControllerNoise) for f in logger.filters):
        logger.addFilter(_DropControllerNoise())


_PROBE = """
import os
try:
    import robosuite.utils.binding_utils as bu
    sim = bu.MjSim.from_xml_string(
        "<mujoco><worldbody><light pos='0 0 2'/><geom size='0.1'/><camera name='c' pos='0 0 1'/></worldbody></mujoco>"
    )
    sim.add_render_context(bu.MjRenderContextOffscreen(sim, device_id=-1))
    image = sim.render(width=16, height=16, camera_name="c")
    assert image.shape == (16, 16, 3) and image.dtype.name == "uint8", (image.shape, image.dtype)
except BaseException as err:
    print(f"render error: {type(err).__name__}: {err}", flush=True)
    os._exit(1)  # skip the GL contexts' destructors, which fail again and hide this error
os._exit(0)
"""


@functools.lru_cache(maxsize=None)
def offscreen_rendering_problem() -> str | None:
    """Why robosuite cannot render camera images offscreen here, or ``None`` if it can.

    Renders a tiny scene through robosuite's own offscreen context (the GL backend robosuite
    picks from ``MUJOCO_GL``: EGL unless ``osmesa`` or ``glx`` is set) in a subprocess, so
    a missing GL library cannot break this process. Cached per process.

    Examples:
        >>> problem = offscreen_rendering_problem()
        >>> problem is None or "apt-get install" in problem
        True
    """
    try:
        _import_robosuite()
    except ImportError as err:
        return str(err)
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120, env=dict(os.environ)
        )
    except subprocess.TimeoutExpired:
        return f"a test render did not finish in 120 s; {_INSTALL_RENDERING}"
    if result.returncode == 0:
        return None
    reported = [line for line in result.stdout.splitlines() if line.startswith("render error: ")]
    lines = reported or [line for line in result.stderr.splitlines() if line.strip()]
    last = lines[-1].removeprefix("render error: ") if lines else f"exit status {result.returncode}"
    backend = os.environ.get("MUJOCO_GL") or "egl (robosuite's default)"
    return f"offscreen rendering failed with MUJOCO_GL={backend}: {last}; {_INSTALL_RENDERING}"


def robomimic_env_kwargs(
    task: str,
    *,
    images: bool = False,
    camera_size: int = 84,
    horizon: int | None = None,
) -> dict[str, Any]:
    """Every keyword ``robosuite.make`` gets for a Robomimic task, except ``env_name``.

    Panda arm(s), the ``BASIC`` composite controller (OSC_POSE + gripper), sparse reward,
    20 Hz control, ``horizon`` (default: the paper's limit), ``ignore_done=True``,
    ``hard_reset=False``; cameras (``camera_size`` square) rendered only when ``images``.

    Examples:
        >>> kwargs = robomimic_env_kwargs("lift")
        >>> kwargs["robots"], kwargs["horizon"], kwargs["controller_configs"]["type"]
        ('Panda', 400, 'BASIC')
    """
    spec = _task(task)
    robosuite = _import_robosuite()
    return {
        "robots": spec.robots[0] if len(spec.robots) == 1 else list(spec.robots),
        "controller_configs": robosuite.load_composite_controller_config(controller="BASIC"),
        "has_renderer": False,
        "has_offscreen_renderer": images,
        "use_camera_obs": images,
        "camera_names": list(spec.camera_names),
        "camera_heights": camera_size,
        "camera_widths": camera_size,
        "reward_shaping": False,
        "control_freq": 20,
        "horizon": spec.max_episode_steps if horizon is None else int(horizon),
        "ignore_done": True,
        "hard_reset": False,
        **spec.extra_kwargs,
    }


def robomimic_env_args(task: str, **kwargs: Any) -> dict[str, Any]:
    """``env_args`` as robomimic stores it in ``data.attrs["env_args"]`` (JSON-serialisable).

    ``{"env_name", "type": 1, "env_kwargs": robomimic_env_kwargs(task, **kwargs),
    "env_version": robosuite.__version__}``.

    Examples:
        >>> args = robomimic_env_args("can")
        >>> args["env_name"], args["type"], json.loads(json.dumps(args)) == args
        ('PickPlaceCan', 1, True)
    """
    robosuite = _import_robosuite()
    return {
        "env_name": _task(task).env_name,
        "type": _ROBOSUITE_ENV_TYPE,
        "env_kwargs": robomimic_env_kwargs(task, **kwargs),
        "env_version": robosuite.__version__,
    }


def parse_env_args(env_args: str | Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """``(env_name, env_kwargs)`` from robomimic ``env_args`` (a dict or its JSON string).

    Examples:
        >>> parse_env_args('{"env_name": "Lift", "type": 1, "env_kwargs": {"robots": "Panda"}}')
        ('Lift', {'robots': 'Panda'})
    """
    if isinstance(env_args, (bytes, bytearray)):
        env_args = env_args.decode()
    if isinstance(env_args, str):
        try:
            env_args = json.loads(env_args)
        except json.JSONDecodeError as err:
            raise ValueError(f"env_args is not valid JSON ({err}): {env_args[:200]!r}") from err
    if not isinstance(env_args, Mapping):
        raise TypeError(f"env_args must be a dict or a JSON string, got {type(env_args).__name__}")
    missing = [key for key in ("env_name", "env_kwargs") if key not in env_args]
    if missing:
        raise ValueError(
            f"env_args lacks {missing}: expected robomimic's "
            f'{{"env_name": ..., "type": 1, "env_kwargs": {{...}}}}, got keys {sorted(env_args)}'
        )
    env_type = env_args.get("type", _ROBOSUITE_ENV_TYPE)
    if env_type != _ROBOSUITE_ENV_TYPE:
        raise ValueError(f"env_args type is {env_type!r}; only robosuite envs (type 1) are supported")
    return str(env_args["env_name"]), dict(env_args["env_kwargs"])


def _task(task: str) -> RobomimicTask:
    spec = ROBOMIMIC_TASKS.get(str(task).lower())
    if spec is None:
        raise ValueError(f"unknown Robomimic task {task!r}; expected one of {sorted(ROBOMIMIC_TASKS)}")
    return spec


def _camera(image_key: str) -> str:
    if not image_key.endswith(_IMAGE_SUFFIX):
        raise ValueError(f"image key {image_key!r} must be '<camera>{_IMAGE_SUFFIX}', e.g. 'agentview_image'")
    return image_key[: -len(_IMAGE_SUFFIX)]


def _per_camera(value: Any, cameras: Sequence[str], wanted: Sequence[str]) -> Any:
    """robosuite allows one size for all cameras or one per camera; keep the wanted ones'."""
    if isinstance(value, (list, tuple)):
        sizes = dict(zip(cameras, value))
        return [sizes.get(camera, value[0]) for camera in wanted]
    return value


def _make_kwargs(env_kwargs: Mapping[str, Any], image_keys: Sequence[str], horizon: int) -> dict[str, Any]:
    """The given kwargs with rendering switched to what the image keys need, done handled here."""
    kwargs = dict(env_kwargs)
    cameras = [_camera(key) for key in image_keys]
    kwargs.setdefault("robots", "Panda")
    kwargs["has_renderer"] = False
    kwargs["has_offscreen_renderer"] = bool(cameras)
    kwargs["use_camera_obs"] = bool(cameras)
    if cameras:
        given = kwargs.get("camera_names", [])
        given = [given] if isinstance(given, str) else list(given)
        for name in ("camera_heights", "camera_widths", "camera_depths", "camera_segmentations"):
            if name in kwargs:
                kwargs[name] = _per_camera(kwargs[name], given, cameras)
        kwargs["camera_names"] = cameras
    # the wrapper ends episodes; robosuite would raise on a step past its own horizon
    kwargs["ignore_done"] = True
    kwargs["horizon"] = int(horizon)
    return kwargs


class RobosuiteEnv(EnvBase):
    """One robosuite env as a batch-locked TorchRL env with Robomimic-style observations.

    Args:
        env_name: robosuite env name (``"Lift"``, ``"PickPlaceCan"``, ...).
        env_kwargs: keywords for ``robosuite.make`` (a dataset's ``env_args["env_kwargs"]``);
            ``None`` gives :func:`robomimic_env_kwargs` for a Robomimic task's env, else
            Panda with the BASIC controller. Rendering keywords follow ``image_keys``
            (cameras only for the requested images), ``ignore_done`` is forced on and
            ``horizon`` set to ``max_episode_steps``: the wrapper ends episodes itself.
        obs_keys: low-dim keys concatenated into ``"observation"`` in this order; ``None``
            gives the task's Robomimic keys (:data:`ROBOMIMIC_LOWDIM_KEYS`, or
            :data:`ROBOMIMIC_TWO_ARM_LOWDIM_KEYS` for TwoArmTransport).
        image_keys: camera images to add, named ``"<camera>_image"`` as in robomimic.
        max_episode_steps: truncation limit; ``None`` gives the paper's limit for a
            Robomimic task, else ``env_kwargs["horizon"]``.
        terminate_on_success: end the episode (``terminated``) when the task succeeds.
        seed: robosuite's ``seed``: it also draws the model's random sizes when the env is
            built (Lift's cube), so two envs agree only if built with the same seed; the
            reset generator is then seeded as by ``env.set_seed(seed)``. ``None``: random.
        device: device of the output tensors.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = RobosuiteEnv("Lift", max_episode_steps=5)
        >>> check_env_specs(env)
        >>> td = env.rollout(10)
        >>> td["observation"].shape, td["action"].shape, td["next", "truncated"][-1].item()
        (torch.Size([5, 19]), torch.Size([5, 7]), True)
    """

    def __init__(
        self,
        env_name: str,
        env_kwargs: Mapping[str, Any] | None = None,
        *,
        obs_keys: Sequence[str] | None = None,
        image_keys: Sequence[str] = (),
        max_episode_steps: int | None = None,
        terminate_on_success: bool = True,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        robosuite = _import_robosuite()
        task = _TASK_BY_ENV_NAME.get(env_name)
        if env_kwargs is None:
            if task is not None:
                env_kwargs = robomimic_env_kwargs(_TASK_NAME_BY_ENV_NAME[env_name])
            else:
                env_kwargs = {
                    "robots": "Panda",
                    "controller_configs": robosuite.load_composite_controller_config(controller="BASIC"),
                }
        if max_episode_steps is None:
            max_episode_steps = _default_limit(env_name, env_kwargs)
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if obs_keys is None:
            obs_keys = task.lowdim_keys if task is not None else ROBOMIMIC_LOWDIM_KEYS
        if isinstance(obs_keys, str) or isinstance(image_keys, str):
            raise TypeError("obs_keys and image_keys are sequences of key names, not one string")
        self.env_name = env_name
        self.obs_keys = tuple(obs_keys)
        self.image_keys = tuple(image_keys)
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self.env_kwargs = _make_kwargs(_upgrade_controller(env_kwargs), self.image_keys, self.max_episode_steps)
        if seed is not None:
            self.env_kwargs["seed"] = int(seed)
        try:
            self._env = robosuite.make(env_name, **self.env_kwargs)
        except Exception as err:
            if self.image_keys:
                raise RuntimeError(
                    f"robosuite.make({env_name!r}) failed with camera images {self.image_keys}: "
                    f"{type(err).__name__}: {err}. If this is a GL error, {_INSTALL_RENDERING}"
                ) from err
            raise
        super().__init__(device=device, batch_size=torch.Size([]))
        self._num_steps = 0
        if seed is not None:
            self.set_seed(int(seed))
        self._raw_obs = self._env.observation_spec()
        self._check_keys(self._raw_obs)
        self._make_specs(self._raw_obs)

    # ---------------------------------------------------------------- set-up
    def _check_keys(self, raw: Mapping[str, np.ndarray]) -> None:
        available = sorted(k for k, v in raw.items() if np.ndim(v) == 1)
        for key in self.obs_keys:
            if key.endswith(_IMAGE_SUFFIX):
                raise ValueError(f"{key!r} is an image; pass it in image_keys, not obs_keys")
            if _ROBOSUITE_KEY.get(key, key) not in raw:
                raise ValueError(
                    f"unknown observation key {key!r} for {self.env_name}; available low-dim keys: "
                    f"{available} ('object' is robomimic's name for 'object-state')"
                )
        for key in self.image_keys:
            if key not in raw:
                raise ValueError(f"robosuite returned no image {key!r}; its observation keys: {sorted(raw)}")

    def _make_specs(self, raw: Mapping[str, np.ndarray]) -> None:
        obs_dim = sum(int(np.size(raw[_ROBOSUITE_KEY.get(key, key)])) for key in self.obs_keys)
        observation = {"observation": Unbounded(shape=(obs_dim,), dtype=torch.float32, device=self.device)}
        for key in self.image_keys:
            observation[key] = Bounded(0, 255, shape=raw[key].shape, dtype=torch.uint8, device=self.device)
        observation["success"] = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(observation, shape=())
        low, high = self._env.action_spec
        self.action_spec = Bounded(
            torch.as_tensor(low, dtype=torch.float32),
            torch.as_tensor(high, dtype=torch.float32),
            shape=(len(low),),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {
                name: Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
                for name in ("done", "terminated", "truncated")
            },
            shape=(),
        )

    @property
    def robosuite_env(self):
        """The wrapped robosuite env."""
        return self._env

    @property
    def raw_observation(self) -> dict[str, np.ndarray]:
        """robosuite's observation dict of the last reset or step."""
        return dict(self._raw_obs)

    # -------------------------------------------------------------- EnvBase
    def _observation(self, raw: Mapping[str, np.ndarray], success: bool) -> dict[str, torch.Tensor]:
        flat = np.concatenate([np.ravel(raw[_ROBOSUITE_KEY.get(key, key)]) for key in self.obs_keys])
        out = {"observation": torch.as_tensor(flat, dtype=torch.float32, device=self.device)}
        for key in self.image_keys:
            out[key] = torch.as_tensor(np.ascontiguousarray(raw[key]), device=self.device)
        out["success"] = torch.tensor([success], device=self.device)
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self._env.reset()
        # robosuite 1.5's reset() computes the observables once, in an order where some read cache
        # entries not written yet (PickPlaceCan's Can_to_robot0_eef_pos/quat come out as zeros); the
        # datasets hold their real values (observations extracted from states), so read them again. A
        # forced update also advances each observable's sampling timer by one model timestep, which would
        # shift every later observation by a substep: the timers are put back.
        observables = self._env._observables.values()
        timers = [obs._time_since_last_sample for obs in observables]
        self._raw_obs = self._env._get_observations(force_update=True)
        for obs, timer in zip(observables, timers):
            obs._time_since_last_sample = timer
        self._num_steps = 0
        false = functools.partial(torch.zeros, 1, dtype=torch.bool, device=self.device)
        done = {"done": false(), "terminated": false(), "truncated": false()}
        return TensorDict({**self._observation(self._raw_obs, False), **done}, batch_size=(), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        expected = self.action_spec.shape
        if action.shape != expected:
            raise ValueError(
                f"action has shape {tuple(action.shape)}; {self.env_name} expects {tuple(expected)} "
                "(OSC_POSE [dx, dy, dz, dax, day, daz] + gripper per arm)"
            )
        self._raw_obs, reward, _, _ = self._env.step(action.detach().cpu().numpy().astype(np.float64))
        self._num_steps += 1
        success = bool(self._env._check_success())
        terminated = success and self.terminate_on_success
        truncated = self._num_steps >= self.max_episode_steps and not terminated
        return TensorDict(
            {
                **self._observation(self._raw_obs, success),
                "reward": torch.tensor([reward], dtype=torch.float32, device=self.device),
                "done": torch.tensor([terminated or truncated], device=self.device),
                "terminated": torch.tensor([terminated], device=self.device),
                "truncated": torch.tensor([truncated], device=self.device),
            },
            batch_size=(),
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        # reseed robosuite's generator in place: the placement sampler and robot resets hold it
        self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state

    def close(self, *, raise_if_closed: bool = True) -> None:
        env = self.__dict__.get("_env")
        if env is not None:
            env.close()
        super().close(raise_if_closed=raise_if_closed)


def _default_limit(env_name: str, env_kwargs: Mapping[str, Any]) -> int:
    """The paper's step limit for a Robomimic task's env, else the kwargs' ``horizon``."""
    task = _TASK_BY_ENV_NAME.get(env_name)
    if task is not None:
        return task.max_episode_steps
    if env_kwargs.get("horizon") is None:
        raise ValueError(f"max_episode_steps is needed for {env_name!r}: env_kwargs has no 'horizon'")
    return int(env_kwargs["horizon"])


def _upgrade_controller(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Turn a robosuite <= 1.4 part-controller config (older robomimic files) into a composite one."""
    kwargs = dict(env_kwargs)
    config = kwargs.get("controller_configs")
    if isinstance(config, Mapping) and "body_parts" not in config and "type" in config:
        from robosuite.controllers.composite.composite_controller_factory import (
            refactor_composite_controller_config,
        )

        robots = kwargs.get("robots", "Panda")
        robot = robots if isinstance(robots, str) else robots[0]
        kwargs["controller_configs"] = refactor_composite_controller_config(dict(config), robot, ["right"])
    return kwargs


def make_robomimic_env(
    task_or_env_args: str | Mapping[str, Any],
    *,
    obs_keys: Sequence[str] | None = None,
    image_keys: Sequence[str] = (),
    max_episode_steps: int | None = None,
    seed: int | None = None,
    num_envs: int = 1,
    parallel: bool = True,
    mp_start_method: str | None = None,
    camera_size: int = 84,
    terminate_on_success: bool = True,
    device: torch.device | str | None = None,
) -> EnvBase:
    """A :class:`RobosuiteEnv` (or ``num_envs`` of them) for a Robomimic task or a dataset's env_args.

    Args:
        task_or_env_args: ``"lift"``, ``"can"``, ``"square"`` or ``"transport"`` (see
            :data:`ROBOMIMIC_TASKS`), or robomimic ``env_args`` (dict or JSON string, e.g.
            ``h5py.File(path)["data"].attrs["env_args"]``): that env is rebuilt with the
            dataset's keywords (rendering and done handling as in :class:`RobosuiteEnv`).
        obs_keys, image_keys, terminate_on_success, device: see :class:`RobosuiteEnv`.
        max_episode_steps: default the paper's limit (lift/can 400, square 500,
            transport 700), else the dataset's ``horizon``.
        seed: builds the env(s) with this seed (``ParallelEnv`` workers with TorchRL's
            seed chain, as ``env.set_seed(seed)`` gives them) and seeds their resets:
            same seed, same initial states. ``None``: random.
        num_envs: more than one gives a ``ParallelEnv`` (``SerialEnv`` if not ``parallel``)
            with batch ``[num_envs]``; ``mp_start_method`` goes to the ``ParallelEnv``
            (TorchRL's default is ``"spawn"``: each worker imports torch and robosuite anew,
            about 10 s here; ``"fork"`` starts in a few seconds).
        camera_size: image height and width for a task name (env_args keep theirs).

    Examples:
        >>> env = make_robomimic_env("lift", max_episode_steps=3, seed=0)
        >>> env.reset()["observation"].shape
        torch.Size([19])
    """
    if isinstance(task_or_env_args, str) and task_or_env_args.lower() in ROBOMIMIC_TASKS:
        env_name = ROBOMIMIC_TASKS[task_or_env_args.lower()].env_name
        env_kwargs = robomimic_env_kwargs(task_or_env_args, images=bool(image_keys), camera_size=camera_size)
    elif isinstance(task_or_env_args, str) and not task_or_env_args.lstrip().startswith("{"):
        raise ValueError(
            f"unknown Robomimic task {task_or_env_args!r}; expected one of {sorted(ROBOMIMIC_TASKS)} "
            "or a dataset's env_args (dict or JSON string)"
        )
    else:
        env_name, env_kwargs = parse_env_args(task_or_env_args)
    if image_keys:
        problem = offscreen_rendering_problem()
        if problem is not None:
            raise RuntimeError(f"camera images {tuple(image_keys)} requested, but {problem}")
    if not (isinstance(num_envs, int) and num_envs >= 1):
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if max_episode_steps is None:
        max_episode_steps = _default_limit(env_name, env_kwargs)
    make = functools.partial(
        RobosuiteEnv,
        env_name,
        env_kwargs,
        obs_keys=obs_keys,
        image_keys=tuple(image_keys),
        max_episode_steps=int(max_episode_steps),
        terminate_on_success=terminate_on_success,
        device=device,
    )
    if num_envs == 1:
        return make(seed=seed)
    seeds = [seed]
    for _ in range(num_envs - 1):
        seeds.append(None if seed is None else seed_generator(seeds[-1]))
    per_worker = [{"seed": worker_seed} for worker_seed in seeds]
    if parallel:
        options = {} if mp_start_method is None else {"mp_start_method": mp_start_method}
        env = ParallelEnv(num_envs, make, create_env_kwargs=per_worker, **options)
    else:
        env = SerialEnv(num_envs, make, create_env_kwargs=per_worker)
    # read by evaluate_chunked_policy without a round trip to the workers
    env.max_episode_steps = int(max_episode_steps)
    return env


# ------------------------------------------------------------------ evaluation
def _max_episode_steps(env: EnvBase) -> int | None:
    """The ``max_episode_steps`` an env carries as a plain attribute (through TransformedEnv).

    Only instance attributes are read: on a ``ParallelEnv`` a missing attribute would be
    dispatched to the workers, and a worker that lacks it dies.
    """
    while True:
        value = vars(env).get("max_episode_steps")
        if value is not None:
            return int(value)
        if isinstance(env, TransformedEnv):
            env = env.base_env
        else:
            return None


def evaluate_chunked_policy(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    num_episodes: int,
    obs_steps: int = 2,
    action_steps: int = 8,
    max_steps: int | None = None,
    seed: int | None = None,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    progress: bool = False,
) -> dict[str, Any]:
    """Success rate of a chunk-predicting policy with receding-horizon execution.

    Every ``action_steps`` steps the policy gets a tensordict of batch ``[n_envs]`` with the
    last ``obs_steps`` observations of each env (``"observation"`` ``[n_envs, obs_steps,
    obs_dim]``, image keys ``[n_envs, obs_steps, H, W, 3]``; oldest first, padded after a
    reset by repeating the first observation) and returns ``"action"`` ``[n_envs, horizon,
    act_dim]`` in env units with ``horizon >= action_steps``; the first ``action_steps``
    actions are executed, then it re-plans. The policy runs under ``torch.no_grad()`` and
    ``set_exploration_type(exploration_type)``.

    ``env`` is one env (batch ``[]``) or a batched env (``ParallelEnv``/``SerialEnv``,
    batch ``[n_envs]``). Each round resets all envs and runs until every env's first
    episode ended (done, or ``max_steps`` steps; default the env's ``max_episode_steps``);
    a finished env is no longer stepped (TorchRL partial steps) and its episode is
    counted once. Rounds repeat until ``num_episodes`` episodes are in; surplus episodes
    of the last round are dropped, so short episodes are not favoured.

    Returns a dict with ``success_rate``, ``episode_successes``, ``return_mean``,
    ``episode_returns``, ``length_mean``, ``episode_lengths``, ``num_episodes``,
    ``num_env_steps``, ``num_policy_calls``, ``wall_time_s``.

    Examples:
        >>> env = make_robomimic_env("lift", max_episode_steps=10)
        >>> def hold(td):  # zero motion, open gripper, 16-step chunks
        ...     action = torch.zeros(*td.batch_size, 16, 7)
        ...     action[..., 6] = -1.0
        ...     return td.set("action", action)
        >>> result = evaluate_chunked_policy(env, hold, num_episodes=2, seed=0)
        >>> result["success_rate"], result["episode_lengths"], result["num_policy_calls"]
        (0.0, [10, 10], 4)
    """
    if not (isinstance(num_episodes, int) and num_episodes >= 1):
        raise ValueError(f"num_episodes must be an int >= 1, got {num_episodes!r}")
    for name, value in (("obs_steps", obs_steps), ("action_steps", action_steps)):
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if env.batch_dims > 1:
        raise ValueError(f"env must have batch size [] or [n_envs], got {tuple(env.batch_size)}")
    if max_steps is None:
        max_steps = _max_episode_steps(env)
        if max_steps is None:
            raise ValueError("max_steps is needed: the env has no max_episode_steps")
    batched = env.batch_dims == 1
    num_envs = env.batch_size[0] if batched else 1
    history_keys = [key for key in env.observation_spec.keys() if key != "success"]
    has_success = "success" in env.observation_spec.keys()
    act_dim = env.action_spec.shape[-1]
    if seed is not None:
        env.set_seed(seed)
    from tqdm.auto import tqdm

    successes: list[bool] = []
    returns: list[float] = []
    lengths: list[int] = []
    num_env_steps = 0
    num_policy_calls = 0
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(exploration_type), tqdm(
        total=num_episodes, desc="evaluating", unit="episode", disable=not progress
    ) as bar:
        for _ in range(math.ceil(num_episodes / num_envs)):
            td = env.reset()
            first = td if batched else td.unsqueeze(0)
            history = {key: torch.stack([first.get(key)] * obs_steps, dim=1) for key in history_keys}
            active = torch.ones(num_envs, dtype=torch.bool)
            success = torch.zeros(num_envs, dtype=torch.bool)
            episode_return = torch.zeros(num_envs, dtype=torch.float64)
            length = torch.zeros(num_envs, dtype=torch.long)
            chunk = None
            for t in range(max_steps):
                if t % action_steps == 0:
                    query = TensorDict(history, batch_size=[num_envs], device=env.device)
                    chunk = policy(query).get("action", None)
                    if chunk is None:
                        raise KeyError("the policy wrote no 'action' entry into the query tensordict "
                                       f"(keys {sorted(map(str, query.keys(True, True)))})")
                    num_policy_calls += 1
                    if chunk.shape[0] != num_envs or chunk.ndim != 3 or chunk.shape[-1] != act_dim:
                        raise ValueError(
                            f"policy returned action of shape {tuple(chunk.shape)}; expected "
                            f"[n_envs={num_envs}, horizon>={action_steps}, act_dim={act_dim}]"
                        )
                    if chunk.shape[1] < action_steps:
                        raise ValueError(
                            f"policy returned a chunk of {chunk.shape[1]} actions, "
                            f"fewer than action_steps={action_steps}"
                        )
                    if chunk.is_floating_point() and not bool(torch.isfinite(chunk).all()):
                        raise ValueError("policy returned NaN or inf actions; the episode would be meaningless "
                                         "(check the observation normalisation and the policy's weights)")
                action = chunk[:, t % action_steps].to(env.device)
                if batched:
                    td.set("action", action)
                    if not active.all():
                        td.set("_step", active.to(env.device))
                else:
                    td.set("action", action[0])
                td = env.step(td)
                step = td.get("next") if batched else td.get("next").unsqueeze(0)
                num_env_steps += int(active.sum())
                length += active.long()
                episode_return += active * step.get("reward").reshape(num_envs, -1).sum(-1).double().cpu()
                if has_success:
                    success |= active & step.get("success").reshape(num_envs).cpu()
                for key in history_keys:
                    history[key] = torch.cat([history[key][:, 1:], step.get(key).unsqueeze(1)], dim=1)
                active &= ~step.get("done").reshape(num_envs).cpu()
                if not active.any():
                    break
                td = step_mdp(td, keep_other=False, exclude_action=True)
                td.pop("_step", None)
            successes += success.tolist()
            returns += episode_return.tolist()
            lengths += length.tolist()
            bar.update(min(num_envs, num_episodes - bar.n))
    successes, returns, lengths = successes[:num_episodes], returns[:num_episodes], lengths[:num_episodes]
    return {
        "num_episodes": num_episodes,
        "success_rate": float(np.mean(successes)) if has_success else None,
        "episode_successes": successes if has_success else None,
        "return_mean": float(np.mean(returns)),
        "episode_returns": returns,
        "length_mean": float(np.mean(lengths)),
        "episode_lengths": lengths,
        "num_env_steps": num_env_steps,
        "num_policy_calls": num_policy_calls,
        "wall_time_s": time.perf_counter() - start,
    }
