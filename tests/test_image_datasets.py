"""Image datasets: uint8 frames stored once (T + 1 rows per episode), compressed on disk, loaded without a float copy."""

import h5py
import numpy as np
import pytest
import torch as th

from sb3_crr import OfflineDataset, OfflineReplayBuffer
from sb3_crr.datasets import load_dataset, write_hdf5, write_npz

FRAME = (3, 16, 16)


def image_dataset(lengths=(5, 7, 4)) -> OfflineDataset:
    """Smooth uint8 frames (a moving gradient, compressible like rendered ones) and a proprioceptive vector."""
    rows = sum(lengths) + len(lengths)
    t = np.arange(rows)[:, None, None]
    ramp = (np.arange(FRAME[1])[:, None] * 8 + np.arange(FRAME[2])[None, :] + 3 * t) % 256
    frames = np.repeat(ramp[:, None], FRAME[0], axis=1).astype(np.uint8)
    rng = np.random.default_rng(0)
    n = sum(lengths)
    ends = np.cumsum(lengths) - 1
    terminations, truncations = np.zeros(n, bool), np.zeros(n, bool)
    terminations[ends[0]], truncations[ends[1:]] = True, True
    observations = {"camera": frames, "proprio": rng.standard_normal((rows, 4)).astype(np.float32)}
    actions = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    return OfflineDataset(observations, actions, rng.random(n), terminations, truncations)


