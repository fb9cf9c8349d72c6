"""Robomimic HDF5 reader and window replay buffer, on small robomimic-format files written with h5py."""
from __future__ import annotations

import doctest
import gc
import io
import json
import re
import tempfile

import h5py
import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_cdp.checkpoint import load_checkpoint, load_state_into, save_checkpoint, state_of
from torchrl_cdp.data import robomimic as robomimic_module
from torchrl_cdp.data.robomimic import (
    ROBOMIMIC_LOWDIM_KEYS,
    ActionNormalizer,
    RobomimicDataset,
    list_robomimic_demos,
    load_robomimic,
    make_robomimic_replay_buffer,
)
from torchrl_cdp.data.transforms import ObservationNormStats, select_episodes

from .conftest import corrupt_chunk, truncate_file

LOWDIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
IMAGES = ("agentview_image", "robot0_eye_in_hand_image")
IMAGE_HW = (6, 5)
# demo_10 sorts after demo_2 (robomimic sorts by the number); demo_1 has one step
LENGTHS = {"demo_0": 7, "demo_1": 1, "demo_2": 4, "demo_10": 9, "demo_3": 12}
TRAIN, VALID = ["demo_0", "demo_2", "demo_10"], ["demo_1", "demo_3"]
ENV_ARGS = {
    "env_name": "Lift",
    "type": 1,
    "env_kwargs": {"robots": "Panda", "control_freq": 20, "camera_heights": 6},
    "env_version": "1.5.2",
}
ACTION_SCALE = np.array([1.0, 1.0, 2.0, 0.5, 1.0, 3.0, 1.0])  # some dims wider than [-1, 1]


def write_robomimic(path, *, lengths=LENGTHS, images=True, real_layout=False, masks=True, seed=0,
                    image_dtype=np.uint8, image_hw=IMAGE_HW):
    """A robomimic-format file; returns {demo: {key: array}} of what was written."""
    rng = np.random.default_rng(seed)
    written = {}
    with h5py.File(path, "w") as file:
        data = file.create_group("data")
        for name, length in lengths.items():
            demo = data.create_group(name)
            arrays = {key: rng.normal(size=(length, dim)) for key, dim in LOWDIM.items()}
            if images:
                for key in IMAGES:
                    arrays[key] = rng.integers(0, 256, size=(length, *image_hw, 3)).astype(image_dtype)
            for key, value in arrays.items():
                demo[f"obs/{key}"] = value
            arrays["actions"] = rng.uniform(-1, 1, size=(length, 7)) * ACTION_SCALE
            arrays["actions"][:, 6] = 0.25  # a constant dimension
            arrays["rewards"] = (np.arange(length) == length - 1).astype(np.float64)
            arrays["dones"] = (np.arange(length) == length - 1).astype(np.int64)
            for key in ("actions", "rewards", "dones"):
                demo[key] = arrays[key]
            demo.attrs["num_samples"] = length
            if real_layout:
                demo.attrs["model_file"] = "<mujoco model='dummy'/>"
                demo["states"] = rng.normal(size=(length, 32))
                demo["obs/robot0_joint_pos"] = rng.normal(size=(length, 7))  # an unused key
                for key in LOWDIM:
                    next_value = np.concatenate([arrays[key][1:], arrays[key][-1:]])
                    demo[f"next_obs/{key}"] = next_value
            written[name] = arrays
        data.attrs["total"] = sum(lengths.values())
        data.attrs["env_args"] = json.dumps(ENV_ARGS)
        if masks:
            file["mask/train"] = np.array(TRAIN, dtype="S")
            file["mask/valid"] = np.array(VALID, dtype="S")
            file.create_dataset("mask/empty", data=np.array([], dtype="S8"))
    return written


def order(names):
    return sorted(names, key=lambda name: int(name[5:]))


@pytest.fixture(scope="module")
def robomimic_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("robomimic") / "lift.hdf5"
    return path, write_robomimic(path)


