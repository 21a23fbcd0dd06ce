"""Dataset generation (replay of a behaviour agent, rollouts of a saved model), ``datasets info``, the embedded dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_crr.datasets import embedded_dataset_path, load_dataset, load_embedded
from sb3_crr.datasets.collect import collect_replay, main, rollout_policy
from sb3_crr.datasets.info import main as info_main
from sb3_crr.envs import make_env

th.set_num_threads(1)
ENV_ID = "dm_control/cartpole-swingup-v0"
SHORT = dict(max_episode_steps=40)  # a time limit shorter than dm-control's 1000 steps: several episodes, fast
TINY = dict(learning_starts=50, batch_size=16, policy_kwargs=dict(net_arch=[16, 16]))


@pytest.mark.parametrize("algo", ["SAC", "TD3"])
def test_collect_replay_logs_every_step_with_truncations_and_a_dataset_card(algo):
    dataset, model = collect_replay(
        ENV_ID, 130, algo, seed=1, action_noise=0.1, hyperparams=TINY, progress_bar=False, env_kwargs=SHORT
    )
    assert dataset.n_transitions == 130 and dataset.n_episodes == 4
    np.testing.assert_array_equal(dataset.episode_lengths, [40, 40, 40, 10])
    assert not dataset.terminations.any()  # cartpole never terminates; its episodes are time limits
    assert dataset.observations.dtype == np.float32 and dataset.actions.dtype == np.float32
    env = make_env(ENV_ID)
    dataset.check_spaces(env.observation_space, env.action_space)
    card = dataset.metadata
    assert card["env_id"] == ENV_ID and card["behaviour_algo"] == algo and card["seed"] == 1
    assert card["behaviour_hyperparams"]["policy_kwargs"]["net_arch"] == [16, 16]
    assert card["action_noise_std"] == 0.1 and card["steps"] == 130
    assert card["episode_returns"]["max"] == pytest.approx(dataset.episode_returns.max())
    assert {"stable-baselines3", "torch", "gymnasium", "shimmy", "dm-control"} <= set(card["package_versions"])


def test_collect_replay_refuses_to_let_the_buffer_forget_steps():
    with pytest.raises(ValueError, match="buffer_size"):
        collect_replay(ENV_ID, 100, hyperparams=dict(buffer_size=10), progress_bar=False)


def test_rollout_policy_runs_whole_episodes_per_noise_level(tmp_path):
    _, model = collect_replay(ENV_ID, 60, hyperparams=TINY, progress_bar=False, env_kwargs=SHORT)
    model.save(tmp_path / "behaviour.zip")
    assert load_dataset(model).n_transitions == 60  # an off-policy model's replay is a dataset in one line
    dataset = rollout_policy(tmp_path / "behaviour.zip", ENV_ID, 60, (0.0, 0.5), seed=2, progress_bar=False, env_kwargs=SHORT)
    assert dataset.n_transitions == 80 and dataset.n_episodes == 2  # 30 steps per level, rounded up to an episode
    assert dataset.metadata["noise_levels"] == [0.0, 0.5] and dataset.metadata["behaviour_algo"] == "SAC"
    assert dataset.actions.min() >= -1 and dataset.actions.max() <= 1
    # the noiseless level repeats the model's deterministic action
    first = dataset.observations[0]
    np.testing.assert_allclose(dataset.actions[0], model.predict(first, deterministic=True)[0], atol=1e-6)


def test_rollouts_of_this_packages_models_name_their_class_and_discrete_ones_refuse_gaussian_noise(tmp_path):
    from sb3_crr import CRR

    discrete = collect_replay("CartPole-v1", 60, "DQN", hyperparams=dict(learning_starts=20, batch_size=16))[0]
    CRR("MlpPolicy", "CartPole-v1", dataset=discrete, batch_size=16, policy_kwargs=dict(net_arch=[16])).save(tmp_path / "m")
    dataset = rollout_policy(tmp_path / "m.zip", "CartPole-v1", 30, (0.0,), progress_bar=False)
    assert dataset.metadata["behaviour_algo"] == "CRR" and dataset.n_transitions >= 30  # not a TD3 that loaded it
    with pytest.raises(ValueError, match=r"Gaussian action noise needs Box actions, CartPole-v1 has Discrete\(2\)"):
        rollout_policy(tmp_path / "m.zip", "CartPole-v1", 30, (0.0, 0.1), progress_bar=False)
    from conftest import make_dataset

    lstm = dict(net_arch=[16], lstm_hidden_size=8)
    box = make_dataset(obs_dim=5, action_dim=1)
    CRR("MlpLstmPolicy", None, dataset=box, batch_size=2, sequence_length=3, policy_kwargs=lstm).save(tmp_path / "r")
    with pytest.raises(ValueError, match="a recurrent policy acts from its memory of the episode"):
        rollout_policy(tmp_path / "r.zip", ENV_ID, 30, (0.0,), progress_bar=False, env_kwargs=SHORT)


def test_the_collect_command_writes_a_dataset_that_info_describes(tmp_path, capsys):
    args = ["--env", ENV_ID, "--steps", "60", "--out", str(tmp_path / "walk"), "--net-arch", "16", "16"]
    main([*args, "--learning-starts", "30", "--no-progress-bar"])
    assert (tmp_path / "walk.npz").exists()
    assert info_main([str(tmp_path / "walk.npz"), "--gamma", "0.9"]) == 0
    out = capsys.readouterr().out
    assert "transitions      60" in out and "episode return" in out and "action ranges" in out
    assert "critic support   v_min <= 0, v_max >= " in out and "gamma=0.9" in out


def test_the_embedded_dataset_loads_by_env_id_and_fits_the_env():
    if embedded_dataset_path(ENV_ID) is None:
        pytest.skip("the embedded dataset has not been generated (scripts/make_embedded_dataset.py)")
    dataset = load_embedded(ENV_ID)
    assert load_dataset(ENV_ID).n_transitions == dataset.n_transitions
    env = make_env(ENV_ID)
    dataset.check_spaces(env.observation_space, env.action_space)
    assert dataset.observations.dtype == np.float32 and dataset.actions.dtype == np.float32
    returns = dataset.episode_returns
    assert dataset.n_episodes >= 40 and returns.min() < 100 and returns.max() > 500  # poor to good behaviour
    assert dataset.metadata["env_id"] == ENV_ID and dataset.metadata["behaviour_algo"] == "SAC"


def test_an_env_id_without_an_embedded_dataset_is_none():
    assert embedded_dataset_path("dm_control/walker-walk-v0") is None
    with pytest.raises(KeyError, match="python -m sb3_crr collect --env dm_control/walker-walk-v0"):
        load_embedded("dm_control/walker-walk-v0")


def test_collect_replay_with_dqn_logs_discrete_actions_and_terminations(tmp_path):
    dataset, _ = collect_replay(
        "CartPole-v1", 120, "DQN", seed=0, hyperparams=dict(learning_starts=50, batch_size=16), progress_bar=False
    )
    assert dataset.n_transitions == 120 and dataset.actions.dtype == np.int64
    assert set(np.unique(dataset.actions)) <= {0, 1}
    assert dataset.terminations.any()  # the pole falls: CartPole's episodes terminate
    env = make_env("CartPole-v1")
    dataset.check_spaces(env.observation_space, env.action_space)
    assert dataset.metadata["behaviour_algo"] == "DQN" and "exploration_final_eps" in dataset.metadata["behaviour_hyperparams"]
    main(["--env", "CartPole-v1", "--algo", "DQN", "--steps", "60", "--out", str(tmp_path / "cartpole"),
          "--hyperparams", "learning_starts=30", "exploration_fraction=0.5", "--no-progress-bar"])  # fmt: skip
    card = load_dataset(str(tmp_path / "cartpole.npz")).metadata["behaviour_hyperparams"]
    assert card["exploration_fraction"] == 0.5 and card["learning_starts"] == 30


def test_the_behaviour_algorithm_must_fit_the_action_space():
    with pytest.raises(ValueError, match="DQN acts in Discrete"):
        collect_replay(ENV_ID, 10, "DQN", progress_bar=False)
    with pytest.raises(ValueError, match="epsilon-greedily"):
        collect_replay("CartPole-v1", 10, "DQN", action_noise=0.1, progress_bar=False)


def test_a_scripted_collection_rerun_for_more_episodes_collects_its_partial_last_chunk_again(tmp_path, monkeypatch):
    from sb3_crr.datasets import chunked
    from sb3_crr.datasets.scripted import uniform_random

    args = dict(chunk_episodes=3, env_kwargs=dict(max_episode_steps=5), progress_bar=False)
    out = tmp_path / "d.npz"
    monkeypatch.setattr(chunked.shutil, "rmtree", lambda *a, **k: None)  # as if interrupted before the chunks went
    assert chunked.collect_scripted("MountainCarContinuous-v0", uniform_random(), 5, out, **args).n_episodes == 5
    again = chunked.collect_scripted("MountainCarContinuous-v0", uniform_random(), 6, out, **args)
    whole = chunked.collect_scripted("MountainCarContinuous-v0", uniform_random(), 6, tmp_path / "whole.npz", **args)
    assert again.n_episodes == again.metadata["n_episodes"] == 6
    np.testing.assert_array_equal(again.actions, whole.actions)  # the same episodes as one run of 6
