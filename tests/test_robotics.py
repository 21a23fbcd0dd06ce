"""gymnasium-robotics envs and Minari datasets of their shapes (Box, Dict goal, nested-Dict Kitchen), end to end."""

import io
import sys
import warnings
from contextlib import redirect_stdout

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY, make_dataset
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from sb3_crr import ABM, CRR, OfflineDataset, OfflineReplayBuffer
from sb3_crr.cli import main as cli_main
from sb3_crr.datasets import load_dataset, read_minari, write_minari
from sb3_crr.envs import env_for_dataset, make_env
from sb3_crr.evaluation import evaluate

pytest.importorskip("gymnasium_robotics")

# one id per family, and how its observations come: Box, a goal Dict, Kitchen's nested goal Dicts, dm-control's Dict
ENVS = {
    "FetchPush-v4": "goal",
    "AdroitHandDoor-v1": "box",
    "AntMaze_UMaze-v5": "goal",
    "PointMaze_UMaze-v3": "goal",
    "FrankaKitchen-v1": "nested",
    "dm_control/cartpole-swingup-v0": "dict",
}


def leaves_are_float32(space: spaces.Space) -> bool:
    if isinstance(space, spaces.Dict):
        return all(not isinstance(leaf, spaces.Dict) and leaf.dtype == np.float32 for leaf in space.spaces.values())
    return space.dtype == np.float32


def test_every_family_builds_and_steps_in_one_process_flat_or_with_dicts_kept():
    for env_id, kind in ENVS.items():
        for flatten in (True, False):
            env = make_env(env_id, flatten=flatten)
            env.reset(seed=0)
            obs, *_ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs), (env_id, flatten)
            assert leaves_are_float32(env.observation_space), (env_id, flatten)
            keeps_dict = not flatten and kind != "box"
            assert isinstance(env.observation_space, spaces.Dict) == keeps_dict, (env_id, flatten)
            if flatten:
                assert len(env.observation_space.shape) == 1
            env.close()


def test_kitchens_nested_goals_become_keys_one_level_deep():
    env = make_env("FrankaKitchen-v1", flatten=False)
    keys = set(env.observation_space.spaces)
    assert {"observation", "achieved_goal/kettle", "desired_goal/microwave"} <= keys
    assert not {"achieved_goal", "desired_goal"} & keys
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_env_specs_are_json_and_rebuild_the_same_env_dm_control_included():
    for env_id in ENVS:
        for flatten in (True, False):
            env = make_env(env_id, flatten=flatten)
            rebuilt = gym.make(EnvSpec.from_json(env.spec.to_json()))  # Minari's recover_environment does this
            assert rebuilt.observation_space == env.observation_space, (env_id, flatten)
    assert make_env("dm_control/cartpole-swingup-v0").spec.entry_point == "sb3_crr.envs:dm_control_env"


def test_an_unregistered_id_names_the_robotics_extra_when_it_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)
    with pytest.raises(gym.error.NameNotFound, match=r"pip install \"sb3-crr\[robotics\]\""):
        make_env("NoSuchRobot-v0")