@pytest.fixture(scope="module")
def image_dataset(robomimic_file, tmp_path_factory):
    path, _ = robomimic_file
    return load_robomimic(path, image_keys=IMAGES, scratch_dir=tmp_path_factory.mktemp("scratch"))


def expected_window(written, demo, step, obs_steps, horizon, key):
    """The reference window read from h5py's arrays with the contract's padding."""
    length = len(written[demo]["actions"])
    if key == "action":
        rows = [min(step + j, length - 1) for j in range(horizon)]
        return written[demo]["actions"][rows]
    rows = [max(step - k, 0) for k in range(obs_steps - 1, -1, -1)]
    if key == "observation":
        return np.concatenate([written[demo][k][rows] for k in ROBOMIMIC_LOWDIM_KEYS], axis=1)
    return written[demo][key][rows]


def test_round_trip_every_key(robomimic_file, image_dataset):
    path, written = robomimic_file
    dataset = image_dataset
    assert dataset.demos == tuple(order(LENGTHS))
    assert dataset.episode_lengths == tuple(LENGTHS[name] for name in order(LENGTHS))
    assert dataset.env_args == ENV_ARGS
    assert dataset.obs_keys == ROBOMIMIC_LOWDIM_KEYS and dataset.image_keys == IMAGES
    assert (dataset.obs_dim, dataset.action_dim, dataset.image_shape) == (19, 7, (*IMAGE_HW, 3))
    data = dataset.data
    assert len(dataset) == data.batch_size[0] == sum(LENGTHS.values())
    for name in dataset.demos:
        rows = data["episode"] == int(name[5:])
        assert data["step"][rows].tolist() == list(range(LENGTHS[name]))
        arrays = written[name]
        for key, where in dataset.obs_slices.items():
            torch.testing.assert_close(data["observation"][rows][:, where], torch.tensor(arrays[key], dtype=torch.float32))
        for key in IMAGES:
            assert torch.equal(data[key][rows], torch.from_numpy(arrays[key]))
        torch.testing.assert_close(data["action"][rows], torch.tensor(arrays["actions"], dtype=torch.float32))
        torch.testing.assert_close(data["next", "reward"][rows][:, 0], torch.tensor(arrays["rewards"], dtype=torch.float32))
        assert data["next", "done"][rows][:, 0].tolist() == (arrays["dones"] != 0).tolist()
    assert data["observation"].dtype == data["action"].dtype == torch.float32
    assert data["next", "done"].dtype == torch.bool and data["episode"].dtype == torch.int64
    assert [dataset.obs_slices[k] for k in ROBOMIMIC_LOWDIM_KEYS] == [slice(0, 3), slice(3, 7), slice(7, 9), slice(9, 19)]


def test_images_are_memory_mapped_uint8(image_dataset):
    for key in IMAGES:
        image = image_dataset.data.get(key)
        assert isinstance(image, MemoryMappedTensor) and image.dtype == torch.uint8
        assert image.filename.startswith(str(image_dataset.memmap_dir))
    rb = make_robomimic_replay_buffer(image_dataset, batch_size=4, obs_steps=2, horizon=3, sampler_seed=0)
    assert rb.transform[0].data.get(IMAGES[0]) is image_dataset.data.get(IMAGES[0])  # no copy
    batch = rb.sample()
    for key in IMAGES:
        assert batch[key].dtype == torch.uint8 and batch[key].shape == (4, 2, *IMAGE_HW, 3)


def test_memmap_files_removed_with_the_data(robomimic_file, tmp_path):
    dataset = load_robomimic(robomimic_file[0], image_keys=IMAGES[:1], scratch_dir=tmp_path)
    folder = dataset.memmap_dir
    assert folder.parent == tmp_path and any(folder.iterdir())
    del dataset
    gc.collect()
    assert not folder.exists()


