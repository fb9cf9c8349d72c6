"""Scripted experts for robosuite's Lift, PickPlaceCan and Square: per-demo plans and a phase machine.

The experts are phase machines on privileged state (object pose from the observation, the
end-effector pose from the simulator): approach above the object, descend, close, lift; for
PickPlaceCan also carry over the target bin, lower, release and retreat; for Square
(NutAssemblySquare) grip the square nut by its handle, lift, carry it over the square peg while
turning it so that its hole lines up with the peg, line up at rest, lower it onto the peg,
release and retreat. OSC_POSE scales an action in [-1, 1] to a goal offset of at most 5 cm
(position) and 0.5 rad (axis-angle) from the current end-effector pose in the robot base frame
(robosuite 1.5.2 ``basic.json``, goals updated from the achieved pose), so the position command
is ``3 * error / 0.05`` (OSC covers only part of a goal offset in one 50 ms step) capped at the
demo's speed, and the rotation command the axis-angle error to a gripper pointing down at the
grasp yaw. The can is released near the target quadrant's corner closest to the robot: its
centre is at the edge of the Panda's reach. The square nut goes onto its peg with the handle
towards the robot, for the same reason (with the handle away from the robot the arm straightens
before the nut is down); its hole is aligned closed-loop on the nut's observed pose (position and
yaw) before and while lowering, since it leaves about 7 mm of clearance around the peg. Each
demo draws (recorded in its ``ep_info``):

* a discrete approach mode, balanced over the kept demos: ``direct`` (straight to the hover
  point), ``left`` / ``right`` (through a waypoint beside the object) or ``high`` (up first,
  over, then down); for PickPlaceCan and Square also a carry mode (``direct`` or ``arc``);
* a discrete grasp yaw: ``near`` (the face pair, or for the can the yaw, closest to the start)
  or ``far`` (rotated a quarter turn); for Square the two finger assignments on the handle, the
  ``far`` one turned half a turn, when the wrist's joint range allows it for the whole episode
  (``ep_info["grasp_yaw"]`` records the one used), and where along the handle to grip;
* a speed scale, hover / lift / release heights, Gaussian action noise on the arm dimensions,
  and sometimes a pause of a few steps at a random phase.

A demo counts only if it reaches the task's own success check and holds it for
``SUCCESS_HOLD_STEPS`` steps (the hold robosuite's human-demo collection uses).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

import numpy as np

from torchrl_cdp.envs.robosuite import ROBOMIMIC_TASKS

__all__ = [
    "APPROACH_MODES",
    "CARRY_MODES",
    "GRASP_YAWS",
    "SCRIPTED_TASKS",
    "SUCCESS_HOLD_STEPS",
    "ExpertPlan",
    "ScriptedExpert",
    "collect_scripted_demo",
    "sample_expert_plan",
]

# the Robomimic tasks with a scripted expert: task name -> robosuite env name
SCRIPTED_TASKS: dict[str, str] = {task: ROBOMIMIC_TASKS[task].env_name for task in ("lift", "can", "square")}
# robosuite's collect_human_demonstrations ends a demo after 10 steps of success
SUCCESS_HOLD_STEPS = 10
APPROACH_MODES: tuple[str, ...] = ("direct", "left", "right", "high")
GRASP_YAWS: tuple[str, ...] = ("near", "far")
CARRY_MODES: tuple[str, ...] = ("direct", "arc")
# OSC_POSE output limits of the BASIC config: an action of 1 asks for 5 cm / 0.5 rad
_MAX_DPOS, _MAX_DROT = 0.05, 0.5
# command = gain * error / 5 cm: OSC moves only part of the way in one 50 ms step (kp 150), and
# a gain above 1 removes most of the steady-state sag under load
_POS_GAIN, _ROT_GAIN = 3.0, 1.5
# PickPlaceCan release point, from the target quadrant's corner nearest the robot (m)
_DROP_FROM_CORNER = np.array([0.045, 0.055])
# horizontal distance from the robot base beyond which lift targets are pulled in (m)
_LIFT_REACH = 0.66
# Square: orientation error (rad) allowed before the fingers close on the handle; margin (rad)
# kept from the wrist joint's limits; largest turn to the grasp (rad; beyond, with the wrist near
# its limit, the open fingers often come down on the nut's rim); height of the nut's centre over
# the peg's top while it is carried (m)
_GRASP_ROT_TOLERANCE = 0.1
_WRIST_MARGIN = 0.4
_MAX_GRASP_TURN = 3.0
_NUT_CLEARANCE = 0.04


def _check_task(task: str) -> str:
    if task not in SCRIPTED_TASKS:
        raise ValueError(f"task must be one of {sorted(SCRIPTED_TASKS)}, got {task!r}")
    return task


@dataclass(frozen=True)
class ExpertPlan:
    """The choices one scripted demo makes (stored as the demo's ``ep_info``).

    Attributes:
        approach: how the gripper reaches the hover point, one of ``APPROACH_MODES``.
        grasp_yaw: ``near`` or ``far`` (a quarter turn from the nearest grasp yaw).
        speed: cap on the position action, in (0, 1].
        noise_std: standard deviation of the Gaussian noise on the six arm action dims.
        hover_height: height of the pre-grasp point above the grasp point (m).
        lift_height: how high the object is lifted above its grasp height (m).
        side_offset: lateral offset of the ``left`` / ``right`` waypoint (m).
        yaw_jitter: added to the grasp yaw (rad).
        close_steps: steps the gripper closes (and opens) while holding still.
        pause_phase: index of the phase before which the expert pauses, or -1 for no pause.
        pause_steps: length of that pause.
        carry: ``direct`` or ``arc`` (PickPlaceCan and Square).
        release_height: height of the release point above the target bin floor (PickPlaceCan), or
            of the nut's centre above the table when it is let go on the peg (Square).
        target_offset: (x, y) offset of the release point from its default (PickPlaceCan).
        handle_offset: where along the nut's handle to grip, from the handle's centre towards its
            end (m; Square).
    """

    approach: str
    grasp_yaw: str
    speed: float
    noise_std: float
    hover_height: float
    lift_height: float
    side_offset: float
    yaw_jitter: float
    close_steps: int
    pause_phase: int
    pause_steps: int
    carry: str = "direct"
    release_height: float = 0.12
    target_offset: tuple[float, float] = (0.0, 0.0)
    handle_offset: float = 0.0


def sample_expert_plan(
    task: str, rng: np.random.Generator, *, approach: str | None = None, carry: str | None = None
) -> ExpertPlan:
    """Draw the per-demo choices of the scripted expert for ``task``.

    Examples:
        >>> plan = sample_expert_plan("lift", np.random.default_rng(0), approach="left")
        >>> plan.approach, plan.grasp_yaw in GRASP_YAWS, 0 < plan.speed <= 1
        ('left', True, True)
        >>> sample_expert_plan("square", np.random.default_rng(0), carry="arc").carry
        'arc'
    """
    _check_task(task)
    approach = approach if approach is not None else str(rng.choice(APPROACH_MODES))
    if approach not in APPROACH_MODES:
        raise ValueError(f"approach must be one of {APPROACH_MODES}, got {approach!r}")
    carry = carry if carry is not None else str(rng.choice(CARRY_MODES))
    if carry not in CARRY_MODES:
        raise ValueError(f"carry must be one of {CARRY_MODES}, got {carry!r}")
    num_phases = len(_PHASE_NAMES[task])
    pause = rng.random() < 0.3
    return ExpertPlan(
        approach=approach,
        grasp_yaw=str(rng.choice(GRASP_YAWS)),
        speed=float(rng.uniform(0.5, 1.0)),
        noise_std=float(rng.uniform(0.0, 0.1)),
        hover_height=float(rng.uniform(0.05, 0.12)),
        lift_height=float(rng.uniform(*_LIFT_HEIGHTS[task])),
        side_offset=float(rng.uniform(0.1, 0.16)),
        yaw_jitter=float(rng.uniform(-0.15, 0.15)),
        close_steps=int(rng.integers(8, 14)),
        pause_phase=int(rng.integers(0, num_phases)) if pause else -1,
        pause_steps=int(rng.integers(3, 12)) if pause else 0,
        carry=carry if task != "lift" else "direct",
        release_height=float(rng.uniform(*_RELEASE_HEIGHTS[task])) if task != "lift" else 0.12,
        target_offset=(
            (float(rng.uniform(-0.015, 0.015)), float(rng.uniform(-0.015, 0.02))) if task == "can" else (0.0, 0.0)
        ),
        handle_offset=float(rng.uniform(0.004, 0.012)) if task == "square" else 0.0,
    )


# per task ranges of the plan's lift and release heights (m)
_LIFT_HEIGHTS = {"lift": (0.12, 0.2), "can": (0.14, 0.2), "square": (0.16, 0.22)}
_RELEASE_HEIGHTS = {"can": (0.1, 0.16), "square": (0.025, 0.045)}


@dataclass
class _Phase:
    name: str
    target: Callable[[], np.ndarray]  # end-effector position target (world frame)
    gripper: float  # -1 open, 1 closed
    tolerance: float = 0.01  # position error (m) that ends the phase (inf: min_steps alone)
    min_steps: int = 0
    max_steps: int = 120
    speed: float = 1.0  # multiplies the plan's speed
    # Square only: also needed to end the phase (inf: not checked)
    rot_tolerance: float = np.inf  # orientation error (rad)
    settle: float = np.inf  # end-effector displacement in the last step (m)
    yaw: Callable[[], float] | None = None  # closing yaw target (None: the grasp yaw)
    noise: float = 1.0  # multiplies the plan's noise


_PHASE_NAMES = {
    "lift": ("approach", "hover", "descend", "close", "lift"),
    "can": ("approach", "hover", "descend", "close", "lift", "carry", "lower", "release", "retreat"),
    "square": ("approach", "hover", "descend", "close", "lift", "carry", "align", "lower", "release", "retreat"),
}


def _yaw_from_quat_xyzw(quat: np.ndarray) -> float:
    x, y, z, w = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(angle: float, period: float) -> float:
    """Wrap ``angle`` into [-period / 2, period / 2)."""
    return (angle + period / 2.0) % period - period / 2.0


def _down_orientation(yaw: float) -> np.ndarray:
    # gripper pointing down (site z = -world z), site y along (cos yaw, sin yaw, 0); the fingers
    # close along site x, perpendicular to it (the "yaw" of this module is site y's heading)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, -1.0]])


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector ``w`` with ``R(w) current = target`` (world frame)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(target @ current.T).as_rotvec()


class ScriptedExpert:
    """Phase-machine expert for one episode of ``task`` on a robosuite env.

    Call it with the robosuite observation dict; it returns the 7-D OSC_POSE + gripper action
    (noise included) and sets ``done`` once the last phase has held the task's success for
    ``SUCCESS_HOLD_STEPS`` steps. ``phase`` names the current phase. :func:`collect_scripted_demo`
    runs it for one episode (see its example).
    """

    def __init__(self, task: str, env: Any, plan: ExpertPlan, rng: np.random.Generator) -> None:
        self.task = _check_task(task)
        self.env, self.plan, self.rng = env, plan, rng
        robot = env.robots[0]
        self._site_id = robot.eef_site_id["right"]
        self._object_key = {"lift": "cube", "can": "Can", "square": "SquareNut"}[task]
        self._obs: Mapping[str, Any] = {}
        # choices made during the episode that differ from the plan's (merged into ep_info)
        self.choices: dict[str, Any] = {}
        self.success_steps = 0
        self.done = False
        self._start = self._eef_pos()
        self._start_yaw = self._closing_yaw()
        self._phases = self._build_phases()
        self._index = 0
        self._phase_steps = 0
        self._hold: np.ndarray | None = None  # position held during pauses and gripper phases
        self._pausing = plan.pause_steps if plan.pause_phase == 0 else 0
        self._grasp_yaw: float | None = None
        self._waypoint = 0
        self._prev_eef = self._start
        if task == "square":
            self._yaw = self._start_yaw  # the closing yaw, unwrapped (rotations beyond pi)
            self._init_square()

    # --- state the expert reads
    def _eef_pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self._site_id])

    def _eef_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xmat[self._site_id]).reshape(3, 3)

    def _closing_yaw(self) -> float:
        axis = self._eef_rot()[:, 1]
        return math.atan2(axis[1], axis[0])

    def _object_pos(self) -> np.ndarray:
        return np.array(self._obs[f"{self._object_key}_pos"])

    @property
    def phase(self) -> str:
        return self._phases[min(self._index, len(self._phases) - 1)].name

    def _target_yaw(self) -> float:
        if self._grasp_yaw is None:  # fixed at the first call, from the object's initial pose
            if self.task == "square":
                self._grasp_yaw = self._square_grasp_yaw() + self.plan.yaw_jitter
                return self._grasp_yaw
            if self.task == "lift":
                # a cube is gripped across either face pair: grasp yaws are the cube yaw + k pi/2
                cube_yaw = _yaw_from_quat_xyzw(np.asarray(self._obs["cube_quat"]))
                near = self._start_yaw + _wrap(cube_yaw - self._start_yaw, math.pi / 2)
            else:
                near = self._start_yaw  # a can is round: any yaw grips
            # far: a quarter turn counter-clockwise, which moves the Panda's wrist joint (about
            # 0.8 rad at the start, limits +-2.9) towards the middle of its range; clockwise, the
            # wrist runs into its limit when the base turns towards PickPlaceCan's target bin
            yaw = near if self.plan.grasp_yaw == "near" else near + math.pi / 2
            self._grasp_yaw = yaw + self.plan.yaw_jitter
        return self._grasp_yaw

    def _within_reach(self, target: np.ndarray) -> np.ndarray:
        """``target`` pulled horizontally towards the robot base to at most ``_LIFT_REACH`` from it.

        Lifting at the far corners of PickPlaceCan's bin straightens the arm (elbow at its
        limit), where OSC stops tracking.
        """
        base = np.asarray(self.env.robots[0].base_pos)
        offset = target[:2] - base[:2]
        distance = float(np.linalg.norm(offset))
        if distance <= _LIFT_REACH:
            return target
        return np.array([*(base[:2] + offset * (_LIFT_REACH / distance)), target[2]])

    # --- Square: the nut, its handle, the peg and the wrist's range
    def _init_square(self) -> None:
        env = self.env
        model = env.sim.model
        nut = next(nut for nut in env.nuts if nut.name == self._object_key)
        self._handle_local = np.array(model.site_pos[model.site_name2id(nut.important_sites["handle"])])
        self._peg = np.array(env.sim.data.body_xpos[env.peg1_body_id])
        peg_geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == env.peg1_body_id]
        self._peg_top = float(self._peg[2] + max(model.geom_size[g][2] for g in peg_geoms))
        self._table_z = float(env.table_offset[2])
        robot = env.robots[0]
        low, high = model.jnt_range[robot.joint_indexes[-1]]
        wrist = float(env.sim.data.qpos[robot._ref_joint_pos_indexes[-1]])
        # with the gripper pointing down, the wrist (joint 7) turns against the closing yaw
        self._yaw_range = (wrist - high + _WRIST_MARGIN, wrist - low - _WRIST_MARGIN)
        self._carry_turn = 0.0
        self._nut_goal_yaw: float | None = None
        self._nut_yaw = 0.0

    def _nut_pose(self) -> tuple[np.ndarray, np.ndarray]:
        from scipy.spatial.transform import Rotation

        quat = np.asarray(self._obs[f"{self._object_key}_quat"])  # xyzw
        return self._object_pos(), Rotation.from_quat(quat).as_matrix()

    def _handle_pos(self) -> np.ndarray:
        pos, rot = self._nut_pose()
        return pos + rot @ (self._handle_local + np.array([self.plan.handle_offset, 0.0, 0.0]))

    def _square_grasp_yaw(self) -> float:
        """Closing yaw gripping the handle across, and the turn that later puts it on the peg.

        The fingers close across the handle for a yaw along the nut's x axis, modulo pi. The nut
        goes onto the peg with its handle towards the robot (nut yaw pi); the grasp's total turn
        (grasp, then carry) must stay inside the wrist's range. ``near``: the grasp with the
        smallest turn; ``far``: the other finger assignment, half a turn away, where it fits.
        """
        nut_yaw = _yaw_from_quat_xyzw(np.asarray(self._obs[f"{self._object_key}_quat"]))
        low, high = self._yaw_range
        grasp = _wrap(nut_yaw - self._start_yaw, math.pi)
        turn = _wrap(math.pi - nut_yaw, 2.0 * math.pi)
        options = sorted(
            (abs(grasp + k * math.pi), grasp + k * math.pi, turn + 2.0 * math.pi * m)
            for k in (-1, 0, 1)
            for m in (-1, 0, 1)
            if low <= grasp + k * math.pi <= min(high, _MAX_GRASP_TURN)
            and low <= grasp + k * math.pi + turn + 2.0 * math.pi * m <= high
        ) or [(abs(grasp), grasp, turn)]  # none in range: try the smallest turn anyway
        chosen, used = options[0], "near"
        if self.plan.grasp_yaw == "far":
            others = [option for option in options if abs(option[1] - chosen[1]) > 1.0]
            if others:
                chosen, used = others[0], "far"
        self.choices["grasp_yaw"] = used
        self._carry_turn = chosen[2]
        return self._start_yaw + chosen[1]

    def _nut_turn_left(self) -> float:
        """Turn (rad) still needed to bring the nut to its yaw on the peg, fixed when first asked."""
        nut_yaw = _yaw_from_quat_xyzw(np.asarray(self._obs[f"{self._object_key}_quat"]))
        if self._nut_goal_yaw is None:
            self._nut_yaw = nut_yaw
            goal = nut_yaw + self._carry_turn  # the planned turn, snapped to the handle towards the robot
            self._nut_goal_yaw = math.pi + 2.0 * math.pi * round((goal - math.pi) / (2.0 * math.pi))
        self._nut_yaw += _wrap(nut_yaw - self._nut_yaw, 2.0 * math.pi)
        return self._nut_goal_yaw - self._nut_yaw

    def _eef_for_nut_at(self, point: np.ndarray) -> np.ndarray:
        """End-effector position that puts the gripped nut's centre at ``point`` once it is turned."""
        left = self._nut_turn_left()
        c, s = math.cos(left), math.sin(left)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return point + turn @ (self._eef_pos() - self._object_pos())

    def _square_phases(self, lifted: Callable[[], np.ndarray]) -> list[_Phase]:
        plan = self.plan
        carry = {}

        def nut_over_peg() -> np.ndarray:
            if "z" not in carry:  # fixed when the carry starts: at least _NUT_CLEARANCE over the peg
                carry["z"] = max(float(self._object_pos()[2]), self._peg_top + _NUT_CLEARANCE)
            return np.array([self._peg[0], self._peg[1], carry["z"]])

        def carry_target() -> np.ndarray:
            over = self._eef_for_nut_at(nut_over_peg())
            if plan.carry == "arc" and "via_done" not in carry:
                via = 0.5 * (lifted() + over) + np.array([-0.08, 0.0, 0.02])
                if np.linalg.norm(via - self._eef_pos()) < 0.04:
                    carry["via_done"] = True
                else:
                    return via
            return over

        def aligned_yaw() -> float:
            return self._yaw + self._nut_turn_left()

        def held_yaw() -> float:
            if "yaw" not in carry:  # the yaw the nut was lowered with
                carry["yaw"] = self._yaw
            return carry["yaw"]

        def nut_on_peg() -> np.ndarray:
            return np.array([self._peg[0], self._peg[1], self._table_z + plan.release_height])

        return [
            _Phase("carry", carry_target, 1.0, tolerance=0.02, max_steps=200, yaw=aligned_yaw),
            # the hole leaves about 7 mm around the peg: line up at rest, with little noise
            _Phase("align", lambda: self._eef_for_nut_at(nut_over_peg()), 1.0, tolerance=0.004, max_steps=100,
                   speed=0.5, rot_tolerance=0.05, settle=0.001, yaw=aligned_yaw, noise=0.2),
            _Phase("lower", lambda: self._eef_for_nut_at(nut_on_peg()), 1.0, tolerance=0.006, max_steps=80,
                   speed=0.5, yaw=aligned_yaw, noise=0.2),
            # the Panda's fingers take about 8 steps to let go of the handle
            _Phase("release", lambda: self._hold, -1.0, tolerance=np.inf, min_steps=plan.close_steps + 10,
                   yaw=held_yaw, noise=0.2),
            _Phase("retreat", lambda: self._hold + np.array([0.0, 0.0, 0.1]), -1.0, tolerance=0.02,
                   max_steps=100, yaw=held_yaw),
        ]

    # --- phases
    def _build_phases(self) -> list[_Phase]:
        plan = self.plan
        # grasp height relative to the object's centre: the open fingers reach about 1 cm below
        # the grip site, and would touch the bin floor at a can's centre height
        grasp_dz = {"lift": -0.005, "can": 0.012, "square": 0.002}[self.task]

        def grasp_point() -> np.ndarray:
            if self.task == "square":  # the nut's handle, 2 cm thick
                return self._handle_pos() + np.array([0.0, 0.0, grasp_dz])
            return self._object_pos() + np.array([0.0, 0.0, grasp_dz])

        def hover_point() -> np.ndarray:
            return grasp_point() + np.array([0.0, 0.0, plan.hover_height])

        def approach_waypoints() -> list[np.ndarray]:
            obj = grasp_point()
            if plan.approach == "direct":
                return [hover_point()]
            if plan.approach in ("left", "right"):
                side = 1.0 if plan.approach == "left" else -1.0
                return [obj + np.array([0.0, side * plan.side_offset, plan.hover_height + 0.02]), hover_point()]
            high = max(self._start[2], obj[2] + plan.hover_height) + 0.1
            return [np.array([self._start[0], self._start[1], high]), np.array([obj[0], obj[1], high]), hover_point()]

        def approach_target() -> np.ndarray:
            points = approach_waypoints()
            self._waypoint = min(self._waypoint, len(points) - 1)
            target = points[self._waypoint]
            if self._waypoint < len(points) - 1 and np.linalg.norm(target - self._eef_pos()) < 0.03:
                self._waypoint += 1  # pass through intermediate waypoints without stopping
                target = points[self._waypoint]
            return target

        lift_target = {}

        def lifted() -> np.ndarray:
            if "pos" not in lift_target:  # fixed once the object is gripped
                target = self._eef_pos() + np.array([0.0, 0.0, plan.lift_height])
                lift_target["pos"] = self._within_reach(target)
            return lift_target["pos"]

        # Square: the fingers must be turned across the handle, and come down slowly (OSC lags
        # sideways in a fast descent) and on it: the open fingers clear the nut's rim by a few mm
        square = self.task == "square"
        grasp_rot = _GRASP_ROT_TOLERANCE if square else np.inf
        phases = [
            _Phase("approach", approach_target, -1.0, tolerance=0.02, max_steps=150),
            _Phase("hover", hover_point, -1.0, tolerance=0.01, max_steps=100 if square else 60,
                   rot_tolerance=grasp_rot),
            _Phase("descend", grasp_point, -1.0, tolerance=0.005 if square else 0.008, max_steps=80,
                   speed=0.4 if square else 0.6, rot_tolerance=grasp_rot),
            _Phase("close", lambda: self._hold, 1.0, tolerance=np.inf, min_steps=plan.close_steps),
            _Phase("lift", lifted, 1.0, tolerance=0.02, max_steps=100, speed=0.8),
        ]
        if self.task == "lift":
            return phases
        if self.task == "square":
            return phases + self._square_phases(lifted)
        env = self.env
        # the target quadrant's centre is at the edge of the Panda's reach (0.86 m from the base):
        # release near its corner closest to the robot instead, inside the success region
        centre = env.target_bin_placements[env.object_id]
        corner = centre[:2] - np.asarray(env.bin_size[:2]) / 4.0
        drop = np.array([*(corner + _DROP_FROM_CORNER + np.asarray(plan.target_offset)), centre[2]])
        above = {}

        def carry_target() -> np.ndarray:
            carry_z = max(drop[2] + plan.release_height + 0.08, self._eef_pos()[2])
            if "z" not in above:
                above["z"] = carry_z
            over = np.array([drop[0], drop[1], above["z"]])
            if plan.carry == "arc" and "via_done" not in above:
                # bow towards the robot: the far side of the bins is at the edge of the Panda's reach
                via = 0.5 * (lifted() + over) + np.array([-0.08, 0.0, 0.02])
                if np.linalg.norm(via - self._eef_pos()) < 0.04:
                    above["via_done"] = True
                else:
                    return via
            return over

        phases += [
            _Phase("carry", carry_target, 1.0, tolerance=0.02, max_steps=200),
            _Phase("lower", lambda: drop + np.array([0.0, 0.0, plan.release_height]), 1.0, tolerance=0.015,
                   max_steps=60, speed=0.6),
            _Phase("release", lambda: self._hold, -1.0, tolerance=np.inf, min_steps=plan.close_steps),
            _Phase("retreat", lambda: drop + np.array([0.0, 0.0, plan.release_height + 0.1]), -1.0,
                   tolerance=0.02, max_steps=100),
        ]
        return phases

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        self._obs = obs
        if self._hold is None:
            self._hold = self._eef_pos()
        phase = self._phases[self._index]
        paused = self._pausing > 0
        if self.task == "square":  # track the closing yaw through turns beyond pi
            self._yaw += _wrap(self._closing_yaw() - self._yaw, 2.0 * math.pi)
        if paused:  # hold still, gripper as in the phase before
            self._pausing -= 1
            target, speed = self._hold, 1.0
            gripper = self._phases[self._index - 1].gripper if self._index > 0 else -1.0
        else:
            target, gripper, speed = phase.target(), phase.gripper, phase.speed
        action = np.zeros(7)
        eef = self._eef_pos()
        error = target - eef
        command = _POS_GAIN * error / _MAX_DPOS
        cap = self.plan.speed * speed
        if np.abs(command).max() > cap:  # keep the direction, cap the largest component
            command *= cap / np.abs(command).max()
        action[:3] = command
        yaw = self._target_yaw()
        if self.task == "square":
            yaw = phase.yaw() if phase.yaw is not None else yaw
            # at most 1 rad ahead, so that the shortest rotation to the target turns the intended way
            yaw = self._yaw + float(np.clip(yaw - self._yaw, -1.0, 1.0))
        rot_error = _rotation_error(_down_orientation(yaw), self._eef_rot())
        action[3:6] = np.clip(_ROT_GAIN * rot_error / _MAX_DROT, -0.5, 0.5)
        action[:6] += self.plan.noise_std * phase.noise * self.rng.standard_normal(6)
        action[:6] = np.clip(action[:6], -1.0, 1.0)
        action[6] = gripper
        moved = float(np.linalg.norm(eef - self._prev_eef))
        self._prev_eef = eef
        if not paused:
            self._advance(error, rot_error, moved)
        return action

    def _advance(self, error: np.ndarray, rot_error: np.ndarray, moved: float) -> None:
        phase = self._phases[self._index]
        self._phase_steps += 1
        last = self._index == len(self._phases) - 1
        if last:
            self.success_steps = self.success_steps + 1 if self.env._check_success() else 0
            self.done = self.success_steps >= SUCCESS_HOLD_STEPS
            return
        reached = (
            np.linalg.norm(error) < phase.tolerance
            and self._phase_steps >= phase.min_steps
            and np.linalg.norm(rot_error) < phase.rot_tolerance
            and moved < phase.settle
        )
        if reached or self._phase_steps >= phase.max_steps:
            self._index += 1
            self._phase_steps = 0
            self._hold = self._eef_pos()
            if self.plan.pause_phase == self._index:
                self._pausing = self.plan.pause_steps


