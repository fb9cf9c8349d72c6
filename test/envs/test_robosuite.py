"""RobosuiteEnv, make_robomimic_env and evaluate_chunked_policy on real robosuite tasks.

Envs are built once per module (a robosuite build takes a few seconds here); episodes are
short: a scripted pick-and-lift reaches Lift's success in well under 150 steps.
"""
from __future__ import annotations

import doctest
import json
import os
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl._utils import seed_generator
from torchrl.envs.utils import check_env_specs

pytest.importorskip("robosuite")

from torchrl_cdp.envs import robosuite as rs_module  # noqa: E402
from torchrl_cdp.envs.robosuite import (  # noqa: E402
    ROBOMIMIC_IMAGE_KEYS,
    ROBOMIMIC_LOWDIM_KEYS,
    ROBOMIMIC_TASKS,
    RobosuiteEnv,
    _upgrade_controller,
    evaluate_chunked_policy,
    make_robomimic_env,
    offscreen_rendering_problem,
    parse_env_args,
    robomimic_env_args,
    robomimic_env_kwargs,
)

TABLE_Z = 0.8  # Lift's table top; success is the cube centre above TABLE_Z + 0.04
SHORT_LIMIT = 12


def lift_plan(obs: torch.Tensor, horizon: int) -> torch.Tensor:
    """A ``[horizon, 7]`` chunk for Lift from one observation (19-D, Robomimic order).

    Stateless proportional controller: above the cube with the gripper open, descend, close
    in place, lift once the closed fingers hold the cube. Within a chunk it predicts the
    end effector moving a quarter of each commanded delta (what OSC_POSE reaches per step).
    """
    eef, width, cube = obs[0:3], float(obs[7] - obs[8]), obs[9:12]
    if float(torch.linalg.vector_norm(cube - eef)) < 0.02 and width < 0.05:
        target, grip = torch.stack([cube[0], cube[1], torch.tensor(TABLE_Z + 0.2)]), 1.0
    elif float(torch.linalg.vector_norm(cube[:2] - eef[:2])) > 0.01:
        target, grip = cube + torch.tensor([0.0, 0.0, 0.06]), -1.0
    elif float(eef[2] - cube[2]) > 0.01:
        target, grip = cube.clone(), -1.0
    else:
        target, grip = eef.clone(), 1.0
    chunk = torch.zeros(horizon, 7)
    pos = eef.clone()
    for j in range(horizon):
        delta = torch.clamp((target - pos) / 0.05, -1.0, 1.0)  # OSC_POSE: 1 = 5 cm
        chunk[j, :3] = delta
        chunk[j, 6] = grip
        pos = pos + 0.25 * 0.05 * delta
    return chunk


def scripted_chunk_policy(td):
    latest = td["observation"][:, -1]
    return td.set("action", torch.stack([lift_plan(obs, 16) for obs in latest]))


def zero_chunk_policy(td):
    return td.set("action", torch.zeros(*td.batch_size, 16, 7))