@pytest.mark.parametrize("obs_steps,horizon", [(2, 16), (3, 4), (1, 1)])
def test_windows_stay_in_episode_and_pad(robomimic_file, image_dataset, obs_steps, horizon):
    _, written = robomimic_file
    dataset = image_dataset
    rb = make_robomimic_replay_buffer(dataset, batch_size=64, obs_steps=obs_steps, horizon=horizon, sampler_seed=1)
    normalizer = dataset.action_normalizer
    seen_first = seen_last = 0
    for _ in range(3):
        batch = rb.sample()
        assert batch["observation"].shape == (64, obs_steps, 19)
        assert batch["action"].shape == (64, horizon, 7)
        for b in range(64):
            episode, step = int(batch["episode"][b]), int(batch["step"][b])
            demo = f"demo_{episode}"
            assert dataset.data["episode"][batch["index"][b]] == episode  # "index" is the current row
            want = expected_window(written, demo, step, obs_steps, horizon, "observation")
            torch.testing.assert_close(batch["observation"][b], torch.tensor(want, dtype=torch.float32))
            for key in IMAGES:
                want = expected_window(written, demo, step, obs_steps, horizon, key)
                assert torch.equal(batch[key][b], torch.from_numpy(want))
            want = torch.tensor(expected_window(written, demo, step, obs_steps, horizon, "action"), dtype=torch.float32)
            torch.testing.assert_close(normalizer.unnormalize(batch["action"][b]), want)
            seen_first += step == 0
            seen_last += step == LENGTHS[demo] - 1
    assert seen_first > 0 and seen_last > 0  # padding at both ends was exercised


def test_padding_by_hand(image_dataset):
    """Step 0 repeats its observation; the last step repeats its action; demo_1 has one step."""
    dataset = image_dataset
    rb = make_robomimic_replay_buffer(dataset, batch_size=1, obs_steps=3, horizon=5)
    data = dataset.data
    rows = {name: torch.nonzero(data["episode"] == int(name[5:]))[:, 0] for name in dataset.demos}
    first, last = rows["demo_3"][0], rows["demo_3"][-1]
    window = rb[first.view(1)]
    assert torch.equal(window["observation"][0], data["observation"][first].expand(3, -1))
    assert torch.equal(window["agentview_image"][0], data["agentview_image"][first].expand(3, -1, -1, -1))
    window = rb[last.view(1)]
    expected = dataset.action_normalizer.normalize(data["action"][last]).expand(5, -1)
    assert torch.equal(window["action"][0], expected)
    assert torch.equal(window["observation"][0], data["observation"][last - 2 : last + 1])
    single = rb[rows["demo_1"]]
    assert torch.equal(single["observation"][0], data["observation"][rows["demo_1"]].expand(3, -1))
    assert torch.equal(single["action"][0], dataset.action_normalizer.normalize(data["action"][rows["demo_1"]]).expand(5, -1))


def test_action_normalizer_invertible_and_exact_at_extremes(image_dataset):
    normalizer = image_dataset.action_normalizer
    actions = image_dataset.data["action"]
    normalized = normalizer.normalize(actions)
    varying = ~normalizer.constant
    assert normalizer.constant.tolist() == [False] * 6 + [True]
    assert torch.equal(normalized[:, varying].min(0).values, torch.full((6,), -1.0))
    assert torch.equal(normalized[:, varying].max(0).values, torch.full((6,), 1.0))
    assert torch.equal(normalized[:, 6], torch.zeros(len(actions)))  # constant dim -> 0
    torch.testing.assert_close(normalizer.unnormalize(normalized), actions)
    x = torch.randn(100, 7) * 3  # inverse also off the data
    torch.testing.assert_close(normalizer.unnormalize(normalizer.normalize(x)), x)
    torch.testing.assert_close(normalizer.normalize(normalizer.unnormalize(x)), x)
    restored = ActionNormalizer.from_state_dict(normalizer.state_dict())
    assert restored == normalizer and restored is not normalizer
    buffer = io.BytesIO()
    torch.save(normalizer.state_dict(), buffer)
    buffer.seek(0)
    assert ActionNormalizer.from_state_dict(torch.load(buffer, weights_only=True)) == normalizer
    # the buffer's actions are the normalised stored ones
    rb = make_robomimic_replay_buffer(image_dataset, batch_size=32, horizon=1, sampler_seed=0)
    batch = rb.sample()
    torch.testing.assert_close(batch["action"][:, 0], normalized[batch["index"]])


