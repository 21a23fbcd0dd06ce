"""Readers and writers: a round trip per format, checked field by field, and the errors for bad files."""

from __future__ import annotations

import pickle
import warnings

import h5py
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from sb3_crr.datasets import (
    DatasetError,
    OfflineDataset,
    from_replay_buffer,
    load_dataset,
    read_hdf5,
    read_npz,
    write_hdf5,
    write_npz,
)
from sb3_crr.datasets.flat import to_flat_arrays
from tests.test_datasets import make_dataset


def assert_same(a: OfflineDataset, b: OfflineDataset, check_spaces: bool = True) -> None:
    if isinstance(a.observations, dict):
        assert set(a.observations) == set(b.observations)
        for key in a.observations:
            np.testing.assert_array_equal(a.observations[key], b.observations[key])
    else:
        np.testing.assert_array_equal(a.observations, b.observations)
    for name in ("actions", "rewards", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype, name
    if check_spaces:
        assert a.observation_space == b.observation_space and a.action_space == b.action_space


# ---------------------------------------------------------------------------------------------- npz
@pytest.mark.parametrize("dict_obs", [False, True])
def test_npz_round_trip_keeps_every_field(tmp_path, dict_obs):
    dataset = make_dataset(dict_obs=dict_obs)
    write_npz(dataset, tmp_path / "d.npz")
    loaded = load_dataset(tmp_path / "d.npz")
    assert_same(dataset, loaded)
    assert loaded.metadata == dataset.metadata


def test_npz_in_the_d4rl_layout_is_read(tmp_path):
    dataset = make_dataset((4, 3), (True, False))
    np.savez(tmp_path / "flat.npz", **to_flat_arrays(dataset))
    assert_same(dataset, read_npz(tmp_path / "flat.npz"), check_spaces=False)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "other_format"])
def test_a_damaged_npz_is_an_error_naming_the_file(tmp_path, damage):
    path = tmp_path / "d.npz"
    make_dataset().save(path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "garbage":
        path.write_bytes(b"\x00not a zip file at all" * 10)
    else:
        np.savez(path, images=np.zeros((3, 2)))
    with pytest.raises(DatasetError, match="d.npz"):
        load_dataset(path)


def test_a_missing_field_in_an_npz_names_it(tmp_path):
    dataset = make_dataset()
    np.savez(tmp_path / "d.npz", observations=dataset.observations, actions=dataset.actions, rewards=dataset.rewards)
    with pytest.raises(DatasetError, match=r"missing field\(s\) \['terminations', 'truncations'\]"):
        load_dataset(tmp_path / "d.npz")


# ---------------------------------------------------------------------------------------------- hdf5
@pytest.mark.parametrize("dict_obs", [False, True])
def test_hdf5_round_trip_keeps_every_field(tmp_path, dict_obs):
    dataset = make_dataset(dict_obs=dict_obs)
    write_hdf5(dataset, tmp_path / "d.hdf5", compression="gzip")
    loaded = load_dataset(tmp_path / "d.hdf5")
    assert_same(dataset, loaded)
    assert loaded.metadata["env_id"] == "test/tiny-v0"


def test_d4rl_hdf5_without_next_observations_drops_only_the_unbootstrappable_steps(tmp_path):
    # episode 0 terminates (its final observation is never used), episode 1 hits a time limit, episode 2 is cut
    dataset = make_dataset((3, 4, 3), (True, False, True))
    flat = to_flat_arrays(dataset)
    flat["terminals"][-1] = False
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as file:
        for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
            file.create_dataset(name, data=flat[name])
    with pytest.warns(UserWarning, match="next_observations.*2 truncated or unfinished"):
        loaded = read_hdf5(tmp_path / "d4rl.hdf5")
    assert loaded.n_transitions == 8 and loaded.metadata["dropped_transitions"] == 2
    np.testing.assert_array_equal(loaded.episode_lengths, [3, 3, 2])
    np.testing.assert_array_equal(loaded.episode_terminated, [True, False, False])
    np.testing.assert_array_equal(loaded.actions, np.delete(dataset.actions, [6, 9], axis=0))
    # the step before a dropped one bootstraps from the dropped one's observation: the true next state
    np.testing.assert_array_equal(loaded.observations[7], dataset.observations[7])


@pytest.mark.parametrize("field", ["observations", "terminals", "timeouts", "rewards"])
def test_hdf5_with_a_missing_field_names_it(tmp_path, field):
    flat = to_flat_arrays(make_dataset())
    with h5py.File(tmp_path / "d.hdf5", "w") as file:
        for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
            if name != field:
                file.create_dataset(name, data=flat[name])
    with pytest.raises(DatasetError, match=field):
        load_dataset(tmp_path / "d.hdf5")


def test_hdf5_with_fields_of_different_lengths_names_the_field(tmp_path):
    flat = to_flat_arrays(make_dataset())
    with h5py.File(tmp_path / "d.hdf5", "w") as file:
        for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
            file.create_dataset(name, data=flat[name][:-1] if name == "rewards" else flat[name])
    with pytest.raises(DatasetError, match="rewards: 9 rows, but actions has 10"):
        load_dataset(tmp_path / "d.hdf5")


@pytest.mark.parametrize("damage", ["truncated", "other_format"])
def test_a_damaged_hdf5_is_an_error_naming_the_file(tmp_path, damage):
    path = tmp_path / "d.hdf5"
    write_hdf5(make_dataset(), path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:1000])
    else:
        path.write_text("observations,actions\n1,2\n")
    with pytest.raises(DatasetError, match="d.hdf5.*truncated, corrupt or of another format"):
        load_dataset(path)