@pytest.fixture(scope="module")
def lift_env():
    env = make_robomimic_env("lift", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def short_lift_env():
    """Lift rebuilt from env_args JSON with the same seed as ``lift_env`` and a short limit."""
    env = make_robomimic_env(json.dumps(robomimic_env_args("lift")), seed=0, max_episode_steps=SHORT_LIMIT)
    yield env
    env.close()


# ----------------------------------------------------------------------------- specs and layout
def test_specs_and_shapes(lift_env):
    check_env_specs(lift_env)
    assert lift_env.batch_size == torch.Size([]) and lift_env.batch_locked
    assert lift_env.observation_spec["observation"].shape == (19,)
    assert lift_env.observation_spec["observation"].dtype == torch.float32
    assert lift_env.action_spec.shape == (7,)
    assert torch.equal(lift_env.action_spec.space.low, -torch.ones(7))
    assert torch.equal(lift_env.action_spec.space.high, torch.ones(7))
    td = lift_env.reset()
    assert td["observation"].shape == (19,) and td["observation"].dtype == torch.float32
    assert td["success"].dtype == torch.bool and not td["success"].item()
    td["action"] = torch.zeros(7)
    step = lift_env.step(td)["next"]
    assert step["reward"].shape == (1,) and step["reward"].dtype == torch.float32
    for key in ("done", "terminated", "truncated", "success"):
        assert step[key].shape == (1,) and step[key].dtype == torch.bool and not step[key].item()


def test_observation_is_the_robosuite_concatenation(lift_env):
    td = lift_env.reset()
    td["action"] = torch.tensor([0.3, -0.2, 0.1, 0.0, 0.0, 0.0, -1.0])
    obs = lift_env.step(td)["next", "observation"]
    # robosuite's own current observation dict, in the Robomimic key order
    raw = lift_env.robosuite_env._get_observations()
    robosuite_keys = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object-state")
    expected = np.concatenate([raw[key] for key in robosuite_keys])
    torch.testing.assert_close(obs, torch.as_tensor(expected, dtype=torch.float32))
    # and the slices are what the simulator says: grip site and cube body positions
    sim, task = lift_env.robosuite_env.sim, lift_env.robosuite_env
    eef_site = task.robots[0].eef_site_id["right"]
    torch.testing.assert_close(obs[0:3], torch.as_tensor(sim.data.site_xpos[eef_site], dtype=torch.float32))
    torch.testing.assert_close(obs[9:12], torch.as_tensor(sim.data.body_xpos[task.cube_body_id], dtype=torch.float32))


@pytest.mark.parametrize(
    "task, obs_dim, object_dim, act_dim",
    [("can", 23, 14, 7), ("square", 23, 14, 7), ("transport", 59, 41, 14)],  # docs/method.md, 'Baseline settings'
)
def test_task_observation_dims(task, obs_dim, object_dim, act_dim):
    env = make_robomimic_env(task, seed=0)
    try:
        assert env.observation_spec["observation"].shape == (obs_dim,)
        assert env.robosuite_env.observation_spec()["object-state"].shape == (object_dim,)
        assert env.action_spec.shape == (act_dim,)
        assert env.max_episode_steps == ROBOMIMIC_TASKS[task].max_episode_steps
        td = env.reset()
        td["action"] = torch.zeros(act_dim)
        assert env.step(td)["next", "observation"].shape == (obs_dim,)
    finally:
        env.close()


def test_can_reset_observation_holds_the_relative_pose():
    # robosuite's reset() returns Can_to_robot0_eef_pos/quat as zeros before their first update; the
    # datasets (and robomimic) hold the real values, so the env re-reads the observables after a reset
    env = make_robomimic_env("can", seed=0)
    try:
        obs = env.reset()["observation"]
        object_state = obs[9:]  # eef pos 3 + quat 4 + gripper 2, then the object: relative pose first
        assert object_state[:7].abs().sum() > 0.1
        raw = env.robosuite_env._get_observations(force_update=True)
        torch.testing.assert_close(object_state, torch.as_tensor(raw["object-state"], dtype=torch.float32))
    finally:
        env.close()


def test_obs_key_order_follows_the_argument(lift_env):
    keys = ("robot0_gripper_qpos", "robot0_eef_pos")
    env = RobosuiteEnv("Lift", obs_keys=keys, max_episode_steps=5, seed=0)
    try:
        obs = env.reset()["observation"]
        raw = env.raw_observation
        assert obs.shape == (5,)
        torch.testing.assert_close(obs, torch.as_tensor(np.concatenate([raw[k] for k in keys]), dtype=torch.float32))
    finally:
        env.close()


# ------------------------------------------------------------------------------------- seeding
def test_same_seed_same_initial_state(lift_env, short_lift_env):
    lift_env.set_seed(7)
    first = lift_env.reset()["observation"]
    unseeded_next = lift_env.reset()["observation"]
    lift_env.set_seed(7)
    again = lift_env.reset()["observation"]
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert not torch.equal(first[9:12], unseeded_next[9:12]), "a new reset must place the cube anew"
    # another env built with the same seed (here from env_args JSON) starts identically
    short_lift_env.set_seed(7)
    torch.testing.assert_close(short_lift_env.reset()["observation"], first, rtol=0, atol=0)
    lift_env.set_seed(8)
    assert not torch.equal(lift_env.reset()["observation"][9:12], first[9:12])


def test_same_actions_same_trajectory(lift_env, short_lift_env):
    actions = torch.rand(6, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    trajectories = []
    for env in (lift_env, short_lift_env):
        env.set_seed(3)
        td = env.reset()
        observations = []
        for action in actions:
            td["action"] = action
            td = env.step(td)["next"]
            observations.append(td["observation"])
        trajectories.append(torch.stack(observations))
    torch.testing.assert_close(trajectories[0], trajectories[1], rtol=0, atol=0)


# ------------------------------------------------------------------------- success, truncation
def test_scripted_episode_succeeds_and_terminates(lift_env):
    lift_env.set_seed(0)
    td = lift_env.reset()
    for t in range(250):
        td["action"] = lift_plan(td["observation"], 1)[0]
        td = lift_env.step(td)["next"]
        if td["done"].item():
            break
    assert td["success"].item(), f"no success in {t + 1} steps"
    assert td["terminated"].item() and not td["truncated"].item()
    assert td["reward"].item() == 1.0
    cube_z = lift_env.robosuite_env.sim.data.body_xpos[lift_env.robosuite_env.cube_body_id][2]
    assert cube_z > TABLE_Z + 0.04 and lift_env.robosuite_env._check_success()


def test_do_nothing_never_succeeds_and_truncates(short_lift_env):
    short_lift_env.set_seed(0)
    rollout = short_lift_env.rollout(3 * SHORT_LIMIT, lambda td: td.set("action", torch.zeros(7)))
    assert rollout.shape == (SHORT_LIMIT,)
    assert not rollout["next", "success"].any() and not rollout["next", "terminated"].any()
    assert rollout["next", "truncated"][-1].item() and rollout["next", "done"][-1].item()
    assert not rollout["next", "done"][:-1].any()
    assert rollout["next", "reward"].sum().item() == 0.0


def test_wrong_action_shape(lift_env):
    td = lift_env.reset()
    td["action"] = torch.zeros(6)
    with pytest.raises(ValueError, match=r"action has shape \(6,\); Lift expects \(7,\)"):
        lift_env.step(td)


# ------------------------------------------------------------------------------------ env_args
def test_env_args_json_round_trip(short_lift_env):
    args = robomimic_env_args("lift")
    assert json.loads(json.dumps(args)) == args
    env_name, kwargs = parse_env_args(json.dumps(args))
    assert env_name == "Lift" and kwargs == args["env_kwargs"]
    assert short_lift_env.env_name == "Lift" and short_lift_env.max_episode_steps == SHORT_LIMIT
    used = short_lift_env.env_kwargs
    for key, value in args["env_kwargs"].items():
        if key != "horizon":  # the wrapper sets robosuite's horizon to its own limit
            assert used[key] == value, key
    assert short_lift_env.robosuite_env.control_freq == 20 and not short_lift_env.robosuite_env.reward_shaping


def test_task_defaults_match_the_paper():
    limits = {name: task.max_episode_steps for name, task in ROBOMIMIC_TASKS.items()}
    assert limits == {"lift": 400, "can": 400, "square": 500, "transport": 700}
    kwargs = robomimic_env_kwargs("transport")
    assert kwargs["robots"] == ["Panda", "Panda"] and kwargs["horizon"] == 700
    assert robomimic_env_kwargs("square", horizon=50)["horizon"] == 50


def test_old_controller_config_is_upgraded():
    old = {"type": "OSC_POSE", "input_max": 1, "input_min": -1, "output_max": [0.05] * 3 + [0.5] * 3,
           "output_min": [-0.05] * 3 + [-0.5] * 3, "kp": 150, "damping_ratio": 1, "impedance_mode": "fixed",
           "control_delta": True, "uncouple_pos_ori": True}
    kwargs = _upgrade_controller({"robots": ["Panda"], "controller_configs": old})
    config = kwargs["controller_configs"]
    assert config["type"] == "BASIC" and config["body_parts"]["right"]["type"] == "OSC_POSE"
    assert config["body_parts"]["right"]["gripper"] == {"type": "GRIP"}


@pytest.mark.parametrize(
    "env_args, match",
    [
        ('{"env_kwargs": {}}', r"lacks \['env_name'\]"),
        ('{"env_name": "Lift", "type": 2, "env_kwargs": {}}', "only robosuite envs"),
        ("{not json", "not valid JSON"),
    ],
)
def test_bad_env_args(env_args, match):
    with pytest.raises(ValueError, match=match):
        parse_env_args(env_args)


def test_unknown_task():
    with pytest.raises(ValueError, match=r"unknown Robomimic task 'stack'; expected one of \['can', 'lift'"):
        make_robomimic_env("stack")


def test_unknown_obs_key_lists_available():
    match = r"unknown observation key 'cube_velocity'.*available low-dim keys: \[.*'cube_pos'"
    with pytest.raises(ValueError, match=match):
        RobosuiteEnv("Lift", obs_keys=("robot0_eef_pos", "cube_velocity"), max_episode_steps=5)


def test_image_key_in_obs_keys():
    with pytest.raises(ValueError, match="is an image; pass it in image_keys"):
        RobosuiteEnv("Lift", obs_keys=("agentview_image",), max_episode_steps=5)


# ---------------------------------------------------------------------------------- evaluation
def test_evaluate_scripted_policy_succeeds(lift_env):
    result = evaluate_chunked_policy(lift_env, scripted_chunk_policy, num_episodes=2, seed=0, max_steps=250)
    assert result["success_rate"] == 1.0 and result["episode_successes"] == [True, True]
    assert result["episode_returns"] == [1.0, 1.0]
    assert all(0 < length < 250 for length in result["episode_lengths"])
    assert result["num_env_steps"] == sum(result["episode_lengths"])
    # 16-step chunks, 8 executed per plan
    assert result["num_policy_calls"] == sum(-(-length // 8) for length in result["episode_lengths"])


def test_evaluate_zero_policy_fails(lift_env):
    result = evaluate_chunked_policy(lift_env, zero_chunk_policy, num_episodes=2, seed=0, max_steps=20, action_steps=5)
    assert result["success_rate"] == 0.0 and result["return_mean"] == 0.0
    assert result["episode_lengths"] == [20, 20] and result["num_policy_calls"] == 8


def test_evaluate_observation_history(lift_env):
    seen = []

    def recording_policy(td):
        seen.append(td["observation"].clone())
        return zero_chunk_policy(td)

    lift_env.set_seed(1)
    first = lift_env.reset()["observation"]
    evaluate_chunked_policy(
        lift_env, recording_policy, num_episodes=1, obs_steps=3, action_steps=4, max_steps=9, seed=1
    )
    assert [tuple(obs.shape) for obs in seen] == [(1, 3, 19)] * 3
    # padded at reset by repeating the first observation, oldest first afterwards
    torch.testing.assert_close(seen[0][0], first.expand(3, 19), rtol=0, atol=0)
    assert not torch.equal(seen[1][0, 0], seen[1][0, 2])


def test_evaluate_bad_chunk(lift_env):
    with pytest.raises(ValueError, match=r"fewer than action_steps=8"):
        evaluate_chunked_policy(lift_env, lambda td: td.set("action", torch.zeros(1, 4, 7)), num_episodes=1)
    with pytest.raises(ValueError, match=r"expected \[n_envs=1, horizon>=8, act_dim=7\]"):
        evaluate_chunked_policy(lift_env, lambda td: td.set("action", torch.zeros(1, 16, 6)), num_episodes=1)


def test_parallel_env_evaluation(lift_env):
    # fork: spawned workers re-import torch and robosuite (about 20 s on this machine's 2 cores)
    env = make_robomimic_env("lift", num_envs=2, seed=0, max_episode_steps=250, mp_start_method="fork")
    worker_1 = make_robomimic_env("lift", seed=seed_generator(0))
    try:
        pickle.dumps(env.create_env_fn)  # what the default spawn start method needs
        check_env_specs(env)
        # worker 0 is built and seeded like lift_env (seed 0), worker 1 with TorchRL's next seed
        env.set_seed(0)
        start = env.reset()["observation"]
        lift_env.set_seed(0)
        worker_1.set_seed(seed_generator(0))
        expected = torch.stack([lift_env.reset()["observation"], worker_1.reset()["observation"]])
        torch.testing.assert_close(start, expected, rtol=0, atol=0)
        result = evaluate_chunked_policy(env, scripted_chunk_policy, num_episodes=2, seed=0)
    finally:
        env.close()
        worker_1.close()
    assert result["success_rate"] == 1.0 and len(result["episode_lengths"]) == 2
    assert result["episode_lengths"][0] != result["episode_lengths"][1]  # they end at different steps
    # the env that finishes first stops counting (and is no longer stepped)
    assert result["num_env_steps"] == sum(result["episode_lengths"])


# -------------------------------------------------------------------------------------- images
@pytest.fixture(scope="module")
def image_env():
    problem = offscreen_rendering_problem()
    if problem is not None:
        pytest.skip(problem)
    env = make_robomimic_env("lift", image_keys=ROBOMIMIC_IMAGE_KEYS, seed=0, max_episode_steps=3)
    yield env
    env.close()


def test_images(image_env):
    check_env_specs(image_env)
    td = image_env.reset()
    raw = image_env.raw_observation
    for key in ROBOMIMIC_IMAGE_KEYS:
        assert image_env.observation_spec[key].shape == (84, 84, 3)
        assert td[key].dtype == torch.uint8 and td[key].shape == (84, 84, 3)
        assert torch.equal(td[key], torch.as_tensor(raw[key]))
        assert td[key].float().std() > 1.0, f"{key} is blank"
    assert image_env.env_kwargs["camera_names"] == ["agentview", "robot0_eye_in_hand"]
    assert td["observation"].shape == (19,)


def test_evaluate_with_images(image_env):
    shapes = []

    def policy(td):
        shapes.append({key: tuple(td[key].shape) for key in ("observation", *ROBOMIMIC_IMAGE_KEYS)})
        return zero_chunk_policy(td)

    result = evaluate_chunked_policy(image_env, policy, num_episodes=1, obs_steps=2, action_steps=2)
    assert result["episode_lengths"] == [3]
    image_shape = (1, 2, 84, 84, 3)  # [n_envs, obs_steps, H, W, 3]
    assert shapes[0] == {
        "observation": (1, 2, 19), "agentview_image": image_shape, "robot0_eye_in_hand_image": image_shape
    }


def test_rendering_problem_is_explained(monkeypatch):
    if os.environ.get("DISPLAY"):
        pytest.skip("an X display is set: GLX may work")
    monkeypatch.setenv("MUJOCO_GL", "glx")  # GLX without an X server cannot render
    problem = offscreen_rendering_problem.__wrapped__()
    assert problem is not None and "MUJOCO_GL=glx" in problem and "apt-get install libegl1" in problem


def test_images_without_rendering_raise(monkeypatch):
    monkeypatch.setattr(rs_module, "offscreen_rendering_problem", lambda: "no GL library here")
    with pytest.raises(RuntimeError, match=r"camera images \('agentview_image',\) requested, but no GL library here"):
        make_robomimic_env("lift", image_keys=("agentview_image",))


def test_docstring_examples(tmp_path, monkeypatch):
    result = doctest.testmod(rs_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