def test_action_normalizer_errors():
    with pytest.raises(ValueError, match="high >= low"):
        ActionNormalizer(low=torch.ones(2), high=torch.zeros(2))
    with pytest.raises(ValueError, match="same shape"):
        ActionNormalizer(low=torch.zeros(2), high=torch.ones(3))
    with pytest.raises(KeyError, match="lacks"):
        ActionNormalizer.from_state_dict({"low": torch.zeros(2)})


def test_observation_normalizer_in_buffer(image_dataset):
    stats = image_dataset.obs_stats
    assert stats == ObservationNormStats.from_transitions(image_dataset.data)
    rb = make_robomimic_replay_buffer(image_dataset, batch_size=16, obs_steps=2, horizon=2, sampler_seed=3,
                                      observation_normalizer=stats)
    raw = make_robomimic_replay_buffer(image_dataset, batch_size=16, obs_steps=2, horizon=2, sampler_seed=3)
    batch, raw_batch = rb.sample(), raw.sample()
    assert torch.equal(batch["index"], raw_batch["index"])
    torch.testing.assert_close(batch["observation"], stats.normalize(raw_batch["observation"]))


def test_train_valid_masks(robomimic_file):
    path, written = robomimic_file
    train = load_robomimic(path, split="train")
    valid = load_robomimic(path, split="valid", action_normalizer=train.action_normalizer)
    assert train.demos == tuple(order(TRAIN)) and valid.demos == tuple(order(VALID))
    assert list_robomimic_demos(path, "train") == order(TRAIN)
    assert list_robomimic_demos(path) == order(LENGTHS)
    assert set(train.data["episode"].tolist()) == {int(name[5:]) for name in TRAIN}
    assert set(valid.data["episode"].tolist()) == {int(name[5:]) for name in VALID}
    assert len(train) == sum(LENGTHS[name] for name in TRAIN) and train.split == "train"
    assert valid.action_normalizer is train.action_normalizer
    demo_3 = valid.data["episode"] == 3
    torch.testing.assert_close(valid.data["action"][demo_3], torch.tensor(written["demo_3"]["actions"], dtype=torch.float32))


def test_data_fraction_keeps_whole_demos_seeded(robomimic_file):
    path, _ = robomimic_file
    full = load_robomimic(path)
    for fraction, seed, expected_count in [(0.4, 0, 2), (0.4, 1, 2), (0.01, 0, 1), (0.5, 2, 3)]:
        part = load_robomimic(path, data_fraction=fraction, seed=seed)
        assert len(part.demos) == expected_count
        # the same rule (and the same seeded draw) as the offline RL loaders
        rule = select_episodes(full.data, fraction, seed=seed)["episode"].unique().tolist()
        assert sorted(int(name[5:]) for name in part.demos) == rule
        for name, length in zip(part.demos, part.episode_lengths):
            rows = part.data["episode"] == int(name[5:])
            assert length == LENGTHS[name] and int(rows.sum()) == length
            assert torch.equal(part.data["observation"][rows], full.data["observation"][full.data["episode"] == int(name[5:])])
        again = load_robomimic(path, data_fraction=fraction, seed=seed)
        assert again.demos == part.demos
    draws = {load_robomimic(path, data_fraction=0.4, seed=seed).demos for seed in range(6)}
    assert len(draws) > 1  # the seed matters
    train_part = load_robomimic(path, split="train", data_fraction=0.34)
    assert len(train_part.demos) == 1 and train_part.demos[0] in TRAIN