# ------------------------------------------------------------------------------------ Minari datasets, D4RL's way
@pytest.fixture
def minari_store(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def stack(items: list):
    if isinstance(items[0], dict):
        return {key: stack([item[key] for item in items]) for key in items[0]}
    return np.asarray(items)


def d4rl_like(env_id: str, dataset_id: str, n_episodes: int = 3, steps: int = 12, seed: int = 0, **minari_kwargs):
    """
    A Minari dataset laid out as Minari's D4RL ports are: random actions in the raw env (nested Dict, float64
    observations), the env's spec, infos with the success key where the env reports one (with a first row from
    ``reset``).
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make(env_id, max_episode_steps=steps)
    env.action_space.seed(seed)
    buffers = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations, actions, rewards, terminations, truncations, successes = [obs], [], [], [], [], [False]
        ended = False
        while not ended:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            successes.append(bool(info.get("success", info.get("is_success", False))))
            ended = terminated or truncated
        key = next((key for key in ("success", "is_success") if key in info), None)
        buffers.append(
            EpisodeBuffer(
                id=episode,
                observations=stack(observations),
                actions=np.asarray(actions),
                rewards=np.asarray(rewards, dtype=np.float64),
                terminations=np.asarray(terminations),
                truncations=np.asarray(truncations),
                infos={key: np.asarray(successes)} if key else {},
            )
        )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="`(eval_env|author_email)` is set to None")  # as in D4RL's ports
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, algorithm_name="random", author="tests", code_permalink="tests", **minari_kwargs
        )


SHAPES = [
    pytest.param("AdroitHandDoor-v1", "MlpPolicy", id="box"),
    pytest.param("PointMaze_UMaze-v3", "MultiInputPolicy", id="dict-goal"),
    pytest.param("FrankaKitchen-v1", "MultiInputPolicy", id="nested-dict"),
]


@pytest.mark.parametrize("env_id, policy", SHAPES)
def test_a_minari_dataset_of_each_shape_trains_crr_with_no_env_given(minari_store, env_id, policy):
    native = d4rl_like(env_id, f"test/{env_id.lower()}-v0")
    model = CRR(policy, dataset=f"test/{env_id.lower()}-v0", batch_size=16, policy_kwargs=TINY, seed=0)
    model.learn(3)
    dataset = model.dataset
    assert dataset.n_transitions == native.total_steps
    assert model.observation_space == make_env(env_id, flatten=policy == "MlpPolicy").observation_space
    if env_id == "FrankaKitchen-v1":
        assert "achieved_goal/kettle" in dataset.observations
        np.testing.assert_array_equal(
            dataset.observations["achieved_goal/kettle"][:13], native[0].observations["achieved_goal"]["kettle"]
        )
    else:  # the success the env reported after each step, the row from reset dropped
        successes = np.concatenate([episode.infos["success"][1:] for episode in native])
        np.testing.assert_array_equal(dataset.infos["success"], successes)
    obs, _ = model.env.envs[0].reset(seed=1)
    assert model.env.observation_space.contains(obs)
    model.predict(obs, deterministic=True)


def test_the_eval_env_spec_builds_the_evaluation_env(minari_store):
    d4rl_like("PointMaze_UMaze-v3", "test/pointmaze-v0", eval_env=gym.spec("PointMaze_UMazeDense-v3"))
    dataset = load_dataset("test/pointmaze-v0")
    assert env_for_dataset(dataset).spec.kwargs["reward_type"] == "sparse"
    assert env_for_dataset(dataset, eval_env=True).spec.kwargs["reward_type"] == "dense"
    assert env_for_dataset(make_dataset()) is None  # a dataset that names no env


def test_reference_scores_give_the_d4rl_normalised_score(minari_store):
    import minari

    native = d4rl_like("PointMaze_UMaze-v3", "test/pointmaze-v0", ref_min_score=-5.0, ref_max_score=15.0)
    dataset = read_minari("test/pointmaze-v0")
    assert (dataset.metadata["ref_min_score"], dataset.metadata["ref_max_score"]) == (-5.0, 15.0)
    model = CRR("MultiInputPolicy", dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    result = evaluate(model, n_episodes=2)  # in the dataset's eval env
    assert result.normalized_score == pytest.approx(100 * minari.get_normalized_score(native, result.returns).mean())
    assert result.success_rate is not None  # the maze reports info["success"]


def test_our_dm_control_and_kitchen_datasets_recover_their_env_through_minari(minari_store):
    import minari

    env = make_env("dm_control/cartpole-swingup-v0")
    obs, _ = env.reset(seed=0)
    observations, actions = [obs], []
    for _ in range(10):
        actions.append(env.action_space.sample())
        observations.append(env.step(actions[-1])[0])
    flat = OfflineDataset(
        np.asarray(observations), np.asarray(actions), np.ones(10), np.zeros(10, bool), np.r_[np.zeros(9, bool), True]
    )
    flat.metadata["env_id"] = "dm_control/cartpole-swingup-v0"  # as collect writes it
    write_minari(flat, "test/cartpole-v0")
    recovered = minari.load_dataset("test/cartpole-v0").recover_environment()
    assert recovered.observation_space == env.observation_space
    assert recovered.observation_space.contains(recovered.reset(seed=0)[0])

    d4rl_like("FrankaKitchen-v1", "test/kitchen-v0", n_episodes=2, steps=4)
    kitchen = read_minari("test/kitchen-v0")
    written = write_minari(kitchen, "test/kitchen-again-v0")  # keys "outer/inner" are nested again on disk
    assert isinstance(written[0].observations["achieved_goal"], dict)
    again = read_minari("test/kitchen-again-v0")
    assert sorted(again.observations) == sorted(kitchen.observations)
    assert written.recover_environment().observation_space == make_env("FrankaKitchen-v1", flatten=False).observation_space


def test_collect_writes_a_minari_dataset_whose_env_minari_recovers(minari_store):
    import minari

    from sb3_crr.datasets.collect import main as collect_main

    args = ["--env", "PointMaze_UMazeDense-v3", "--steps", "40", "--minari-id", "test/collected-v0", "--no-progress-bar"]
    with redirect_stdout(io.StringIO()):
        collect_main([*args, "--net-arch", "16", "16", "--learning-starts", "20"])
    native = minari.load_dataset("test/collected-v0")
    assert native.total_steps == 40
    assert native.recover_environment().observation_space == make_env("PointMaze_UMazeDense-v3").observation_space
    model = CRR("MlpPolicy", dataset="test/collected-v0", batch_size=8, policy_kwargs=TINY)
    assert model.dataset.metadata["behaviour_algo"] == "SAC"  # the card travels in Minari's description
    assert model.dataset.infos["success"].shape == (40,)  # the maze's info["success"] after each step, logged


def test_download_true_fetches_an_id_that_is_not_local(minari_store, monkeypatch):
    import minari

    fetched = []
    monkeypatch.setattr(
        minari, "download_dataset", lambda dataset_id: fetched.append(d4rl_like("AdroitHandDoor-v1", dataset_id))
    )
    assert load_dataset("test/door-v0", download=True).n_transitions == 36
    assert len(fetched) == 1


def test_the_cli_trains_on_a_minari_id_alone_and_prints_the_success_rate(minari_store):
    d4rl_like("PointMaze_UMaze-v3", "test/pointmaze-v0")
    out = io.StringIO()
    with redirect_stdout(out):
        cli_main(["train", "--dataset", "test/pointmaze-v0", "--steps", "2", "--batch-size", "8", "--eval-episodes", "2"])
    assert "success rate" in out.getvalue()


# ------------------------------------------------------------------------------------ goal-conditioned (Fetch)
def fetch_dataset(n_episodes: int = 3, steps: int = 20) -> OfflineDataset:
    """Random actions in FetchPush with Dict observations in the policies' layout."""
    env = make_env("FetchPush-v4", flatten=False, max_episode_steps=steps)
    env.action_space.seed(0)
    observations, actions, successes = [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=episode)
        observations.append(obs)
        for _ in range(steps):
            actions.append(env.action_space.sample())
            obs, _, _, _, info = env.step(actions[-1])
            observations.append(obs)
            successes.append(info["is_success"])
    n = n_episodes * steps
    achieved = np.asarray([o["achieved_goal"] for o in observations])
    desired = np.asarray([o["desired_goal"] for o in observations])
    next_rows = np.arange(n) + np.repeat(np.arange(n_episodes), steps) + 1
    rewards = env.unwrapped.compute_reward(achieved[next_rows], desired[next_rows], {})
    truncations = np.zeros(n, bool)
    truncations[steps - 1 :: steps] = True
    return OfflineDataset(
        stack(observations),
        np.asarray(actions),
        rewards,
        np.zeros(n, bool),
        truncations,
        observation_space=env.observation_space,
        metadata={"env_id": "FetchPush-v4"},
        infos={"is_success": np.asarray(successes)},
    )


def test_multi_input_policy_learns_on_fetch_goal_observations_and_reports_success():
    dataset = fetch_dataset()
    model = CRR("MultiInputPolicy", "FetchPush-v4", dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    model.learn(3)
    result = evaluate(model, "FetchPush-v4", n_episodes=1)
    assert result.lengths[0] == 50 and result.successes is not None and result.successes.shape == (1,)
    assert isinstance(CRR("MultiInputPolicy", dataset=dataset, policy_kwargs=TINY).observation_space, spaces.Dict)


@pytest.mark.parametrize("algo", [CRR, ABM])
def test_a_recurrent_multi_input_policy_keeps_the_env_ids_dict_observations(algo):
    lstm = dict(net_arch=[8], lstm_hidden_size=8, v_min=-100.0, v_max=0.0)
    model = algo(
        "MultiInputLstmPolicy", "FetchPush-v4", dataset=fetch_dataset(), batch_size=4, sequence_length=3, policy_kwargs=lstm
    )
    assert isinstance(model.observation_space, spaces.Dict) and isinstance(model.env.observation_space, spaces.Dict)
    model.learn(2)


def test_relabelled_rewards_equal_fetchs_compute_reward_for_goals_achieved_later_in_the_episode():
    dataset = fetch_dataset()
    compute_reward = make_env("FetchPush-v4", flatten=False).unwrapped.compute_reward
    buffer = OfflineReplayBuffer(dataset, relabel=compute_reward, relabel_ratio=1.0)
    indices = th.arange(dataset.n_transitions)
    samples = buffer.get(indices)
    goals = samples.observations["desired_goal"].numpy()
    np.testing.assert_array_equal(goals, samples.next_observations["desired_goal"].numpy())
    expected = compute_reward(samples.next_observations["achieved_goal"].numpy(), goals, {})
    np.testing.assert_allclose(samples.rewards.numpy()[:, 0], expected, rtol=1e-6)
    achieved = dataset.observations["achieved_goal"].astype(np.float32)
    episode = np.repeat(np.arange(dataset.n_episodes), dataset.episode_lengths)
    final_rows = dataset.episode_ends[episode] + episode  # each episode's final observation
    for row, final, goal in zip(dataset.observation_rows(), final_rows, goals, strict=True):
        assert (achieved[row + 1 : final + 1] == goal).all(axis=1).any()  # achieved at s_{t+1} .. s_T of its episode
    assert (samples.rewards.numpy()[:, 0] != dataset.rewards).any()  # relabelling changed some rewards
    unrelabelled = OfflineReplayBuffer(dataset).get(indices)
    np.testing.assert_array_equal(unrelabelled.rewards.numpy()[:, 0], dataset.rewards.astype(np.float32))


def test_relabelling_needs_goal_keys_and_one_step_returns():
    compute_reward = make_env("FetchPush-v4", flatten=False).unwrapped.compute_reward
    with pytest.raises(ValueError, match="'achieved_goal' and 'desired_goal' keys"):
        OfflineReplayBuffer(make_dataset(), relabel=compute_reward)
    with pytest.raises(ValueError, match="n_step"):
        OfflineReplayBuffer(fetch_dataset(1, 3), n_step=3, relabel=compute_reward)
    with pytest.raises(ValueError, match="n_step"):
        OfflineReplayBuffer(fetch_dataset(1, 3), relabel=compute_reward).get(th.arange(2), n_step=2)


def test_a_bad_relabelling_function_or_option_is_refused_naming_it():
    dataset = fetch_dataset(2, 5)
    build = lambda **options: CRR("MultiInputPolicy", dataset=dataset, batch_size=8, policy_kwargs=TINY, **options)  # noqa: E731
    with pytest.raises(ValueError, match="relabel must be a function, compute_reward"):
        build(replay_buffer_kwargs=dict(relabel="compute_reward"))
    with pytest.raises(ValueError, match="relabel_ratio without relabel relabels nothing"):
        build(replay_buffer_kwargs=dict(relabel_ratio=0.5))
    reward = make_env("FetchPush-v4", flatten=False).unwrapped.compute_reward
    for name in ("k_step", "n_step"):
        with pytest.raises(ValueError, match=f"{name}=2: goal relabelling recomputes one-step rewards only"):
            build(replay_buffer_kwargs=dict(relabel=reward), **{name: 2})
    nan = lambda achieved, desired, info: np.full(len(achieved), np.nan)  # noqa: E731
    with pytest.raises(ValueError, match="relabel: .* returned NaN or inf rewards"):
        build(replay_buffer_kwargs=dict(relabel=nan, relabel_ratio=1.0)).learn(1)
    wrong = lambda achieved, desired, info: np.zeros((len(achieved), 2))  # noqa: E731
    with pytest.raises(ValueError, match=r"returned shape \(8, 2\) for 8 goals; it must return one reward per goal"):
        build(replay_buffer_kwargs=dict(relabel=wrong, relabel_ratio=1.0)).learn(1)
    success = lambda achieved, desired, info: np.linalg.norm(achieved - desired, axis=-1) < 0.05  # noqa: E731
    build(replay_buffer_kwargs=dict(relabel=success, relabel_ratio=1.0)).learn(1)  # booleans are rewards 0 and 1


def test_crr_relabels_goals_through_replay_buffer_kwargs_and_asks_for_the_function_again_at_load(tmp_path):
    dataset = fetch_dataset(2, 5)
    compute_reward = make_env("FetchPush-v4", flatten=False).unwrapped.compute_reward
    options = dict(relabel=compute_reward, relabel_ratio=1.0)
    model = CRR("MultiInputPolicy", dataset=dataset, batch_size=8, policy_kwargs=TINY, seed=0, replay_buffer_kwargs=options)
    assert model.replay_buffer.relabel is compute_reward and model.replay_buffer.relabel_ratio == 1.0
    assert model.n_step == 1  # relabelled rewards are one-step rewards: the default keeps one-step TD
    samples = model.replay_buffer.get(th.arange(dataset.n_transitions))
    expected = compute_reward(
        samples.next_observations["achieved_goal"].numpy(), samples.observations["desired_goal"].numpy(), {}
    )
    np.testing.assert_allclose(samples.rewards.numpy()[:, 0], expected, rtol=1e-6)  # the relabelled goals' rewards
    model.learn(2)
    model.save(tmp_path / "m.zip")
    assert CRR.load(tmp_path / "m.zip").predict(dataset.observation_space.sample())[0].shape == (4,)  # acting needs none
    with pytest.raises(ValueError, match=r"goal relabelling by .*compute_reward.*replay_buffer_kwargs=dict"):
        CRR.load(tmp_path / "m.zip", dataset=dataset)
    again = CRR.load(tmp_path / "m.zip", dataset=dataset, replay_buffer_kwargs=options)
    assert again.replay_buffer.relabel is compute_reward
    # the ratio is saved: given the function alone, a loaded model goes on relabelling as it was trained to
    function_only = CRR.load(tmp_path / "m.zip", dataset=dataset, replay_buffer_kwargs=dict(relabel=compute_reward))
    assert function_only.replay_buffer.relabel_ratio == 1.0
    again.learn(2, reset_num_timesteps=False)
    with pytest.raises(ValueError, match=r"\['n_step'\] are not options of the offline replay buffer"):
        CRR("MultiInputPolicy", dataset=dataset, replay_buffer_kwargs=dict(n_step=3))


def test_rollout_policy_keeps_a_dict_envs_observations_as_one_array_per_key():
    from stable_baselines3 import SAC

    from sb3_crr.datasets.collect import rollout_policy

    kwargs = dict(flatten=False, max_episode_steps=4)
    model = SAC("MultiInputPolicy", make_env("FetchReach-v4", **kwargs), policy_kwargs=dict(net_arch=[8]), seed=0)
    dataset = rollout_policy(model, "FetchReach-v4", 8, progress_bar=False, env_kwargs=kwargs)
    assert set(dataset.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert dataset.observations["observation"].shape == (dataset.n_transitions + dataset.n_episodes, 10)
