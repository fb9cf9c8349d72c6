"""Scripted robosuite demos in Robomimic HDF5: layout, replay, variety, reuse, CLI, bad input.

Lift carries most checks; PickPlaceCan and Square (NutAssemblySquare) get one small file each:
Square's, made through the CLI, is also checked against the TorchRL env wrapper that evaluates it.
"""
from __future__ import annotations

import contextlib
import doctest
import io
import json
import tempfile

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
robosuite = pytest.importorskip("robosuite")

from torchrl_cdp.envs.robosuite import robomimic_env_args  # noqa: E402
from torchrl_cdp.experts import datasets, generate, replay, robosuite_experts, writer  # noqa: E402
from torchrl_cdp.experts import (  # noqa: E402
    APPROACH_MODES,
    CARRY_MODES,
    GENERATION_ATTR,
    GRASP_YAWS,
    check_offscreen_rendering,
    ensure_robomimic_dataset,
    generate_robomimic_dataset,
    make_robosuite_env,
    observations_from_states,
    robomimic_dataset_path,
    sample_expert_plan,
    write_robomimic_hdf5,
)

generate_main = generate.main

NUM_DEMOS = 3
LOWDIM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
# robomimic's EnvRobosuite.get_observation on robosuite 1.5.2: "object" plus every robot0_* key
ROBOT_KEYS = {
    "robot0_eef_pos", "robot0_eef_quat", "robot0_eef_quat_site", "robot0_gripper_qpos", "robot0_gripper_qvel",
    "robot0_joint_acc", "robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_joint_vel",
}
OBS_SHAPES = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,), "robot0_joint_pos": (7,)}
SQUARE_DEMOS = 2


@pytest.fixture(scope="module")
def lift_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("robomimic")
    return generate_robomimic_dataset("lift", NUM_DEMOS, root=root, seed=0, progress=False)


def _rebuild(env_args_json: str, model_file: str):
    """The env a robomimic user would build from the file: robosuite.make(**env_args), then the model."""
    env_args = json.loads(env_args_json)
    env = robosuite.make(env_args["env_name"], **env_args["env_kwargs"])
    env.reset()
    env.reset_from_xml_string(env.edit_model_xml(model_file))
    env.sim.reset()
    return env


def _demos(f):
    return [f[f"data/demo_{i}"] for i in range(len(f["data"]))]


def test_robomimic_layout(lift_file):
    with h5py.File(lift_file, "r") as f:
        assert set(f) == {"data", "mask"}
        data = f["data"]
        assert sorted(data) == [f"demo_{i}" for i in range(NUM_DEMOS)]
        env_args = json.loads(data.attrs["env_args"])
        assert set(env_args) == {"env_name", "type", "env_kwargs", "env_version"}
        assert (env_args["env_name"], env_args["type"], env_args["env_version"]) == ("Lift", 1, robosuite.__version__)
        expected_kwargs = dict(
            robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
            camera_names=["agentview", "robot0_eye_in_hand"], camera_heights=84, camera_widths=84,
            reward_shaping=False, control_freq=20, horizon=400, ignore_done=True, hard_reset=False,
            controller_configs=robosuite.load_composite_controller_config(controller="BASIC"),
        )
        assert env_args["env_kwargs"] == expected_kwargs
        generation = json.loads(data.attrs[GENERATION_ATTR])
        assert generation["num_demos"] == NUM_DEMOS and generation["attempts"] >= NUM_DEMOS
        assert generation["success_rate"] == pytest.approx(NUM_DEMOS / generation["attempts"])
        total = 0
        for demo in _demos(f):
            steps = int(demo.attrs["num_samples"])
            total += steps
            assert demo.attrs["model_file"].startswith("<mujoco")
            assert json.loads(demo.attrs["ep_info"])["approach"] in APPROACH_MODES
            assert sorted(demo) == ["actions", "dones", "next_obs", "obs", "rewards", "states"]
            actions = demo["actions"][()]
            assert actions.shape == (steps, 7) and actions.dtype == np.float64
            assert np.abs(actions).max() <= 1.0
            assert demo["rewards"].shape == (steps,) and demo["rewards"].dtype == np.float64
            assert demo["dones"].shape == (steps,) and demo["dones"].dtype == np.int64
            assert demo["states"].shape == (steps, 32) and demo["states"].dtype == np.float64
            # sparse reward r(s') and robomimic done_mode 2: both 1 at the end (success), dones only 0/1
            assert demo["rewards"][-1] == 1.0 and demo["dones"][-1] == 1
            np.testing.assert_array_equal(demo["dones"][()] == 1, demo["rewards"][()] > 0)
            for group in ("obs", "next_obs"):
                assert set(demo[group]) == ROBOT_KEYS | {"object"}
                assert demo[f"{group}/object"].shape == (steps, 10)
                for key, shape in OBS_SHAPES.items():
                    assert demo[f"{group}/{key}"].shape == (steps, *shape)
                    assert demo[f"{group}/{key}"].dtype == np.float64
            for key in demo["obs"]:  # next_obs is obs shifted by one step
                np.testing.assert_array_equal(demo[f"next_obs/{key}"][:-1], demo[f"obs/{key}"][1:])
            assert sum(demo[f"obs/{key}"].shape[1] for key in LOWDIM_KEYS) == 19  # docs/method.md, 'Baseline settings': lift obs dim 19
        assert data.attrs["total"] == total
        train, valid = f["mask/train"][()], f["mask/valid"][()]
        assert train.dtype.kind == "S" and valid.dtype.kind == "S"
        names = [name.decode() for name in np.concatenate([train, valid])]
        assert sorted(names) == sorted(data) and len(valid) == 1  # 10% of 3, at least one