def test_action_noise_std(tmp_path):
    path = tmp_path / "long.hdf5"
    written = write_robomimic(path, lengths={"demo_0": 1500, "demo_1": 1500}, images=False, masks=False)
    clean = torch.tensor(np.concatenate([written[d]["actions"] for d in ("demo_0", "demo_1")]), dtype=torch.float32)
    noisy = load_robomimic(path, action_noise=0.1, action_bounds=None, seed=0).data["action"]
    noise = noisy - clean
    assert abs(noise.std().item() - 0.1) < 0.003 and abs(noise.mean().item()) < 0.003
    assert torch.equal(load_robomimic(path, action_noise=0.1, action_bounds=None, seed=0).data["action"], noisy)
    assert not torch.equal(load_robomimic(path, action_noise=0.1, action_bounds=None, seed=1).data["action"], noisy)
    # default bounds: the clean per-dimension range, so the data stays in the env's action range
    clipped = load_robomimic(path, action_noise=0.1, seed=0)
    low, high = clean.min(0).values, clean.max(0).values
    assert bool((clipped.data["action"] >= low).all() and (clipped.data["action"] <= high + 1e-6).all())
    assert torch.allclose(clipped.data["action"][:, 6], clean[:, 6])  # the constant dim stays put
    assert not torch.equal(clipped.data["action"], clean)
    boxed = load_robomimic(path, action_noise=0.5, action_bounds=(-1.0, 1.0), seed=0).data["action"]
    assert boxed.abs().max() <= 1.0
    # normalisation is fitted on the stored (noisy) actions: still exactly [-1, 1]
    normalized = clipped.action_normalizer.normalize(clipped.data["action"])
    assert normalized[:, :6].abs().max().item() == 1.0
    assert torch.equal(load_robomimic(path, action_noise=0.0).data["action"], clean)


def test_seeded_sampling_reproducible_and_checkpointable(image_dataset, tmp_path):
    def make(seed):
        return make_robomimic_replay_buffer(image_dataset, batch_size=8, obs_steps=2, horizon=4, sampler_seed=seed)

    first, second, other = make(5), make(5), make(6)
    a, b, c = first.sample(), second.sample(), other.sample()
    assert torch.equal(a["index"], b["index"]) and torch.equal(a["action"], b["action"])
    assert torch.equal(a["agentview_image"], b["agentview_image"])
    assert not torch.equal(a["index"], c["index"])
    # rb.state_dict(): small (indices and the generator), restores the sample stream
    state = first.state_dict()
    expected = [first.sample()["index"] for _ in range(3)]
    restored = make(123)
    restored.load_state_dict(state)
    for want in expected:
        assert torch.equal(restored.sample()["index"], want)
    # through the package's weights-only checkpoints
    path = save_checkpoint(tmp_path / "ckpt.pt", state_of(rb=first))
    expected = [first.sample()["index"] for _ in range(2)]
    restored = make(7)
    load_state_into(load_checkpoint(path), rb=restored)
    for want in expected:
        assert torch.equal(restored.sample()["index"], want)
    # the offline RL example's way: save the generator's state only
    generator_state = second._rng.get_state()
    expected = [second.sample()["index"] for _ in range(2)]
    fresh = make(999)
    fresh._rng.set_state(generator_state)
    for want in expected:
        assert torch.equal(fresh.sample()["index"], want)


def test_prefetch_and_device(image_dataset):
    rb = make_robomimic_replay_buffer(image_dataset, batch_size=8, horizon=4, sampler_seed=0, prefetch=2, device="cpu")
    for _ in range(3):
        batch = rb.sample()
        assert batch["action"].shape == (8, 4, 7) and batch.device == torch.device("cpu")


def test_real_layout_with_next_obs_and_states(tmp_path):
    path = tmp_path / "image_v15.hdf5"
    written = write_robomimic(path, real_layout=True, lengths={"demo_0": 5, "demo_1": 3})
    dataset = load_robomimic(path, image_keys=IMAGES, scratch_dir=tmp_path / "scratch")
    assert dataset.demos == ("demo_0", "demo_1") and dataset.obs_dim == 19  # robot0_joint_pos not taken
    torch.testing.assert_close(dataset.data["observation"][:5, 9:], torch.tensor(written["demo_0"]["object"], dtype=torch.float32))
    assert torch.equal(dataset.data["robot0_eye_in_hand_image"][5:], torch.from_numpy(written["demo_1"]["robot0_eye_in_hand_image"]))
    assert "next" in dataset.data.keys() and ("next", "observation") not in dataset.data.keys(include_nested=True)
    # extra keys can be asked for by name
    extra = load_robomimic(path, obs_keys=["robot0_joint_pos", "object"])
    assert extra.obs_dim == 17 and extra.obs_slices["object"] == slice(7, 17)
    rb = make_robomimic_replay_buffer(dataset, batch_size=4, sampler_seed=0)
    assert rb.sample()["observation"].shape == (4, 2, 19)


