import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY, make_dataset

from sb3_crr import CRR, OfflineDataset
from sb3_crr.datasets import DatasetError
from sb3_crr.evaluation import evaluate


def test_training_needs_no_env_when_the_dataset_has_the_spaces(dataset):
    model = CRR("MlpPolicy", None, dataset=dataset, batch_size=16, seed=0, policy_kwargs=TINY)
    assert model.env is None
    assert model.observation_space == dataset.observation_space and model.action_space == dataset.action_space
    model.learn(10)
    action, _ = model.predict(dataset.observations[0])
    assert action.shape == (1,)


def test_the_datasets_own_env_is_made_when_its_metadata_names_one():
    ds = make_dataset(obs_dim=3, action_dim=1)
    env = gym.make("Pendulum-v1")
    ds = OfflineDataset(
        np.zeros((ds.observations.shape[0], 3), np.float32),
        ds.actions * 2,
        ds.rewards - 8,
        ds.terminations,
        ds.truncations,
        observation_space=env.observation_space,
        action_space=env.action_space,
        metadata={"env_id": "Pendulum-v1"},
    )
    model = CRR("MlpPolicy", None, dataset=ds, batch_size=16, seed=0, policy_kwargs=dict(TINY, v_min=-800, v_max=0))
    assert model.get_env() is not None
    assert evaluate(model, model.get_env(), n_episodes=1).lengths[0] == 200


def test_no_env_and_no_dataset_is_a_clear_error():
    with pytest.raises(ValueError, match="needs an env or a dataset"):
        CRR("MlpPolicy", None)


def test_a_batch_size_below_one_is_a_clear_error(dataset):
    for batch_size in (0, -4, 2.5):
        with pytest.raises(ValueError, match=f"batch_size must be a whole number >= 1, got {batch_size}"):
            CRR("MlpPolicy", None, dataset=dataset, batch_size=batch_size, policy_kwargs=TINY)


def test_data_without_action_bounds_warns_that_actions_are_not_clipped(dataset):
    with pytest.warns(UserWarning, match=r"is unbounded .* so actions are not clipped"):
        CRR("MlpPolicy", None, dataset=dataset, policy_kwargs=TINY)  # arrays alone: Box(-inf, inf)
    bounded = dataclasses.replace(dataset, action_space=gym.spaces.Box(-1, 1, (1,), np.float32))  # the fix it names
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*unbounded")
        CRR("MlpPolicy", None, dataset=bounded, policy_kwargs=TINY)


def test_loading_another_algorithms_file_names_the_class_that_loads_it(dataset, tmp_path):
    from sb3_crr import D4PG

    bounded = dataclasses.replace(dataset, action_space=gym.spaces.Box(-1, 1, (1,), np.float32))
    D4PG("MlpPolicy", None, dataset=bounded, batch_size=8, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "d4pg")
    with pytest.raises(ValueError, match=r"holds a D4PG model, which CRR.load cannot read; load it with sb3_crr.D4PG.load"):
        CRR.load(tmp_path / "d4pg.zip")
    assert isinstance(D4PG.load(tmp_path / "d4pg.zip"), D4PG)


def test_channel_last_image_data_without_env_gets_sb3s_channel_first_space():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (2 * 11, 36, 36, 3), dtype=np.uint8)
    ds = OfflineDataset(
        images,
        rng.uniform(-1, 1, (20, 1)).astype(np.float32),
        np.ones(20, np.float32),
        np.r_[np.zeros(9, bool), True, np.zeros(9, bool), True],
        np.zeros(20, bool),
        observation_space=gym.spaces.Box(0, 255, (36, 36, 3), np.uint8),
        action_space=gym.spaces.Box(-1, 1, (1,), np.float32),
    )
    model = CRR(
        "CnnPolicy",
        None,
        dataset=ds,
        batch_size=4,
        seed=0,
        policy_kwargs=dict(TINY, features_extractor_kwargs=dict(features_dim=8)),
    )
    assert model.observation_space.shape == (3, 36, 36)
    assert model.replay_buffer.observations.shape == (22, 3, 36, 36)
    model.learn(2)
    assert th.isfinite(model.policy.actor.means.weight).all()


def test_dict_data_with_a_key_the_env_lacks_is_an_error_naming_the_keys():
    n, rng = 40, np.random.default_rng(0)
    observations = {key: rng.standard_normal((n + 1, 2)).astype(np.float32) for key in "abc"}
    actions = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    data = OfflineDataset(observations, actions, np.ones(n, np.float32), np.arange(n) == n - 1, np.zeros(n, bool))

    class TwoKeys(gym.Env):
        observation_space = gym.spaces.Dict({key: gym.spaces.Box(-np.inf, np.inf, (2,), np.float32) for key in "ab"})
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    with pytest.raises(DatasetError, match=r"keys \['a', 'b'\], the dataset has \['a', 'b', 'c'\]"):
        CRR("MultiInputPolicy", TwoKeys(), dataset=data, batch_size=8, policy_kwargs=TINY)


def test_save_and_load_replay_buffer_round_trip_the_dataset(dataset, tmp_path):
    model = CRR("MlpPolicy", None, dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    model.save_replay_buffer(tmp_path / "buffer")  # an offline model's replay buffer is its dataset: a .npz
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model")
    loaded.load_replay_buffer(tmp_path / "buffer")
    for field in ("observations", "actions", "rewards", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(loaded.dataset, field), getattr(dataset, field))
    assert loaded.learn(3, reset_num_timesteps=False).num_timesteps == 3
    with pytest.raises(ValueError, match="has no dataset to save"):
        CRR.load(tmp_path / "model").save_replay_buffer(tmp_path / "nothing")