def test_states_rebuild_recorded_observations(lift_file):
    with h5py.File(lift_file, "r") as f:
        demo = f["data/demo_0"]
        env = _rebuild(f["data"].attrs["env_args"], demo.attrs["model_file"])
        for t, state in enumerate(demo["states"][()]):
            env.sim.set_state_from_flattened(state)
            env.sim.forward()
            obs = replay.robomimic_observation(env._get_observations(force_update=True))
            assert set(obs) == set(demo["obs"])
            for key, value in obs.items():
                # qacc depends on the solver's warm start, which the flattened state does not hold
                atol = 1e-3 if key == "robot0_joint_acc" else 1e-6
                np.testing.assert_allclose(value, demo[f"obs/{key}"][t], atol=atol, err_msg=f"{key} at step {t}")
        env.close()


def test_every_demo_replays_to_success(lift_file):
    with h5py.File(lift_file, "r") as f:
        env = _rebuild(f["data"].attrs["env_args"], f["data/demo_0"].attrs["model_file"])
        for demo in _demos(f):
            env.sim.set_state_from_flattened(demo["states"][0])
            env.sim.forward()
            assert not env._check_success()
            for action in demo["actions"][()]:
                obs, *_ = env.step(action)
            # open-loop replay drifts a little (controller warm start, contacts), not out of success
            assert env._check_success()
            np.testing.assert_allclose(obs["robot0_eef_pos"], demo["next_obs/robot0_eef_pos"][-1], atol=0.03)
            np.testing.assert_allclose(obs["cube_pos"], demo["next_obs/object"][-1, :3], atol=0.03)
        env.close()


def test_demos_differ_in_approach_mode(lift_file):
    with h5py.File(lift_file, "r") as f:
        modes, speeds = [], []
        for demo in _demos(f):
            info = json.loads(demo.attrs["ep_info"])
            modes.append(info["approach"])
            speeds.append(info["speed"])
            eef, start_cube = demo["obs/robot0_eef_pos"][()], demo["obs/object"][0, :3]
            lateral = eef[:, 1] - start_cube[1]
            # each discrete mode leaves its mark on the end-effector path
            if info["approach"] == "left":
                assert lateral.max() > 0.065
            elif info["approach"] == "right":
                assert lateral.min() < -0.065
            elif info["approach"] == "high":
                assert eef[:, 2].max() > eef[0, 2] + 0.05
            else:  # direct: stays between the start and the cube sideways, never climbs
                low, high = sorted([eef[0, 1], start_cube[1]])
                assert low - 0.045 < eef[:, 1].min() and eef[:, 1].max() < high + 0.045
                assert eef[:, 2].max() < eef[0, 2] + 0.03
    assert len(set(modes)) == NUM_DEMOS  # balanced over the kept demos
    assert len(set(speeds)) == NUM_DEMOS