# ---------------------------------------------------------------- bad input


def test_not_hdf5_and_missing_file(tmp_path):
    path = tmp_path / "notes.hdf5"
    path.write_text("not an hdf5 file")
    with pytest.raises(ValueError, match="is not an HDF5 file.*expected a robomimic dataset"):
        load_robomimic(path)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_robomimic(tmp_path / "missing.hdf5")


def test_truncated_file_error_names_the_file(tmp_path):
    path = tmp_path / "lift.hdf5"
    write_robomimic(path, images=False)
    truncate_file(path)
    match = f"{re.escape(str(path))} is an HDF5 file that cannot be opened .*truncated or corrupt"
    with pytest.raises(ValueError, match=match):
        load_robomimic(path)
    with pytest.raises(ValueError, match=match):
        list_robomimic_demos(path)


def test_corrupt_chunk_error_names_the_file(tmp_path):
    path = tmp_path / "lift.hdf5"
    written = write_robomimic(path, images=False)
    with h5py.File(path, "a") as file:  # demo_2's actions, stored in gzip chunks
        del file["data/demo_2/actions"]
        file.create_dataset("data/demo_2/actions", data=written["demo_2"]["actions"], chunks=True, compression="gzip")
    assert load_robomimic(path).data.batch_size[0] == sum(LENGTHS.values())  # readable before
    corrupt_chunk(path, "data/demo_2/actions")
    with pytest.raises(ValueError, match=f"reading {re.escape(str(path))} failed .*truncated or corrupt"):
        load_robomimic(path)


def test_d4rl_layout_rejected(tmp_path):
    path = tmp_path / "hopper-medium-v2.hdf5"
    with h5py.File(path, "w") as file:
        for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
            file[key] = np.zeros((4, 2))
    with pytest.raises(ValueError, match=r"not a robomimic dataset: expected a top-level group 'data'.*D4RL"):
        load_robomimic(path)


def test_no_demos_and_raw_robosuite_file(tmp_path):
    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as file:
        file.create_group("data/episode_a")
    with pytest.raises(ValueError, match=r"no demos in it: expected groups named demo_<N>, found \['episode_a'\]"):
        load_robomimic(path)
    raw = tmp_path / "demo.hdf5"  # robosuite's collect_human_demonstrations output: states + actions
    with h5py.File(raw, "w") as file:
        file["data/demo_1/states"] = np.zeros((3, 10))
        file["data/demo_1/actions"] = np.zeros((3, 7))
    with pytest.raises(ValueError, match="no 'obs'.*dataset_states_to_obs"):
        load_robomimic(raw)
    with h5py.File(raw, "a") as file:
        file["data/demo_1/obs/object"] = np.zeros((3, 10))
    with pytest.raises(ValueError, match="data/demo_1 of .* has no 'rewards'"):
        load_robomimic(raw, obs_keys=["object"])


def test_missing_observation_key_lists_available(robomimic_file):
    path, _ = robomimic_file
    with pytest.raises(KeyError, match=r"'robot0_joint_vel' not in data/demo_0/obs.*available keys: \['agentview_image'"):
        load_robomimic(path, obs_keys=["robot0_eef_pos", "robot0_joint_vel"])
    with pytest.raises(KeyError, match="'sideview_image' not in"):
        load_robomimic(path, image_keys=["sideview_image"])
    with pytest.raises(ValueError, match="not low-dim.*image_keys"):
        load_robomimic(path, obs_keys=["object", "agentview_image"])
    with pytest.raises(ValueError, match="expected uint8 \\[T, H, W, 3\\]"):
        load_robomimic(path, obs_keys=["robot0_eef_pos"], image_keys=["object"])
    with pytest.raises(ValueError, match="in both obs_keys and image_keys"):
        load_robomimic(path, obs_keys=["object"], image_keys=["object"])