def test_an_unknown_suffix_is_an_error_naming_the_formats(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("1,2,3\n")
    with pytest.raises(DatasetError, match="unknown dataset format.*csv"):
        load_dataset(path)


# ---------------------------------------------------------------------------------------------- SB3 replay buffers
OBS_SPACE = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT_SPACE = spaces.Box(-2, 2, (2,), np.float32)


def fill_buffer(buffer: ReplayBuffer, n_steps: int, episode_length: int, terminal_every: int = 0, seed: int = 0):
    """Add ``n_steps`` steps from ``buffer.n_envs`` fake envs whose observation encodes (env, episode, t)."""
    rng = np.random.default_rng(seed)
    n_envs = buffer.n_envs
    t = np.zeros(n_envs, int) + np.arange(n_envs)  # envs out of phase
    episode = np.zeros(n_envs, int)

    def observe(t, episode):
        return np.stack([np.arange(n_envs), episode, t], axis=1).astype(np.float32)

    obs = observe(t, episode)
    truth = []  # (env, obs, action, reward, next_obs, terminated, truncated)
    for _ in range(n_steps):
        actions = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
        rewards = rng.normal(size=n_envs).astype(np.float32)
        next_t = t + 1
        terminated = np.array([terminal_every > 0 and (e + 1) % terminal_every == 0 for e in episode]) & (
            next_t % episode_length == 0
        )
        truncated = (next_t % episode_length == 0) & ~terminated
        done = terminated | truncated
        real_next = observe(next_t, episode)
        infos = [{"TimeLimit.truncated": bool(truncated[i]), "terminal_observation": real_next[i]} for i in range(n_envs)]
        buffer.add(obs, real_next, actions, rewards, done, infos)
        for i in range(n_envs):
            truth.append((i, obs[i], actions[i], rewards[i], real_next[i], terminated[i], truncated[i]))
        episode = np.where(done, episode + 1, episode)
        t = np.where(done, 0, next_t)
        obs = observe(t, episode)
    return truth


@pytest.mark.parametrize("n_envs", [1, 3])
def test_a_replay_buffer_becomes_a_dataset_with_terminations_and_truncations_apart(n_envs):
    buffer = ReplayBuffer(100, OBS_SPACE, ACT_SPACE, n_envs=n_envs, handle_timeout_termination=True)
    truth = fill_buffer(buffer, 20, episode_length=6, terminal_every=2)
    dataset = from_replay_buffer(buffer)
    assert dataset.n_transitions == 20 * n_envs
    ordered = sorted(truth, key=lambda step: step[0])  # env streams one after the other, in time order
    rows = dataset.observation_rows()
    np.testing.assert_array_equal(dataset.observations[rows], [step[1] for step in ordered])
    np.testing.assert_array_equal(dataset.observations[rows + 1], [step[4] for step in ordered])
    np.testing.assert_allclose(dataset.actions, [2 * step[2] for step in ordered], atol=1e-6)  # unscaled to [-2, 2]
    np.testing.assert_array_equal(dataset.rewards, [step[3] for step in ordered])
    np.testing.assert_array_equal(dataset.terminations, [step[5] for step in ordered])
    # each env's stream stops mid-episode: its last step is a truncation
    expected_truncations = np.array([step[6] for step in ordered])
    expected_truncations[np.arange(1, n_envs + 1) * 20 - 1] |= ~dataset.terminations[np.arange(1, n_envs + 1) * 20 - 1]
    np.testing.assert_array_equal(dataset.truncations, expected_truncations)
    assert dataset.terminations.any() and dataset.truncations.any()


def test_a_wrapped_replay_buffer_starts_from_its_oldest_step():
    buffer = ReplayBuffer(10, OBS_SPACE, ACT_SPACE, handle_timeout_termination=True)
    truth = fill_buffer(buffer, 23, episode_length=4)
    dataset = from_replay_buffer(buffer)
    assert dataset.n_transitions == 10
    np.testing.assert_array_equal(dataset.observations[dataset.observation_rows()], [step[1] for step in truth[-10:]])


def test_an_optimize_memory_usage_buffer_keeps_every_step_with_exact_bootstrap_targets():
    # SB3 forbids optimize_memory_usage with handle_timeout_termination: every end is read as terminal
    buffer = ReplayBuffer(100, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, handle_timeout_termination=False)
    truth = fill_buffer(buffer, 30, episode_length=5, terminal_every=1)
    with pytest.warns(UserWarning, match="handle_timeout_termination=False"):
        dataset = from_replay_buffer(buffer)
    assert dataset.n_transitions == 30  # the last step too: its next observation is the row after it
    np.testing.assert_array_equal(dataset.episode_lengths, [5] * 6)
    np.testing.assert_array_equal(dataset.episode_terminated, [True] * 6)
    rows = dataset.observation_rows()
    np.testing.assert_array_equal(dataset.observations[rows], [step[1] for step in truth])
    bootstrapped = ~dataset.terminations  # the lost final observations are never bootstrapped from
    expected_next = np.array([step[4] for step in truth])
    np.testing.assert_array_equal(dataset.observations[rows + 1][bootstrapped], expected_next[bootstrapped])


def test_a_wrapped_optimize_memory_usage_buffer_skips_the_overwritten_row():
    buffer = ReplayBuffer(10, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, handle_timeout_termination=False)
    truth = fill_buffer(buffer, 24, episode_length=100)
    dataset = from_replay_buffer(buffer)
    assert dataset.n_transitions == 9
    rows = dataset.observation_rows()
    np.testing.assert_array_equal(dataset.observations[rows], [step[1] for step in truth[-9:]])
    np.testing.assert_array_equal(dataset.observations[rows + 1], [step[4] for step in truth[-9:]])


def test_without_timeouts_every_done_is_a_termination_with_a_warning():
    buffer = ReplayBuffer(100, OBS_SPACE, ACT_SPACE, handle_timeout_termination=False)
    fill_buffer(buffer, 12, episode_length=5)
    with pytest.warns(UserWarning, match="handle_timeout_termination=False"):
        dataset = from_replay_buffer(buffer)
    np.testing.assert_array_equal(dataset.episode_terminated, [True, True, False])


def test_a_dict_replay_buffer_becomes_a_dict_dataset():
    obs_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,), np.float32), "b": spaces.Box(-1, 1, (1,), np.float32)})
    buffer = DictReplayBuffer(50, obs_space, ACT_SPACE, handle_timeout_termination=True)
    for t in range(7):
        obs = {"a": np.full((1, 2), t, np.float32), "b": np.full((1, 1), -t, np.float32)}
        nxt = {"a": np.full((1, 2), t + 1, np.float32), "b": np.full((1, 1), -t - 1, np.float32)}
        buffer.add(obs, nxt, np.zeros((1, 2), np.float32), np.ones(1), np.array([t == 3]), [{"TimeLimit.truncated": t == 3}])
    dataset = from_replay_buffer(buffer)
    np.testing.assert_array_equal(dataset.episode_lengths, [4, 3])
    np.testing.assert_array_equal(dataset.observations["a"][:, 0], [0, 1, 2, 3, 4, 4, 5, 6, 7])