def test_plan_sampling_covers_modes_and_is_seeded():
    plans = [sample_expert_plan("can", np.random.default_rng(seed)) for seed in range(64)]
    assert {plan.approach for plan in plans} == set(APPROACH_MODES)
    assert {plan.grasp_yaw for plan in plans} == {"near", "far"} and {plan.carry for plan in plans} == {"direct", "arc"}
    assert any(plan.pause_steps > 0 for plan in plans) and any(plan.pause_steps == 0 for plan in plans)
    assert sample_expert_plan("can", np.random.default_rng(3)) == plans[3]


def test_can_demo_succeeds_and_replays(tmp_path):
    path = generate_robomimic_dataset("can", 1, root=tmp_path, seed=0, progress=False)
    with h5py.File(path, "r") as f:
        demo = f["data/demo_0"]
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "PickPlaceCan"
        assert sum(demo[f"obs/{key}"].shape[1] for key in LOWDIM_KEYS) == 23  # docs/method.md, 'Baseline settings': can obs dim 23
        assert demo["rewards"][-1] == 1.0 and demo["dones"][-1] == 1
        # the first observation is complete: robosuite's reset observation has zeros in Can_to_robot0_eef_*
        assert np.abs(demo["obs/object"][0]).min() < np.abs(demo["obs/object"][0]).max()
        assert np.linalg.norm(demo["obs/object"][0, :3]) > 0.05
        env = _rebuild(f["data"].attrs["env_args"], demo.attrs["model_file"])
        env.sim.set_state_from_flattened(demo["states"][0])
        env.sim.forward()
        for action in demo["actions"][()]:
            env.step(action)
        assert env._check_success()
        env.close()


@pytest.fixture(scope="module")
def square_cli(tmp_path_factory):
    """Two Square demos generated through the CLI (about 5 s): (file, printed message)."""
    root = tmp_path_factory.mktemp("robomimic_square")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        argv = ["robomimic", "--task", "square", "--demos", str(SQUARE_DEMOS), "--root", str(root)]
        assert generate_main(argv) == 0
    return robomimic_dataset_path("square", SQUARE_DEMOS, root=root), out.getvalue()


@pytest.fixture
def square_file(square_cli):
    return square_cli[0]


def test_square_cli_message(square_cli):
    path, message = square_cli
    assert f"square: {SQUARE_DEMOS} demos" in message and "(generated" in message and str(path) in message