def assert_same_episodes(a: OfflineDataset, b: OfflineDataset) -> None:
    for key in a.observations:
        assert b.observations[key].dtype == a.observations[key].dtype, key
        np.testing.assert_array_equal(a.observations[key], b.observations[key])
    for name in ("actions", "rewards", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_an_npz_round_trip_keeps_uint8_frames_stored_once_and_compressed(tmp_path):
    dataset = image_dataset()
    write_npz(dataset, tmp_path / "images.npz")
    loaded = load_dataset(tmp_path / "images.npz")
    assert_same_episodes(dataset, loaded)
    assert len(loaded.observations["camera"]) == loaded.n_transitions + loaded.n_episodes  # T + 1 rows per episode
    assert (tmp_path / "images.npz").stat().st_size < dataset.observations["camera"].nbytes / 2


def test_an_hdf5_episode_layout_keeps_uint8_frames_stored_once_in_compressed_chunks(tmp_path):
    dataset = image_dataset()
    write_hdf5(dataset, tmp_path / "episodes.hdf5", layout="episodes", compression="gzip")
    write_hdf5(dataset, tmp_path / "d4rl.hdf5", layout="d4rl", compression=None)
    loaded = load_dataset(tmp_path / "episodes.hdf5")
    assert_same_episodes(dataset, loaded)
    assert loaded.observation_space == dataset.observation_space
    with h5py.File(tmp_path / "episodes.hdf5") as file:
        camera = file["observations/camera"]
        assert camera.dtype == np.uint8 and camera.shape == (19, *FRAME)  # 16 steps + 3 final observations
        assert camera.compression == "gzip" and camera.chunks[1:] == FRAME  # chunks of whole frames
    with h5py.File(tmp_path / "d4rl.hdf5") as file:
        assert file["observations/camera"].shape[0] + file["next_observations/camera"].shape[0] == 32  # twice 16


def test_an_unknown_hdf5_layout_is_an_error_naming_the_layouts(tmp_path):
    with pytest.raises(ValueError, match=r"layout: 'flat'.*'episodes'"):
        write_hdf5(image_dataset(), tmp_path / "x.hdf5", layout="flat")


def test_the_buffer_holds_the_loaded_frames_without_a_copy_and_samples_uint8(tmp_path):
    write_npz(image_dataset(), tmp_path / "images.npz")
    dataset = load_dataset(tmp_path / "images.npz")
    buffer = OfflineReplayBuffer(dataset, device="cpu")
    camera = buffer.observations["camera"]
    assert camera.dtype == th.uint8 and camera.data_ptr() == dataset.observations["camera"].ctypes.data  # shared
    assert buffer.nbytes() < 1.1 * (camera.nelement() + buffer.observations["proprio"].nelement() * 4 + 16 * 8 + 16 * 4)
    batch = buffer.sample(8)
    assert batch.observations["camera"].dtype == th.uint8  # the policy divides by 255 on the device


def test_a_mapped_channel_last_image_dataset_warns_it_is_read_into_memory_and_its_channel_first_copy_stays_mapped(tmp_path):
    import dataclasses

    from gymnasium import spaces

    from sb3_crr import CRR

    rng = np.random.default_rng(0)
    n_episodes, length = 2, 6
    terminations, truncations = np.zeros(n_episodes * length, bool), np.zeros(n_episodes * length, bool)
    truncations[length - 1 :: length] = True
    frames = rng.integers(0, 255, (n_episodes * (length + 1), 36, 36, 3), dtype=np.uint8)  # H, W, C: how envs render
    actions = rng.uniform(-1, 1, (n_episodes * length, 1)).astype(np.float32)
    dataset = OfflineDataset(
        frames, actions, rng.random(n_episodes * length).astype(np.float32), terminations, truncations,
        observation_space=spaces.Box(0, 255, (36, 36, 3), np.uint8), action_space=spaces.Box(-1, 1, (1,), np.float32),
    )  # fmt: skip
    dataset.save(tmp_path / "hwc.npz", compress=False)
    kwargs = dict(batch_size=4, seed=0, policy_kwargs=dict(net_arch=[8], features_extractor_kwargs=dict(features_dim=8)))
    mapped = load_dataset(tmp_path / "hwc.npz", mmap=True)
    with pytest.warns(UserWarning, match=r"channel-last: transposing them to channel-first reads all .* into memory"):
        model = CRR("CnnPolicy", None, dataset=mapped, **kwargs)
    assert model.observation_space.shape == (3, 36, 36)
    # the fix the warning names: saved once channel-first, the frames stay in the file
    channel_first = np.moveaxis(mapped.observations, -1, 1)
    dataclasses.replace(mapped, observations=channel_first, observation_space=model.observation_space).save(
        tmp_path / "chw.npz", compress=False
    )
    again = CRR("CnnPolicy", None, dataset=load_dataset(tmp_path / "chw.npz", mmap=True), **kwargs)
    assert again.replay_buffer.mapped and type(again.replay_buffer.observations).__name__ == "FileTensor"
    again.learn(2)


class _Camera(__import__("gymnasium").Env):
    """Frames of 36x36 RGB, channel-last, as envs render them."""

    def __init__(self) -> None:
        from gymnasium import spaces

        self.observation_space = spaces.Box(0, 255, (36, 36, 3), np.uint8)
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_an_image_env_id_keeps_its_images_for_the_cnn_policy():
    import gymnasium as gym

    from sb3_crr import CRR
    from sb3_crr.envs import make_env

    gym.register("sb3_crr_test/Camera-v0", entry_point=_Camera, max_episode_steps=4)
    assert make_env("sb3_crr_test/Camera-v0").observation_space.shape == (36, 36, 3)  # not a flat float32 vector
    rng = np.random.default_rng(0)
    truncations = np.zeros(8, bool)
    truncations[3::4] = True
    dataset = OfflineDataset(
        rng.integers(0, 255, (10, 36, 36, 3), dtype=np.uint8), rng.uniform(-1, 1, (8, 1)).astype(np.float32),
        rng.random(8), np.zeros(8, bool), truncations, metadata={"env_id": "sb3_crr_test/Camera-v0"},
    )  # fmt: skip
    kwargs = dict(batch_size=4, seed=0, policy_kwargs=dict(net_arch=[8], features_extractor_kwargs=dict(features_dim=8)))
    for env in ("sb3_crr_test/Camera-v0", None):  # the id given, or the one the dataset's card names
        model = CRR("CnnPolicy", env, dataset=dataset, **kwargs).learn(2)
        assert model.observation_space.shape == (3, 36, 36)