@settings(max_examples=40, deadline=None)
@given(
    n_envs=st.integers(1, 3),
    buffer_size=st.integers(2, 30),
    n_steps=st.integers(1, 45),
    episode_length=st.integers(1, 7),
    terminal_every=st.integers(0, 3),
)
def test_any_replay_buffer_becomes_the_last_steps_of_each_env_in_order(
    n_envs, buffer_size, n_steps, episode_length, terminal_every
):
    buffer = ReplayBuffer(buffer_size, OBS_SPACE, ACT_SPACE, n_envs=n_envs, handle_timeout_termination=True)
    truth = fill_buffer(buffer, n_steps, episode_length, terminal_every)
    dataset = from_replay_buffer(buffer)
    kept = min(n_steps, buffer.buffer_size)  # SB3 splits buffer_size between the envs
    expected = [step for env in range(n_envs) for step in [s for s in truth if s[0] == env][-kept:]]
    assert dataset.n_transitions == len(expected)
    rows = dataset.observation_rows()
    np.testing.assert_array_equal(dataset.observations[rows], [step[1] for step in expected])
    np.testing.assert_array_equal(dataset.observations[rows + 1], [step[4] for step in expected])
    np.testing.assert_array_equal(dataset.terminations, [step[5] for step in expected])
    stream_ends = np.arange(1, n_envs + 1) * kept - 1
    truncations = np.array([step[6] for step in expected])
    truncations[stream_ends] |= ~dataset.terminations[stream_ends]
    np.testing.assert_array_equal(dataset.truncations, truncations)