def test_square_layout(square_file):
    with h5py.File(square_file, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert (env_args["env_name"], env_args["type"]) == ("NutAssemblySquare", 1)
        assert env_args["env_kwargs"] == robomimic_env_args("square")["env_kwargs"]
        assert env_args["env_kwargs"]["horizon"] == 500  # the paper's Square limit
        generation = json.loads(f["data"].attrs[GENERATION_ATTR])
        assert generation["task"] == "square" and generation["num_demos"] == SQUARE_DEMOS
        approaches = set()
        for demo in _demos(f):
            steps = int(demo.attrs["num_samples"])
            assert steps < 500
            info = json.loads(demo.attrs["ep_info"])
            assert info["task"] == "square" and info["grasp_yaw"] in GRASP_YAWS and info["carry"] in CARRY_MODES
            approaches.add(info["approach"])
            actions = demo["actions"][()]
            assert actions.shape == (steps, 7) and np.abs(actions).max() <= 1.0
            assert demo["rewards"][-1] == 1.0 and demo["dones"][-1] == 1
            np.testing.assert_array_equal(demo["dones"][()] == 1, demo["rewards"][()] > 0)
            for group in ("obs", "next_obs"):
                assert set(demo[group]) == ROBOT_KEYS | {"object"}
                # robomimic's Square "object": nut-to-eef pos and quat, nut pos and quat
                assert demo[f"{group}/object"].shape == (steps, 14)
            for key in demo["obs"]:
                np.testing.assert_array_equal(demo[f"next_obs/{key}"][:-1], demo[f"obs/{key}"][1:])
            assert sum(demo[f"obs/{key}"].shape[1] for key in LOWDIM_KEYS) == 23
            # the gripper ends open (released the nut) and away from the nut
            nut, eef = demo["next_obs/object"][-1, 7:10], demo["next_obs/robot0_eef_pos"][-1]
            assert np.linalg.norm(nut - eef) > 0.0425
        assert len(approaches) == SQUARE_DEMOS  # balanced approach modes
        assert not np.array_equal(f["data/demo_0/actions"][:20], f["data/demo_1/actions"][:20])


def test_square_every_demo_succeeds_on_replay(square_file):
    with h5py.File(square_file, "r") as f:
        env = _rebuild(f["data"].attrs["env_args"], f["data/demo_0"].attrs["model_file"])
        peg = env.sim.data.body_xpos[env.peg1_body_id]
        for demo in _demos(f):
            states = demo["states"][()]
            env.sim.set_state_from_flattened(states[-1])  # within the success hold
            env.sim.forward()
            assert env._check_success()
            env.sim.set_state_from_flattened(states[0])
            env.sim.forward()
            assert not env._check_success()
            for action in demo["actions"][()]:
                obs, *_ = env.step(action)
            assert env._check_success()  # the nut is around the square peg, the gripper away
            np.testing.assert_allclose(obs["SquareNut_pos"][:2], peg[:2], atol=0.03)
            np.testing.assert_allclose(obs["SquareNut_pos"], demo["next_obs/object"][-1, 7:10], atol=0.01)
        env.close()


def test_square_observations_match_the_env_wrapper(square_file):
    """The evaluation env (built from the file's env_args) sees what the file holds, at reset and on replay."""
    import torch
    from torchrl.envs.utils import step_mdp

    from torchrl_cdp.envs.robosuite import ROBOMIMIC_LOWDIM_KEYS, make_robomimic_env

    with h5py.File(square_file, "r") as f:
        env = make_robomimic_env(f["data"].attrs["env_args"], seed=0)
        assert env.observation_spec["observation"].shape == (23,)
        demo = f["data/demo_0"]
        obs = np.concatenate([demo[f"obs/{key}"][()] for key in ROBOMIMIC_LOWDIM_KEYS], axis=-1)
        next_obs = np.concatenate([demo[f"next_obs/{key}"][()] for key in ROBOMIMIC_LOWDIM_KEYS], axis=-1)
        # the generator reset robosuite's generator to (seed, attempt): the wrapper's reset starts there too
        replay._seed_env(env.robosuite_env, [0, json.loads(demo.attrs["ep_info"])["attempt"]])
        td = env.reset()
        np.testing.assert_array_equal(env.robosuite_env.sim.get_state().flatten(), demo["states"][0])
        # exact, the nut-to-eef pose included (robosuite's reset observation leaves it stale)
        np.testing.assert_allclose(td["observation"].numpy(), obs[0], rtol=0, atol=1e-6)
        first_done = int(np.argmax(demo["dones"][()]))
        for t, action in enumerate(demo["actions"][: first_done + 1]):
            td["action"] = torch.as_tensor(action, dtype=torch.float32)
            td = env.step(td)
            # positions (eef, nut) track the file; states give the substep-exact pose, a rollout the
            # pose one substep earlier, and the wrapper's actions are float32
            np.testing.assert_allclose(td["next", "observation"][:3].numpy(), next_obs[t, :3], atol=2e-3)
            np.testing.assert_allclose(td["next", "observation"][16:19].numpy(), next_obs[t, 16:19], atol=2e-3)
            assert td["next", "success"].item() == (t == first_done)  # success first at the file's first done
            td = step_mdp(td)
        assert td["terminated"].item()
        env.close()


def test_square_plans():
    plans = [sample_expert_plan("square", np.random.default_rng(seed)) for seed in range(64)]
    assert {plan.carry for plan in plans} == set(CARRY_MODES) and {plan.grasp_yaw for plan in plans} == set(GRASP_YAWS)
    assert all(0.004 <= plan.handle_offset <= 0.012 and 0.025 <= plan.release_height <= 0.045 for plan in plans)
    assert len({plan.handle_offset for plan in plans}) == 64
    assert any(0 <= plan.pause_phase < 10 for plan in plans)  # ten phases to pause before
    # the other tasks draw nothing more than before
    assert sample_expert_plan("lift", np.random.default_rng(0)).handle_offset == 0.0


def test_ensure_reuses_and_rejects_other_settings(lift_file):
    root = lift_file.parents[2]
    assert robomimic_dataset_path("lift", NUM_DEMOS, root=root) == lift_file
    mtime = lift_file.stat().st_mtime_ns
    assert ensure_robomimic_dataset("lift", NUM_DEMOS, root=root, progress=False) == lift_file
    assert lift_file.stat().st_mtime_ns == mtime  # reused, not regenerated
    with pytest.raises(ValueError, match="delete that file"):
        ensure_robomimic_dataset("lift", NUM_DEMOS + 1, lift_file)
    with pytest.raises(ValueError, match="delete that file"):
        ensure_robomimic_dataset("lift", NUM_DEMOS, lift_file, seed=1)
    with pytest.raises(FileExistsError, match="already exists"):
        generate_robomimic_dataset("lift", NUM_DEMOS, lift_file)
    foreign = root / "foreign.hdf5"
    foreign.write_text("not hdf5")
    with pytest.raises(ValueError, match="not a readable robomimic file"):
        ensure_robomimic_dataset("lift", 1, foreign)


def test_cli_generates_reproducibly_and_reuses(lift_file, tmp_path, capsys):
    out = tmp_path / "lift.hdf5"
    argv = ["robomimic", "--task", "lift", "--demos", "1", "--seed", "0", "--out", str(out)]
    assert generate_main(argv) == 0
    message = capsys.readouterr().out
    assert "lift: 1 demos" in message and "(generated" in message and "success rate" in message
    with h5py.File(out, "r") as cli, h5py.File(lift_file, "r") as fixture:
        # same seed and attempt: the same first demo as the 3-demo file
        np.testing.assert_array_equal(cli["data/demo_0/actions"][()], fixture["data/demo_0/actions"][()])
        np.testing.assert_array_equal(cli["data/demo_0/states"][()], fixture["data/demo_0/states"][()])
        assert len(cli["mask/valid"]) == 0 and len(cli["mask/train"]) == 1
    assert generate_main(argv) == 0
    assert "(reused)" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5"]  # no temporary file left behind


@pytest.mark.parametrize(
    "argv",
    [
        ["robomimic", "--task", "stack", "--demos", "1"],
        ["robomimic", "--task", "lift", "--demos", "0"],
        ["robomimic", "--task", "lift", "--image-size", "4"],
        ["robomimic", "--task", "lift", "--demos", "5", "--max-attempts", "2"],
        ["robomimic", "--demos", "1"],
    ],
)
def test_cli_bad_arguments(argv):
    with pytest.raises(SystemExit):
        generate_main(argv)


def test_bad_arguments():
    with pytest.raises(ValueError, match="task must be one of"):
        generate_robomimic_dataset("stack", 1)
    with pytest.raises(ValueError, match="num_demos must be an int >= 1"):
        generate_robomimic_dataset("lift", 0)
    with pytest.raises(ValueError, match="image_size must be an int >= 8"):
        generate_robomimic_dataset("lift", 1, images=True, image_size=4)
    with pytest.raises(ValueError, match="max_attempts must be >= num_demos"):
        ensure_robomimic_dataset("lift", 3, max_attempts=2)
    with pytest.raises(ValueError, match="approach must be one of"):
        sample_expert_plan("lift", np.random.default_rng(0), approach="sideways")
    with pytest.raises(ValueError, match="lacks"):
        make_robosuite_env({"env_kwargs": {}})
    with pytest.raises(ValueError, match="needs at least one demo"):
        write_robomimic_hdf5(tempfile.mkdtemp() + "/x.hdf5", [], {})


class _NoEnv:
    """Stands in for the robosuite env when every episode is made to fail."""

    rng = np.random.default_rng(0)

    def reset(self):
        return {}

    def close(self):
        pass


def test_failed_collection_raises_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(datasets, "make_robosuite_env", lambda *args, **kwargs: _NoEnv())
    monkeypatch.setattr(datasets, "collect_scripted_demo", lambda *args, **kwargs: None)
    with pytest.raises(RuntimeError, match="only 0 of 1 scripted lift demos succeeded in 2 attempts"):
        generate_robomimic_dataset("lift", 1, tmp_path / "never.hdf5", max_attempts=2, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_writer_checks_lengths(tmp_path):
    demo = {
        "obs": {"object": np.zeros((3, 10))}, "next_obs": {"object": np.zeros((2, 10))},
        "actions": np.zeros((3, 7)), "rewards": np.zeros(3), "dones": np.zeros(3, dtype=np.int64),
        "states": np.zeros((3, 32)), "model_file": "<mujoco/>",
    }
    with pytest.raises(ValueError, match="next_obs/object has 2 steps, expected 3"):
        write_robomimic_hdf5(tmp_path / "bad.hdf5", [demo], {})
    assert list(tmp_path.iterdir()) == []


def test_offscreen_error_names_what_to_install(monkeypatch):
    from torchrl_cdp.envs import robosuite as robosuite_env

    # what the probe reports where PyOpenGL finds no GL library
    monkeypatch.setattr(robosuite_env, "offscreen_rendering_problem",
                        lambda: "AttributeError: 'NoneType' object has no attribute 'glGetError'")
    with pytest.raises(RuntimeError, match="libegl1 libgl1-mesa-dri.*libosmesa6"):
        check_offscreen_rendering()
    with pytest.raises(RuntimeError, match="offscreen rendering is unavailable"):
        make_robosuite_env(robomimic_env_args("lift", images=True))


def test_images_from_states(lift_file, tmp_path):
    try:
        check_offscreen_rendering()
    except RuntimeError as error:
        pytest.skip(str(error))
    with h5py.File(lift_file, "r") as f:
        demo = f["data/demo_0"]
        steps = [0, len(demo["states"]) // 2, len(demo["states"]) - 1]
        states = demo["states"][steps]
        env = make_robosuite_env(robomimic_env_args("lift", images=True, camera_size=32))
        obs = observations_from_states(env, demo.attrs["model_file"], states)
        env.close()
        for key in ("agentview_image", "robot0_eye_in_hand_image"):
            assert obs[key].shape == (3, 32, 32, 3) and obs[key].dtype == np.uint8
            assert obs[key].std() > 1 and not np.array_equal(obs[key][0], obs[key][-1])
        np.testing.assert_allclose(obs["object"], demo["obs/object"][steps], atol=1e-9)  # cameras change no state
        keep = ("agentview_image", "object")
        images_demo = {
            "obs": {key: obs[key] for key in keep}, "next_obs": {key: obs[key] for key in keep},
            "actions": np.zeros((3, 7)), "rewards": np.zeros(3), "dones": np.zeros(3, dtype=np.int64),
            "states": states, "model_file": demo.attrs["model_file"],
        }
    path = write_robomimic_hdf5(tmp_path / "images.hdf5", [images_demo], robomimic_env_args("lift", images=True))
    with h5py.File(path, "r") as f:
        stored = f["data/demo_0/obs/agentview_image"]
        assert stored.compression == "gzip" and stored.chunks == (1, 32, 32, 3) and stored.dtype == np.uint8
        np.testing.assert_array_equal(stored[()], obs["agentview_image"])


@pytest.mark.parametrize("module", [datasets, generate, replay, robosuite_experts, writer], ids=lambda m: m.__name__)
def test_docstring_examples(module, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # examples write under tmp_path
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