# ----------------------------------------------------------------------------- collection


def collect_scripted_demo(
    env: Any, task: str, plan: ExpertPlan, rng: np.random.Generator, *, horizon: int | None = None
) -> dict[str, Any] | None:
    """Run one scripted episode from the env's current (just reset) state.

    Returns ``None`` unless the task's success is reached and held for ``SUCCESS_HOLD_STEPS``
    within ``horizon`` steps (default the task's limit); else a dict with ``states`` (``T + 1``
    flattened sim states: before each action, then the final one), ``actions`` ``[T, 7]``,
    ``rewards`` ``[T]`` (the sparse reward of the state reached), ``dones`` ``[T]`` (robomimic
    done_mode 2: success or last step), ``model_file`` and ``ep_info`` (the plan). Observations
    are not kept: :func:`~torchrl_cdp.experts.replay.observations_from_states` extracts them
    from the states, as robomimic's ``dataset_states_to_obs`` does.

    Examples:
        >>> from torchrl_cdp.envs.robosuite import robomimic_env_args
        >>> from torchrl_cdp.experts.replay import make_robosuite_env
        >>> env = make_robosuite_env(robomimic_env_args("lift"), seed=0)
        >>> _ = env.reset()
        >>> rng = np.random.default_rng(0)
        >>> demo = collect_scripted_demo(env, "lift", sample_expert_plan("lift", rng), rng)
        >>> demo["actions"].shape[1], len(demo["states"]) - len(demo["actions"]), int(demo["dones"][-1])
        (7, 1, 1)
    """
    horizon = ROBOMIMIC_TASKS[_check_task(task)].max_episode_steps if horizon is None else int(horizon)
    # robosuite leaves PickPlaceCan's Can_to_robot0_eef_* at zero in the observation reset returns
    raw = env._get_observations(force_update=True)
    expert = ScriptedExpert(task, env, plan, rng)
    states = [np.array(env.sim.get_state().flatten())]
    actions, rewards, dones = [], [], []
    for _ in range(horizon):
        action = expert(raw)
        raw, reward, _, _ = env.step(action)
        states.append(np.array(env.sim.get_state().flatten()))
        actions.append(action)
        rewards.append(float(reward))
        dones.append(int(expert.done or bool(env._check_success())))
        if expert.done:
            break
    if not expert.done:
        return None
    return {
        "states": np.stack(states),
        "actions": np.asarray(actions, dtype=np.float64),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "dones": np.asarray(dones, dtype=np.int64),
        "model_file": env.sim.model.get_xml(),
        "ep_info": {**asdict(plan), "task": task, **expert.choices},
    }
