"""OfflineDataset: structure, validation errors (one test per bad input), statistics, and the episode-layout property."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_crr.datasets import (
    DatasetError,
    OfflineDataset,
    check_reward_support,
    implied_support,
    load_dataset,
    observation_statistics,
    scale_rewards,
)


def make_dataset(
    lengths: tuple[int, ...] = (3, 5, 2),
    terminated: tuple[bool, ...] | None = None,
    obs_dim: int = 3,
    act_dim: int = 2,
    dict_obs: bool = False,
    seed: int = 0,
) -> OfflineDataset:
    """A small random dataset; episode ``e`` has ``lengths[e]`` steps and terminates when ``terminated[e]``."""
    rng = np.random.default_rng(seed)
    terminated = terminated if terminated is not None else tuple(i % 2 == 0 for i in range(len(lengths)))
    n, n_episodes = sum(lengths), len(lengths)
    ends = np.cumsum(lengths) - 1
    terminations, truncations = np.zeros(n, bool), np.zeros(n, bool)
    terminations[ends[np.array(terminated, bool)]] = True
    truncations[ends[~np.array(terminated, bool)]] = True
    observations: np.ndarray | dict[str, np.ndarray] = rng.normal(size=(n + n_episodes, obs_dim)).astype(np.float32)
    if dict_obs:
        observations = {"position": observations, "goal": rng.normal(size=(n + n_episodes, 2)).astype(np.float32)}
    return OfflineDataset(
        observations,
        rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        terminations,
        truncations,
        observation_space=None,
        action_space=spaces.Box(-1, 1, (act_dim,), np.float32),
        metadata={"env_id": "test/tiny-v0"},
    )


def test_episode_structure_follows_the_minari_layout():
    dataset = make_dataset((3, 5, 2), (True, False, True))
    assert dataset.n_transitions == 10 and dataset.n_episodes == 3
    np.testing.assert_array_equal(dataset.episode_ends, [3, 8, 10])
    np.testing.assert_array_equal(dataset.episode_lengths, [3, 5, 2])
    np.testing.assert_array_equal(dataset.episode_terminated, [True, False, True])
    # episode e's rows start e rows later than its transitions: each episode keeps its final observation
    np.testing.assert_array_equal(dataset.observation_rows(), [0, 1, 2, 4, 5, 6, 7, 8, 10, 11])
    assert np.isclose(dataset.episode_returns[1], dataset.rewards[3:8].sum())


# ---------------------------------------------------------------------------------------------- one test per bad input
def test_empty_dataset_is_an_error_naming_actions():
    with pytest.raises(DatasetError, match="actions.*empty"):
        OfflineDataset(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), np.zeros(0, bool))


@pytest.mark.parametrize("field", ["rewards", "terminations", "truncations"])
def test_arrays_of_different_lengths_are_an_error_naming_the_field(field):
    dataset = make_dataset()
    arrays = dict(rewards=dataset.rewards, terminations=dataset.terminations, truncations=dataset.truncations)
    arrays[field] = arrays[field][:-1]
    with pytest.raises(DatasetError, match=field):
        OfflineDataset(dataset.observations, dataset.actions, **arrays)


def test_rewards_in_one_column_are_an_error_naming_the_reshape():
    dataset = make_dataset()
    with pytest.raises(DatasetError, match=r"rewards: shape \(10, 1\), one column of 10 rows.*rewards.reshape\(-1\)"):
        dataclasses.replace(dataset, rewards=dataset.rewards[:, None])


def test_observation_rows_not_matching_the_episodes_are_an_error_naming_observations():
    dataset = make_dataset()
    with pytest.raises(DatasetError, match="observations.*rows"):
        OfflineDataset(dataset.observations[:-1], dataset.actions, dataset.rewards, dataset.terminations, dataset.truncations)


@pytest.mark.parametrize("field", ["observations", "actions", "rewards"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_is_an_error_naming_the_field(field, bad):
    dataset = make_dataset()
    arrays = dict(observations=dataset.observations.copy(), actions=dataset.actions.copy(), rewards=dataset.rewards.copy())
    arrays[field].reshape(len(arrays[field]), -1)[4, 0] = bad
    with pytest.raises(DatasetError, match=f"{field}.*NaN or inf.*row 4"):
        OfflineDataset(terminations=dataset.terminations, truncations=dataset.truncations, **arrays)


def test_nan_in_a_dict_observation_key_names_the_key():
    dataset = make_dataset(dict_obs=True)
    observations = {key: value.copy() for key, value in dataset.observations.items()}
    observations["goal"][2, 1] = np.nan
    with pytest.raises(DatasetError, match=r"observations\['goal'\]"):
        OfflineDataset(observations, dataset.actions, dataset.rewards, dataset.terminations, dataset.truncations)


def test_unterminated_last_episode_is_truncated_with_a_warning():
    dataset = make_dataset((3, 4), (True, False))
    truncations = dataset.truncations.copy()
    truncations[-1] = False
    with pytest.warns(UserWarning, match="treated as truncated"):
        fixed = OfflineDataset(dataset.observations, dataset.actions, dataset.rewards, dataset.terminations, truncations)
    assert fixed.truncations[-1] and not fixed.terminations[-1] and fixed.n_episodes == 2


def test_non_boolean_flags_are_an_error_naming_the_field():
    dataset = make_dataset()
    with pytest.raises(DatasetError, match="terminations.*0/1"):
        OfflineDataset(dataset.observations, dataset.actions, dataset.rewards, dataset.terminations * 2.5, dataset.truncations)


def test_observation_shape_not_matching_the_env_is_an_error_naming_observations():
    dataset = make_dataset(obs_dim=3)
    with pytest.raises(DatasetError, match=r"observations: shape \(3,\)"):
        dataset.check_spaces(spaces.Box(-np.inf, np.inf, (4,), np.float32), dataset.action_space)


def test_action_shape_not_matching_the_env_is_an_error_naming_actions():
    dataset = make_dataset(act_dim=2)
    with pytest.raises(DatasetError, match=r"actions: shape \(2,\)"):
        dataset.check_spaces(dataset.observation_space, spaces.Box(-1, 1, (3,), np.float32))


def test_observation_dtype_not_matching_the_env_is_an_error_naming_observations():
    dataset = make_dataset()
    with pytest.raises(DatasetError, match="observations: dtype float32"):
        dataset.check_spaces(spaces.Box(0, 255, (3,), np.uint8), dataset.action_space)


def test_dict_observations_against_a_box_env_is_an_error_naming_observations():
    dataset = make_dataset(dict_obs=True)
    with pytest.raises(DatasetError, match="observations: the dataset has Dict"):
        dataset.check_spaces(spaces.Box(-np.inf, np.inf, (3,), np.float32), dataset.action_space)


def test_actions_outside_the_bounds_are_an_error_naming_actions():
    dataset = make_dataset()
    dataset.actions = dataset.actions * 3.0
    route = r"check_spaces\(env.observation_space, env.action_space, rescale_actions=True\)"  # a call the user can make
    with pytest.raises(DatasetError, match="actions: .*outside.*" + route):
        dataset.check_spaces(dataset.observation_space, spaces.Box(-1, 1, (2,), np.float32))


def test_float_actions_of_one_number_per_step_are_an_error_naming_the_reshape():
    dataset = make_dataset()
    with pytest.raises(DatasetError, match=r"actions: shape \(\d+,\), one number per step.*actions\[:, None\]"):
        dataclasses.replace(dataset, actions=dataset.actions[:, 0], action_space=None)
    assert dataclasses.replace(dataset, actions=dataset.actions[:, :1], action_space=None).action_space.shape == (1,)


def test_actions_outside_the_bounds_are_rescaled_only_when_asked():
    dataset = make_dataset()
    dataset.actions = (dataset.actions * 3.0 + 1.0).astype(np.float32)
    dataset.check_spaces(dataset.observation_space, spaces.Box(-1, 1, (2,), np.float32), rescale_actions=True)
    assert dataset.actions.min() >= -1 and dataset.actions.max() <= 1 and dataset.actions.dtype == np.float32
    np.testing.assert_allclose(dataset.actions.min(axis=0), -1, atol=1e-6)
    np.testing.assert_allclose(dataset.actions.max(axis=0), 1, atol=1e-6)
    assert "rescaled_actions_from" in dataset.metadata


def test_rewards_outside_the_critic_support_warn_with_the_support_that_fits():
    dataset = make_dataset()
    dataset.rewards = np.full_like(dataset.rewards, 2.0)
    with pytest.warns(UserWarning, match=r"rewards: .*v_max=200"):
        assert not check_reward_support(dataset, gamma=0.99, v_min=0.0, v_max=100.0)
    assert check_reward_support(dataset, gamma=0.99, v_min=0.0, v_max=200.0)
    assert implied_support(dataset, 0.9) == pytest.approx((0.0, 20.0))


def test_negative_rewards_need_a_negative_v_min():
    dataset = make_dataset()
    dataset.rewards = np.full_like(dataset.rewards, -1.0)
    with pytest.warns(UserWarning, match=r"v_min=-100"):
        check_reward_support(dataset, gamma=0.99, v_min=0.0, v_max=100.0)


def test_an_unloadable_object_is_an_error_naming_the_dataset():
    with pytest.raises(DatasetError, match="dataset: cannot load a int"):
        load_dataset(42)


# ---------------------------------------------------------------------------------------------- statistics
def test_observation_statistics_cover_every_row_and_centre_a_constant_feature_only():
    dataset = make_dataset()
    dataset.observations[:, 1] = 5.0
    mean, std = observation_statistics(dataset)
    np.testing.assert_allclose(mean, dataset.observations.mean(axis=0), rtol=1e-5)
    assert mean.dtype == np.float32 and std.shape == (3,)
    # constant in the data: scale 1, so a departure from 5 at evaluation stays its own size (not 1e6 times it)
    assert std[1] == 1.0 and std[0] == pytest.approx(dataset.observations[:, 0].std(), rel=1e-5)


def test_observation_statistics_of_dict_observations_are_per_key():
    mean, std = observation_statistics(make_dataset(dict_obs=True))
    assert set(mean) == set(std) == {"position", "goal"} and mean["goal"].shape == (2,)


def test_scale_rewards_records_the_transform_and_leaves_the_original_alone():
    dataset = make_dataset()
    scaled = scale_rewards(scale_rewards(dataset, 2.0, 1.0), 0.5)
    np.testing.assert_allclose(scaled.rewards, dataset.rewards + 0.5, rtol=1e-6)
    assert scaled.metadata["reward_transform"] == {"scale": 1.0, "shift": 0.5} and "reward_transform" not in dataset.metadata
    with pytest.raises(ValueError, match="scale"):
        scale_rewards(dataset, -1.0)


# ---------------------------------------------------------------------------------------------- property
layouts = st.lists(st.tuples(st.integers(1, 6), st.booleans()), min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(layout=layouts, dict_obs=st.booleans())
def test_random_episode_layouts_survive_from_transitions_and_save_load(layout, dict_obs, tmp_path_factory):
    lengths = tuple(length for length, _ in layout)
    terminated = tuple(flag for _, flag in layout)
    dataset = make_dataset(lengths, terminated, dict_obs=dict_obs)
    rows = dataset.observation_rows()

    def take(index):
        if dict_obs:
            return {key: value[index] for key, value in dataset.observations.items()}
        return dataset.observations[index]

    rebuilt = OfflineDataset.from_transitions(
        take(rows), dataset.actions, dataset.rewards, take(rows + 1), dataset.terminations, dataset.truncations
    )
    path = tmp_path_factory.mktemp("layout") / "dataset.npz"
    dataset.save(path)
    loaded = OfflineDataset.load(path)
    for other in (rebuilt, loaded):
        np.testing.assert_array_equal(other.episode_ends, np.cumsum(lengths))
        np.testing.assert_array_equal(other.episode_terminated, terminated)
        np.testing.assert_array_equal(other.observation_rows(), rows)
        np.testing.assert_array_equal(other.actions, dataset.actions)
        np.testing.assert_array_equal(other.rewards, dataset.rewards)
        if dict_obs:
            for key in dataset.observations:
                np.testing.assert_array_equal(other.observations[key], dataset.observations[key])
        else:
            np.testing.assert_array_equal(other.observations, dataset.observations)
    assert loaded.metadata == dataset.metadata
    assert loaded.action_space == dataset.action_space


def test_from_transitions_splits_an_episode_whose_next_observation_jumps_with_a_warning():
    dataset = make_dataset((6,), (True,))
    rows = dataset.observation_rows()
    observations, next_observations = dataset.observations[rows], dataset.observations[rows + 1].copy()
    next_observations[2] += 1.0  # step 2 does not lead to step 3
    with pytest.warns(UserWarning, match="next_observations: at 1 step"):
        split = OfflineDataset.from_transitions(
            observations, dataset.actions, dataset.rewards, next_observations, dataset.terminations, dataset.truncations
        )
    np.testing.assert_array_equal(split.episode_lengths, [3, 3])
    np.testing.assert_array_equal(split.episode_terminated, [False, True])


def test_observations_outside_finite_env_bounds_warn_naming_observations():
    dataset = make_dataset()
    dataset.observations[5, 2] = 7.0
    with pytest.warns(UserWarning, match="observations: 1 rows .*row 5.* outside the env's observation bounds"):
        dataset.check_spaces(spaces.Box(-5, 5, (3,), np.float32), dataset.action_space)
    # the message gives the bounds of the element outside them, not the extremes over all dimensions
    wide = spaces.Box(np.array([-5, -100, -5], np.float32), np.array([100, 5, 5], np.float32))
    with pytest.warns(UserWarning, match=r"bounds \(there: dimension 2 is 7, outside \[-5, 5\]\)"):
        dataset.check_spaces(wide, dataset.action_space)


def test_discrete_actions_outside_the_env_are_an_error_naming_actions():
    dataset = make_dataset()
    discrete = OfflineDataset(
        dataset.observations, np.arange(10) % 4, dataset.rewards, dataset.terminations, dataset.truncations
    )
    discrete.check_spaces(dataset.observation_space, spaces.Discrete(4))
    with pytest.raises(DatasetError, match=r"actions: .*Discrete\(3\).*\[0, 2\]"):
        discrete.check_spaces(dataset.observation_space, spaces.Discrete(3))


def test_support_of_terminating_episodes_is_bounded_by_the_longest_episode():
    dataset = make_dataset()
    n = dataset.n_transitions
    lengths = dataset.episode_lengths
    terminations = np.zeros(n, bool)
    terminations[np.cumsum(lengths) - 1] = True  # every episode terminates: nothing bootstraps past the data
    terminated = OfflineDataset(dataset.observations, dataset.actions, np.ones(n), terminations, np.zeros(n, bool))
    horizon = (1 - 0.9 ** int(lengths.max())) / (1 - 0.9)
    assert implied_support(terminated, 0.9) == pytest.approx((0.0, horizon))
    truncated = OfflineDataset(dataset.observations, dataset.actions, np.ones(n), np.zeros(n, bool), terminations)
    assert implied_support(truncated, 0.9) == pytest.approx((0.0, 10.0))  # truncations bootstrap: infinite horizon


def test_infos_keep_one_row_per_transition_survive_save_and_give_episode_successes(tmp_path):
    from sb3_crr.datasets.info import describe

    success = np.zeros(20, bool)
    success[[4, 13]] = True  # the last step of episode 0; a step inside episode 2, which ends unsuccessful
    dataset = dataclasses.replace(make_dataset((5, 5, 5, 5)), infos={"is_success": success})
    np.testing.assert_array_equal(dataset.episode_successes, [True, False, False, False])
    assert "success rate     0.250" in describe(dataset)
    dataset.save(tmp_path / "d.npz")
    np.testing.assert_array_equal(OfflineDataset.load(tmp_path / "d.npz").infos["is_success"], success)
    assert make_dataset().episode_successes is None
    with pytest.raises(DatasetError, match=r"infos\['is_success'\]: 19 rows, but the dataset has 20 transitions"):
        dataclasses.replace(dataset, infos={"is_success": success[:19]})
    # they follow the dataset through selection, reward scaling and HDF5, flat or by episodes
    np.testing.assert_array_equal(dataset.select_episodes([0, 2]).infos["is_success"], success[np.r_[0:5, 10:15]])
    np.testing.assert_array_equal(scale_rewards(dataset, 0.5).infos["is_success"], success)
    pytest.importorskip("h5py")
    from sb3_crr.datasets import write_hdf5

    for layout in ("d4rl", "episodes"):
        write_hdf5(dataset, tmp_path / f"{layout}.hdf5", layout=layout)
        np.testing.assert_array_equal(load_dataset(tmp_path / f"{layout}.hdf5").infos["is_success"], success)


def test_integer_rewards_scale_to_floats_and_integer_box_bounds_survive_a_save(tmp_path):
    base = make_dataset((3, 3))
    counted = dataclasses.replace(base, rewards=np.array([1, 2, 3, 1, 2, 3], dtype=np.int64))
    np.testing.assert_allclose(scale_rewards(counted, 0.5).rewards, [0.5, 1.0, 1.5, 0.5, 1.0, 1.5])
    wide = spaces.Box(np.iinfo(np.int64).min, np.iinfo(np.int64).max, (3,), np.int64)
    integers = dataclasses.replace(base, observations=base.observations.astype(np.int64), observation_space=wide)
    integers.save(tmp_path / "ints.npz")
    loaded = OfflineDataset.load(tmp_path / "ints.npz").observation_space
    assert loaded == wide and loaded.high[0] == np.iinfo(np.int64).max


def test_metadata_with_numpy_values_saves_as_plain_json_and_other_objects_are_a_clear_error(tmp_path):
    dataset = dataclasses.replace(make_dataset(), metadata={"gamma": np.float32(0.5), "n": np.int64(3), "seeds": np.arange(2)})
    dataset.save(tmp_path / "d.npz")
    assert OfflineDataset.load(tmp_path / "d.npz").metadata == {"gamma": 0.5, "n": 3, "seeds": [0, 1]}
    with pytest.raises(DatasetError, match="metadata: .* saved as JSON"):
        dataclasses.replace(dataset, metadata={"policy": object()}).save(tmp_path / "e.npz")


def test_the_summary_names_the_horizon_behind_the_critic_support():
    from sb3_crr.datasets.info import describe

    terminating = make_dataset(lengths=(3, 5, 2), terminated=(True, True, True))
    assert "v_max >= " in describe(terminating) and "r (1 - gamma^T) / (1 - gamma), T = 5: every episode" in describe(
        terminating
    )
    assert "(gamma=0.99: r / (1 - gamma))" in describe(make_dataset())