def test_an_empty_replay_buffer_is_an_error_naming_the_buffer():
    with pytest.raises(DatasetError, match="buffer: .*no transitions"):
        from_replay_buffer(ReplayBuffer(10, OBS_SPACE, ACT_SPACE))


def test_a_save_replay_buffer_file_loads_in_one_line(tmp_path):
    from stable_baselines3.common.save_util import save_to_pkl

    buffer = ReplayBuffer(50, OBS_SPACE, ACT_SPACE, handle_timeout_termination=True)
    fill_buffer(buffer, 12, episode_length=5)
    save_to_pkl(tmp_path / "replay.pkl", buffer)
    assert_same(from_replay_buffer(buffer), load_dataset(tmp_path / "replay.pkl"))
    assert_same(from_replay_buffer(buffer), load_dataset(buffer))


def test_a_damaged_replay_buffer_file_is_an_error_naming_the_file(tmp_path):
    (tmp_path / "bad.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(DatasetError, match="bad.pkl.*truncated, corrupt"):
        load_dataset(tmp_path / "bad.pkl")
    (tmp_path / "other.pkl").write_bytes(pickle.dumps({"not": "a buffer"}))
    with pytest.raises(DatasetError, match="other.pkl.*not an SB3 ReplayBuffer"):
        load_dataset(tmp_path / "other.pkl")


# ---------------------------------------------------------------------------------------------- minari
minari = pytest.importorskip("minari")


@pytest.fixture
def minari_store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.mark.parametrize("dict_obs", [False, True])
def test_minari_round_trip_opens_with_minari_and_keeps_every_field(minari_store, dict_obs):
    from sb3_crr.datasets import read_minari, write_minari

    dataset = make_dataset(dict_obs=dict_obs)
    with pytest.warns(UserWarning, match="test/tiny-v0.*without an env spec"):  # the card names an env gym lacks
        write_minari(dataset, "sb3crr/tiny-v0")
    native = minari.load_dataset("sb3crr/tiny-v0")
    assert native.total_steps == dataset.n_transitions and native.total_episodes == dataset.n_episodes
    for source in ("sb3crr/tiny-v0", minari_store / "sb3crr" / "tiny-v0", native):
        loaded = load_dataset(source)
        assert_same(dataset, loaded)
        assert loaded.metadata["env_id"] == "test/tiny-v0"
    assert read_minari("sb3crr/tiny-v0").metadata["minari_dataset_id"] == "sb3crr/tiny-v0"


def test_a_minari_id_not_in_the_local_store_says_where_it_looked_and_how_to_download(minari_store):
    with pytest.raises(DatasetError, match=r"'D4RL/door/human-v2'.*looked in .*minari.*minari download D4RL/door/human-v2"):
        load_dataset("D4RL/door/human-v2")


def test_without_minari_the_error_names_the_extra(monkeypatch):
    import sys

    from sb3_crr.datasets.minari_format import read_minari

    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(ImportError, match=r"pip install sb3-crr\[minari\]"):
        read_minari("D4RL/door/human-v2")


@settings(max_examples=40, deadline=None)
@given(buffer_size=st.integers(2, 30), n_steps=st.integers(2, 45), episode_length=st.integers(1, 7))
def test_any_optimize_memory_usage_buffer_keeps_exact_bootstrap_targets(buffer_size, n_steps, episode_length):
    buffer = ReplayBuffer(buffer_size, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, handle_timeout_termination=False)
    truth = fill_buffer(buffer, n_steps, episode_length)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # no timeouts recorded: every done is read as terminal
        dataset = from_replay_buffer(buffer)
    expected = truth[-(buffer_size - 1) :] if n_steps >= buffer_size else truth
    assert dataset.n_transitions == len(expected)
    rows = dataset.observation_rows()
    np.testing.assert_array_equal(dataset.observations[rows], [step[1] for step in expected])
    np.testing.assert_array_equal(dataset.terminations, [step[5] or step[6] for step in expected])
    bootstrapped = ~dataset.terminations
    np.testing.assert_array_equal(
        dataset.observations[rows + 1][bootstrapped], np.array([step[4] for step in expected])[bootstrapped]
    )
