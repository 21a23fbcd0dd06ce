"""Off-policy evaluation from a dataset alone: the split, the dataset metrics, the callback, FQE and the CLI."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_crr import CRR, OfflineDataset
from sb3_crr.cli import main as cli_main
from sb3_crr.datasets import DatasetError
from sb3_crr.ope import FQE, METRICS, DatasetMetricsCallback, dataset_metrics, split_dataset, take_rows
from tests.conftest import TINY, BoxEnv, make_dataset

th.set_num_threads(1)

HORIZON = 10
GAMMA = 0.9  # far from 1, so that an undiscounted estimate would miss by far more than the tolerance


class LineEnv(gym.Env):
    """
    A point on a line, pushed by ``0.2 * a``; reward ``1 - x²``; terminal after ``HORIZON`` steps, so a policy's
    discounted value from a start ``x0`` is the finite sum a rollout computes exactly. Observation: ``(x, t / HORIZON)``.
    """

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x = float(options["x"]) if options else float(self.np_random.uniform(-1, 1))
        self.t = 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.t / HORIZON], np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.x += 0.2 * float(np.clip(action[0], -1.0, 1.0))
        self.t += 1
        return self._obs(), 1.0 - self.x**2, self.t >= HORIZON, False, {}


def uniform_behaviour_dataset(n_episodes: int, seed: int = 0) -> OfflineDataset:
    env, rng = LineEnv(), np.random.default_rng(seed)
    observations, actions, rewards, terminations = [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations.append(obs)
        for _ in range(HORIZON):
            action = rng.uniform(-1, 1, 1).astype(np.float32)
            obs, reward, terminated, _, _ = env.step(action)
            observations += [obs]
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
    n = len(actions)
    return OfflineDataset(
        np.array(observations), np.array(actions), np.array(rewards, np.float32), np.array(terminations), np.zeros(n, bool)
    )


def rollout_value(policy: Any, starts: np.ndarray) -> float:
    """The mean over the start states of Σ_t γ^t r_t, by rollouts in the env."""
    env, values = LineEnv(), []
    for x0 in starts:
        obs, _ = env.reset(options={"x": x0})
        value, discount, done = 0.0, 1.0, False
        while not done:
            obs, reward, done, _, _ = env.step(policy(obs[None])[0])
            value += discount * reward
            discount *= GAMMA
        values.append(value)
    return float(np.mean(values))


POLICIES = {  # each policy's actions stay inside the data's action range [-1, 1]
    "to_centre": lambda obs: np.clip(-5.0 * obs[:, :1], -0.8, 0.8),
    "stay": lambda obs: np.zeros((len(obs), 1), np.float32),
    "drift": lambda obs: np.full((len(obs), 1), 0.25, np.float32),
}


def test_fqe_tracks_the_true_discounted_value_of_policies_of_known_value() -> None:
    dataset = uniform_behaviour_dataset(200)
    starts = dataset.observations[dataset.episode_start_rows(), 0]
    estimates, truths = {}, {}
    for name, policy in POLICIES.items():
        fqe = FQE(policy, dataset, GAMMA, net_arch=[64, 64], learning_rate=1e-3, batch_size=128, target_update_interval=20)
        estimates[name] = fqe.fit(1000).initial_state_value()
        truths[name] = rollout_value(policy, starts)
    assert truths["to_centre"] > truths["stay"] > truths["drift"] + 0.5  # the task separates them
    assert estimates["to_centre"] > estimates["stay"] > estimates["drift"]
    for name in POLICIES:
        assert estimates[name] == pytest.approx(truths[name], abs=0.25), name


def test_fqe_is_reproducible_and_uses_the_models_predict_and_gamma() -> None:
    dataset = make_dataset()
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, gamma=0.8, batch_size=16, policy_kwargs=TINY, seed=0)
    first = FQE(model, dataset, net_arch=[16], seed=3).fit(30)
    again = FQE(model, dataset, net_arch=[16], seed=3).fit(30)
    assert first.gamma == 0.8 and first.n_iterations == 0  # 30 steps: no target copy yet (every 100)
    assert first.initial_state_values().shape == (dataset.n_episodes,)
    assert first.initial_state_value() == again.initial_state_value()


def test_fqe_with_a_categorical_critic_and_a_stochastic_policy_estimates_within_the_implied_support() -> None:
    dataset = make_dataset()
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    fqe = FQE(model, dataset, deterministic=False, n_action_samples=3, n_atoms=11, net_arch=[16], seed=0).fit(20)
    support = fqe.critic.support
    assert float(support.min()) == 0.0 and float(support.max()) == pytest.approx(float(dataset.rewards.max()) / 0.01)
    assert float(support.min()) <= fqe.initial_state_value() <= float(support.max())


def test_fqe_rejects_a_policy_it_cannot_call() -> None:
    with pytest.raises(TypeError, match="policy"):
        FQE(object(), make_dataset())


def test_fqe_rejects_a_policy_whose_actions_have_another_shape_than_the_datasets() -> None:
    dataset = make_dataset()
    with pytest.raises(ValueError, match=r"policy: gave actions of shape \(\d+,\) .* FQE needs \(\d+, 1\)"):
        FQE(lambda obs: np.zeros(len(obs), np.float32), dataset)  # (B,) where the dataset's actions are (B, 1)


def test_the_offline_evaluation_tools_reject_data_of_another_shape_than_the_models() -> None:
    model = CRR("MlpPolicy", BoxEnv(), dataset=make_dataset(), batch_size=16, seed=0, policy_kwargs=TINY)
    two_actions = make_dataset(action_dim=2)
    with pytest.raises(ValueError, match=r"dataset: actions of shape \(2,\) per step, but the model acts in Box"):
        dataset_metrics(model, two_actions)
    with pytest.raises(ValueError, match=r"dataset: actions of shape \(2,\) per step"):
        FQE(model, two_actions)
    with pytest.raises(ValueError, match=r"dataset: observations of shape \(4,\) per step, but the model observes"):
        dataset_metrics(model, make_dataset(obs_dim=4))


# ---------------------------------------------------------------------- split
def test_split_keeps_whole_episodes_and_is_deterministic_given_the_seed() -> None:
    dataset = make_dataset(n_episodes=10, length=5)
    train, validation = split_dataset(dataset, 0.3, seed=1)
    again = split_dataset(dataset, 0.3, seed=1)[1]
    other = split_dataset(dataset, 0.3, seed=2)[1]
    chosen = validation.metadata["selected_episodes"]["episodes"]
    assert (train.n_episodes, validation.n_episodes) == (7, 3)
    assert sorted(chosen + train.metadata["selected_episodes"]["episodes"]) == list(range(10))
    assert chosen == again.metadata["selected_episodes"]["episodes"] != other.metadata["selected_episodes"]["episodes"]
    for position, episode in enumerate(chosen):  # each validation episode is the original one, whole
        rows = np.arange(episode * 6, episode * 6 + 6)
        np.testing.assert_array_equal(
            take_rows(validation.observations, np.arange(position * 6, position * 6 + 6)), dataset.observations[rows]
        )
        np.testing.assert_array_equal(
            validation.actions[position * 5 : position * 5 + 5], dataset.actions[episode * 5 : episode * 5 + 5]
        )
    assert validation.episode_terminated.tolist() == dataset.episode_terminated[chosen].tolist()


@pytest.mark.parametrize("fraction", [0.04, 0.96])
def test_split_rejects_a_fraction_that_leaves_a_side_empty(fraction: float) -> None:
    with pytest.raises(ValueError, match="leaves the (validation|training) side empty"):
        split_dataset(make_dataset(n_episodes=10, length=5), fraction)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.5])
def test_split_rejects_a_fraction_outside_the_open_unit_interval(fraction: float) -> None:
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        split_dataset(make_dataset(), fraction)


def test_split_rejects_an_unknown_unit() -> None:
    with pytest.raises(ValueError, match="by: 'transition'"):
        split_dataset(make_dataset(), 0.5, by="transition")


def test_select_episodes_updates_the_cards_summary_and_rejects_bad_indices() -> None:
    dataset = make_dataset(n_episodes=4, length=5)
    dataset.metadata.update(n_transitions=20, n_episodes=4)
    selected = dataset.select_episodes([2])
    assert (selected.metadata["n_transitions"], selected.metadata["n_episodes"]) == (5, 1)
    with pytest.raises(DatasetError, match="episodes"):
        dataset.select_episodes([1, 1])
    with pytest.raises(DatasetError, match="episodes"):
        dataset.select_episodes([4])


# ---------------------------------------------------------------------- dataset metrics
@pytest.fixture
def model_and_dataset() -> tuple[CRR, OfflineDataset]:
    dataset = make_dataset(n_episodes=4, length=20)
    kwargs = dict(batch_size=16, policy_kwargs=dict(TINY, n_atoms=1), seed=0, acting_mode="deterministic")  # fixed actions
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, **kwargs)
    model.learn(5)
    return model, dataset


def _consistent_rewards(model: CRR, dataset: OfflineDataset) -> OfflineDataset:
    """The dataset with the policy's own actions and rewards that make the critic's TD error exactly zero."""
    rows = dataset.observation_rows()
    actions = model.predict(dataset.observations[rows], deterministic=True)[0]
    with th.no_grad():
        q_rows = model.critic.q_value(
            th.as_tensor(dataset.observations), th.as_tensor(model.predict(dataset.observations, deterministic=True)[0])
        ).numpy()
    bootstrap = model.gamma * (1.0 - dataset.terminations)
    return dataclasses.replace(
        dataset, actions=actions, rewards=(q_rows[rows] - bootstrap * q_rows[rows + 1]).astype(np.float32)
    )


def test_metrics_are_zero_td_error_and_action_difference_where_the_data_agrees_with_the_model(model_and_dataset) -> None:
    model, dataset = model_and_dataset
    consistent = _consistent_rewards(model, dataset)
    metrics = dataset_metrics(model, consistent)
    assert set(metrics) == set(METRICS)
    assert metrics["td_error"] == pytest.approx(0.0, abs=1e-8)
    assert metrics["action_difference"] == pytest.approx(0.0, abs=1e-10)
    shifted = dataset_metrics(model, dataclasses.replace(consistent, rewards=consistent.rewards + 0.5))
    assert shifted["td_error"] == pytest.approx(0.25, rel=1e-4)  # every target moved by 0.5
    ones = dataset_metrics(model, dataclasses.replace(consistent, actions=np.ones_like(consistent.actions)))
    assert ones["action_difference"] == pytest.approx(float(np.mean((consistent.actions - 1.0) ** 2)), rel=1e-5)


def test_value_metrics_are_the_critics_values_of_the_policys_actions_in_reward_units(model_and_dataset) -> None:
    model, dataset = model_and_dataset
    metrics = dataset_metrics(model, dataset)
    starts = dataset.observations[dataset.episode_start_rows()]
    with th.no_grad():
        q_starts = model.critic.q_value(th.as_tensor(starts), th.as_tensor(model.predict(starts, deterministic=True)[0]))
    assert metrics["initial_state_value"] == pytest.approx(float(q_starts.mean()), rel=1e-5)
    model.reward_scale = 2.0  # the critic learnt rewards times 2: its values are halved back into reward units
    assert dataset_metrics(model, dataset)["average_value"] == pytest.approx(metrics["average_value"] / 2, rel=1e-5)


def test_callback_logs_the_metrics_as_ope_every_eval_freq_gradient_steps() -> None:
    train, validation = split_dataset(make_dataset(n_episodes=6, length=10), 1 / 3)
    model = CRR("MlpPolicy", BoxEnv(), dataset=train, batch_size=16, policy_kwargs=TINY, seed=0)
    callback = DatasetMetricsCallback(validation, eval_freq=3)
    model.learn(7, callback=callback, log_interval=None)
    assert [step for step, _ in callback.history] == [3, 6]
    for name in METRICS:
        assert model.logger.name_to_value[f"ope/{name}"] == callback.history[-1][1][name]


def test_callback_rejects_a_non_positive_eval_freq() -> None:
    with pytest.raises(ValueError, match="eval_freq"):
        DatasetMetricsCallback(make_dataset(), eval_freq=0)


# ---------------------------------------------------------------------- the command line
def test_evaluate_ope_prints_fqe_and_the_metrics_without_an_env(tmp_path, capsys) -> None:
    dataset = make_dataset(n_episodes=3, length=10)
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    model.save(tmp_path / "model.zip")
    dataset.save(tmp_path / "validation.npz")
    cli_main(["evaluate", str(tmp_path / "model.zip"), "--ope", str(tmp_path / "validation.npz"), "--fqe-steps", "5"])
    out = capsys.readouterr().out
    assert "FQE (5 gradient steps" in out and "discounted with gamma=0.99" in out
    for name in METRICS:
        assert name in out
    assert "episode returns" not in out  # no env evaluation was run


def test_evaluate_ope_acts_by_mode_and_says_what_it_skips_for_discrete_and_bc_models(tmp_path, capsys) -> None:
    from tests.test_discrete import DiscreteBandit, mostly_wrong_dataset

    dataset = make_dataset(n_episodes=3, length=10)
    dataset.save(tmp_path / "validation.npz")
    CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0).save(tmp_path / "crr")
    ope = ["--ope", str(tmp_path / "validation.npz"), "--fqe-steps", "5"]
    assert cli_main(["evaluate", str(tmp_path / "crr.zip"), *ope, "--mode", "deterministic"]) == 0
    assert "acting 'deterministic'" in capsys.readouterr().out  # not the model's own cwp
    bc = CRR("MlpPolicy", BoxEnv(), dataset=dataset, filter="bc", batch_size=16, policy_kwargs=TINY, seed=0).learn(3)
    bc.save(tmp_path / "bc")
    assert cli_main(["evaluate", str(tmp_path / "bc.zip"), *ope]) == 0
    out = capsys.readouterr().out
    assert "dataset metrics    skipped: they read the critic" in out and "FQE (5 gradient steps" in out
    discrete = mostly_wrong_dataset(40)
    discrete.save(tmp_path / "discrete.npz")
    CRR("MlpPolicy", DiscreteBandit(), dataset=discrete, batch_size=16, policy_kwargs=TINY, seed=0).save(tmp_path / "dqn")
    argv = ["evaluate", str(tmp_path / "dqn.zip"), "--ope", str(tmp_path / "discrete.npz"), "--fqe-steps", "5"]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out
    assert "action_difference" in out and "FQE                skipped: it fits a critic of Box actions" in out


def test_dataset_metrics_of_a_discrete_crr_read_the_taken_actions_q_and_the_disagreement_rate() -> None:
    from tests.test_discrete import DiscreteBandit, mostly_wrong_dataset

    dataset = mostly_wrong_dataset(200)
    policy_kwargs = dict(net_arch=[16], n_atoms=5, v_min=-1.0, v_max=1.0)
    model = CRR("MlpPolicy", DiscreteBandit(), dataset=dataset, batch_size=16, seed=0, policy_kwargs=policy_kwargs).learn(5)
    metrics = dataset_metrics(model, dataset)
    obs_rows = dataset.observation_rows()
    with th.no_grad():
        obs, _ = model.policy.obs_to_tensor(dataset.observations[obs_rows])
        q_taken = model.critic.q_values(obs).numpy()[np.arange(dataset.n_transitions), dataset.actions.reshape(-1)]
    acted, _ = model.predict(dataset.observations[obs_rows], deterministic=True)
    assert metrics["action_difference"] == pytest.approx(np.mean(acted != dataset.actions.reshape(-1)))
    # one-step episodes: every transition terminates, so the TD target is the reward
    assert metrics["td_error"] == pytest.approx(np.mean((q_taken - dataset.rewards) ** 2), rel=1e-5)


def test_the_offline_evaluation_tools_reject_a_recurrent_policy() -> None:
    dataset = make_dataset(n_episodes=4, length=20)
    recurrent = CRR(
        "MlpLstmPolicy", BoxEnv(), dataset=dataset, batch_size=4, seed=0, sequence_length=5,
        policy_kwargs=dict(net_arch=[16], lstm_hidden_size=8),
    )  # fmt: skip
    with pytest.raises(ValueError, match="recurrent policy acts from its memory of the episode"):
        FQE(recurrent, dataset, net_arch=[16], batch_size=8)


def test_fqe_leaves_image_observations_to_their_own_scaling_and_refuses_to_standardise_them() -> None:
    rng = np.random.default_rng(0)
    n_episodes, length = 2, 4
    truncations = np.zeros(n_episodes * length, bool)
    truncations[length - 1 :: length] = True
    images = OfflineDataset(
        rng.integers(0, 255, (n_episodes * (length + 1), 3, 36, 36), dtype=np.uint8),
        rng.uniform(-1, 1, (n_episodes * length, 1)).astype(np.float32), rng.random(n_episodes * length),
        np.zeros(n_episodes * length, bool), truncations,
        observation_space=spaces.Box(0, 255, (3, 36, 36), np.uint8), action_space=spaces.Box(-1, 1, (1,), np.float32),
    )  # fmt: skip
    zero = lambda obs: np.zeros((len(obs), 1), np.float32)  # noqa: E731
    assert not FQE(zero, images, net_arch=[8], gamma=0.9).critic.normalizer._enabled  # /255 only, as CRR's default
    with pytest.raises(ValueError, match="would scale them twice"):
        FQE(zero, images, net_arch=[8], gamma=0.9, normalize_observations=True)
    with pytest.raises(ValueError, match="would scale them twice"):
        CRR("CnnPolicy", None, dataset=images, normalize_observations=True)


def test_fqe_on_channel_last_dict_frames_smaller_than_natures_cnn_takes() -> None:
    rng = np.random.default_rng(0)
    n_episodes, length = 2, 4
    truncations = np.zeros(n_episodes * length, bool)
    truncations[length - 1 :: length] = True
    n_obs = n_episodes * (length + 1)
    space = spaces.Dict(
        {"camera": spaces.Box(0, 255, (16, 16, 3), np.uint8), "proprio": spaces.Box(-np.inf, np.inf, (2,), np.float32)}
    )
    frames = OfflineDataset(
        {"camera": rng.integers(0, 255, (n_obs, 16, 16, 3), dtype=np.uint8), "proprio": rng.standard_normal((n_obs, 2))},
        rng.uniform(-1, 1, (n_episodes * length, 1)).astype(np.float32), rng.random(n_episodes * length),
        np.zeros(n_episodes * length, bool), truncations,
        observation_space=space, action_space=spaces.Box(-1, 1, (1,), np.float32),
    )  # fmt: skip
    zero = lambda obs: np.zeros((len(obs["proprio"]), 1), np.float32)  # noqa: E731
    fqe = FQE(zero, frames, net_arch=[8], gamma=0.9, batch_size=4).fit(3)  # channel-last 16x16: NatureCNN needs 36
    assert fqe.initial_state_values().shape == (n_episodes,) and np.isfinite(fqe.initial_state_values()).all()
    with pytest.raises(ValueError, match="normalize_observations supports Box observations only"):
        FQE(zero, frames, net_arch=[8], gamma=0.9, normalize_observations=True)