def test_image_wrong_size_or_dtype(robomimic_file, tmp_path):
    path, _ = robomimic_file
    with pytest.raises(ValueError, match=r"expected size \(H, W\) = \(84, 84\), got \(6, 5\)"):
        load_robomimic(path, image_keys=IMAGES, image_size=84, scratch_dir=tmp_path)
    assert load_robomimic(path, image_keys=IMAGES, image_size=IMAGE_HW, scratch_dir=tmp_path).image_shape == (6, 5, 3)
    floats = tmp_path / "float_images.hdf5"
    write_robomimic(floats, lengths={"demo_0": 2}, image_dtype=np.float32)
    with pytest.raises(ValueError, match="expected uint8 .* got float32"):
        load_robomimic(floats, image_keys=IMAGES[:1], scratch_dir=tmp_path)
    mixed = tmp_path / "mixed.hdf5"
    write_robomimic(mixed, lengths={"demo_0": 2, "demo_1": 2})
    with h5py.File(mixed, "a") as file:
        del file["data/demo_1/obs/agentview_image"]
        file["data/demo_1/obs/agentview_image"] = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="shapes differ between data/demo_0 and data/demo_1"):
        load_robomimic(mixed, image_keys=IMAGES[:1], scratch_dir=tmp_path)


def test_inconsistent_lengths(tmp_path):
    path = tmp_path / "short_obs.hdf5"
    write_robomimic(path, lengths={"demo_0": 4}, images=False)
    with h5py.File(path, "a") as file:
        del file["data/demo_0/obs/object"]
        file["data/demo_0/obs/object"] = np.zeros((3, 10))
    with pytest.raises(ValueError, match="obs/object .* has 3 rows, expected 4"):
        load_robomimic(path)


def test_bad_split_and_arguments(robomimic_file):
    path, _ = robomimic_file
    with pytest.raises(ValueError, match="split 'empty' .* is empty"):
        load_robomimic(path, split="empty")
    with pytest.raises(ValueError, match=r"no split \(filter key\) 'test'.*available filter keys: \['empty', 'train', 'valid'\]"):
        load_robomimic(path, split="test")
    for fraction in (0, -0.1, 1.5, "half"):
        with pytest.raises(ValueError, match=r"data_fraction must be a number in \(0, 1\]"):
            load_robomimic(path, data_fraction=fraction)
    with pytest.raises(ValueError, match="action_noise must be a finite number >= 0"):
        load_robomimic(path, action_noise=-0.1)
    with pytest.raises(ValueError, match="image_size"):
        load_robomimic(path, image_keys=IMAGES, image_size=(84,))
    dataset = load_robomimic(path, obs_keys="object")  # a single key as a string
    assert dataset.obs_dim == 10
    for kwargs, match in [({"obs_steps": 0}, "obs_steps must be an int >= 1"),
                          ({"horizon": 0}, "horizon must be an int >= 1"),
                          ({"batch_size": 0}, "batch_size must be an int >= 1")]:
        with pytest.raises(ValueError, match=match):
            make_robomimic_replay_buffer(dataset, **{"batch_size": 4, **kwargs})
    with pytest.raises(TypeError, match="RobomimicDataset"):
        make_robomimic_replay_buffer(dataset.data, batch_size=4)
    bad = RobomimicDataset(**{**dataset.__dict__, "data": dataset.data[torch.tensor([1, 0, 2])]})
    with pytest.raises(ValueError, match="contiguous rows"):
        make_robomimic_replay_buffer(bad, batch_size=4)


def test_docstring_examples(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    result = doctest.testmod(robomimic_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
