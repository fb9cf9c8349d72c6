"""Run-time checks of the MuJoCo bindings the evaluation envs need (docs/method.md, 'Facts about the dependencies').

mujoco 4.x breaks gymnasium-robotics FrankaKitchen (and robosuite 1.5): joint-type enums
no longer compare equal to the numpy ints stored in ``MjModel.jnt_type`` inside a
``in (...)`` test, and ``MjData.qM`` is gone. The ``envs`` extra pins ``mujoco<4``;
these checks turn the resulting deep ``AssertionError`` into a message that says what to
install. Some 3.x releases already have the enum change, so Kitchen is probed directly.
"""
from __future__ import annotations

import warnings

__all__ = ["check_mujoco", "kitchen_incompatibility", "mujoco_version"]

_TESTED = "mujoco>=3.2,<4 (3.3.7 runs FrankaKitchen and robosuite 1.5 unpatched)"


def mujoco_version() -> tuple[int, ...] | None:
    """Installed mujoco version as a tuple of ints, or ``None`` if it is not installed."""
    try:
        import mujoco
    except ImportError:
        return None
    parts = []
    for part in mujoco.__version__.split(".")[:3]:
        digits = "".join(ch for ch in part if ch.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def kitchen_incompatibility() -> str | None:
    """Why FrankaKitchen cannot run with the installed mujoco, or ``None`` if it can.

    Probes the joint-type test of ``gymnasium_robotics.utils.mujoco_utils.get_joint_qpos``
    (``model.jnt_type[i] in (mjJNT_HINGE, mjJNT_SLIDE)``), which fails with mujoco 4.x
    and with some later 3.x releases.
    """
    version = mujoco_version()
    if version is None:
        return "mujoco is not installed (pip install 'torchrl-cdp[envs]')"
    import mujoco
    import numpy as np

    hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
    installed = ".".join(map(str, version))
    if version[0] >= 4 or np.int32(int(hinge)) not in (hinge, slide):
        return (
            f"mujoco {installed} breaks gymnasium-robotics FrankaKitchen: its joint-type "
            "check `model.jnt_type[i] in (mjJNT_HINGE, mjJNT_SLIDE)` fails on numpy ints; "
            "pip install 'mujoco==3.3.7', which runs it unpatched"
        )
    return None


def check_mujoco(env_id: str, entry_point: object = None) -> None:
    """Raise for FrankaKitchen on an incompatible mujoco; warn on mujoco >= 4 for other MuJoCo envs.

    ``entry_point`` (of the env spec) tells MuJoCo envs apart: ``gymnasium.envs.mujoco``
    or ``gymnasium_robotics``.

    Examples:
        >>> check_mujoco("CartPole-v1", "gymnasium.envs.classic_control.cartpole:CartPoleEnv")
    """
    if "kitchen" in env_id.lower():
        problem = kitchen_incompatibility()
        if problem is not None:
            raise RuntimeError(f"cannot make {env_id!r}: {problem}")
        return
    version = mujoco_version()
    uses_mujoco = any(name in str(entry_point) for name in ("mujoco", "gymnasium_robotics"))
    if version is not None and version[0] >= 4 and uses_mujoco:
        warnings.warn(
            f"mujoco {'.'.join(map(str, version))} is installed; {env_id!r} was tested with "
            f"{_TESTED}. mujoco 4.x changed joint-type enums and removed MjData.qM.",
            RuntimeWarning,
            stacklevel=2,
        )
