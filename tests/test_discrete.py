"""CRR with Discrete actions: a categorical policy, a critic over all actions, exact expectations instead of samples."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import assert_callbacks_run, assert_round_trip, assert_same_seed_same_parameters

from sb3_crr import CRR, OfflineDataset, losses
from sb3_crr.acting import ACTING_MODES, DISCRETE_ACTING_MODES, choose_discrete_actions
from sb3_crr.distributions import Categorical
from sb3_crr.evaluation import evaluate
from sb3_crr.policies.discrete import DiscreteCRRPolicy

N_ACTIONS = 4
TINY = dict(net_arch=[32, 32], n_atoms=21, v_min=-1.0, v_max=1.0)


def best_action(obs: np.ndarray) -> np.ndarray:
    return 2 * (obs[..., 0] > 0) + (obs[..., 1] > 0)  # the quadrant


class DiscreteBandit(gym.Env):
    """One-step episodes: reward 1 for the observation's quadrant among 4 actions, 0 otherwise."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(N_ACTIONS)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs, {}

    def step(self, action):
        return self._obs, float(action == best_action(self._obs)), True, False, {}


def mostly_wrong_dataset(n: int = 2000, seed: int = 0) -> OfflineDataset:
    """30% of the logged actions are the best one, 70% the same wrong one: behaviour cloning's mode is wrong."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    best = best_action(obs)
    actions = np.where(rng.random(n) < 0.3, best, (best + 1) % N_ACTIONS).astype(np.int64)
    rewards = (actions == best).astype(np.float32)
    return OfflineDataset(np.repeat(obs, 2, axis=0), actions, rewards, np.ones(n, bool), np.zeros(n, bool))


def accuracy(model: CRR, n: int = 500) -> float:
    obs = np.random.default_rng(1).uniform(-1, 1, (n, 2)).astype(np.float32)
    return float((model.predict(obs, deterministic=True)[0] == best_action(obs)).mean())


def cartpole_dataset(n_episodes: int = 4, seed: int = 0) -> OfflineDataset:
    env = gym.make("CartPole-v1")
    env.action_space.seed(seed)
    observations, actions, rewards, terminations, truncations = [], [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations.append(obs)
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            done = terminated or truncated
    return OfflineDataset(
        np.array(observations, np.float32),
        np.array(actions, np.int64),
        np.array(rewards, np.float32),
        np.array(terminations),
        np.array(truncations),
    )


# binary max with the categorical critic; exp (beta 0.3: rewards are in [0, 1]) with the scalar one
@pytest.mark.parametrize("filter_, advantage, beta, n_atoms", [("binary", "max", 1.0, 21), ("exp", "mean", 0.3, 1)])
def test_crr_beats_behaviour_cloning_where_the_most_logged_action_is_wrong(filter_, advantage, beta, n_atoms):
    dataset = mostly_wrong_dataset()
    common = dict(
        dataset=dataset,
        batch_size=128,
        learning_rate=1e-3,
        seed=0,
        target_update_interval=10,
        policy_kwargs=dict(TINY, net_arch=[64, 64], n_atoms=n_atoms),
    )
    bc = CRR("MlpPolicy", DiscreteBandit(), filter="bc", **common).learn(200)
    crr = CRR("MlpPolicy", DiscreteBandit(), filter=filter_, advantage=advantage, beta=beta, **common).learn(200)
    assert isinstance(crr.policy, DiscreteCRRPolicy)
    assert accuracy(bc) < 0.2  # BC's mode is the most logged action, the wrong one
    assert accuracy(crr) > 0.8 and accuracy(crr) > float(dataset.rewards.mean()) + 0.4


def test_crr_trains_on_a_cartpole_dataset_from_the_env_id_and_acts_in_every_mode():
    model = CRR(
        "MlpPolicy",
        "CartPole-v1",
        dataset=cartpole_dataset(),
        batch_size=32,
        seed=0,
        policy_kwargs=dict(net_arch=[32], v_min=0.0, v_max=100.0),
    )
    model.learn(20)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    for mode in ACTING_MODES:
        actions, _ = model.predict(obs, mode=mode)
        assert actions.shape == (16,) and actions.dtype == np.int64 and set(actions) <= {0, 1}
    assert evaluate(model, "CartPole-v1", n_episodes=1, mode="cwp").lengths[0] >= 1
    assert DISCRETE_ACTING_MODES.keys() == ACTING_MODES.keys()


def test_the_critic_support_over_all_actions_is_sized_to_rewards_below_0():
    dataset = mostly_wrong_dataset(200)  # one-step episodes, all terminated: values are the rewards themselves
    dataset.rewards[:] -= 1.0  # in [-1, 0]: outside the paper's [0, 100]
    model = CRR("MlpPolicy", DiscreteBandit(), dataset=dataset, batch_size=32, seed=0, policy_kwargs=dict(net_arch=[32]))
    assert isinstance(model.policy, DiscreteCRRPolicy)
    assert model.policy.critic.support[[0, -1]].tolist() == [-1.0, 0.0]


def test_the_max_advantage_keeps_exactly_the_greedy_actions_and_the_mean_is_exact():
    q_all = th.tensor([[1.0, 3.0, 2.0], [0.5, 0.5, 0.0]])
    probs = th.tensor([[0.2, 0.3, 0.5], [0.5, 0.25, 0.25]])
    greedy_weights = losses.filter_weights(losses.discrete_advantage(q_all, probs, th.tensor([1, 0]), "max"), "binary")
    th.testing.assert_close(greedy_weights, th.tensor([1.0, 0.0]))  # row 2: a tie is not better than the other action
    th.testing.assert_close(
        losses.discrete_advantage(q_all, probs, th.tensor([2, 2]), "mean"), th.tensor([2.0 - 2.1, 0.0 - 0.375])
    )


def test_the_critics_target_is_the_exact_expectation_over_the_next_policy():
    model = CRR(
        "MlpPolicy",
        DiscreteBandit(),
        dataset=mostly_wrong_dataset(50),
        seed=0,
        policy_kwargs=dict(TINY, n_atoms=1, n_critics=2),
    )
    obs, probs = th.randn(5, 2), th.softmax(th.randn(5, N_ACTIONS), dim=-1)
    rewards, discounts = th.rand(5), th.full((5,), 0.9)
    q = model.policy.critic_target(obs).squeeze(-1)  # (2, B, n_actions)
    expected = rewards + discounts * (q * probs).sum(dim=-1).min(dim=0).values
    th.testing.assert_close(model.policy.critic_target.td_target(obs, probs, rewards, discounts), expected)
    with pytest.raises(ValueError, match="exact expectation over π_target's actions, nothing is sampled"):
        CRR("MlpPolicy", DiscreteBandit(), dataset=mostly_wrong_dataset(50), n_target_samples=2, policy_kwargs=TINY)


def test_cwp_over_all_actions_and_over_policy_samples():
    # π puts almost no mass on action 2, which the critic prefers: CWP over all actions picks it, CWP over the
    # policy's samples (section 3.3) does not, and the deterministic action is π's mode
    th.manual_seed(0)
    dist = Categorical(th.tensor([[5.0, 4.0, -20.0]]).expand(256, 3))
    q = th.tensor([0.0, 1.0, 10.0]).expand(256, 3)
    assert th.all(choose_discrete_actions(dist, lambda: q, "cwp", beta=0.01) == 2)
    assert th.all(choose_discrete_actions(dist, lambda: q, "cwp_components", beta=0.01) == 2)
    among_samples = choose_discrete_actions(dist, lambda: q, "cwp_stochastic", n_candidates=4, beta=0.01)
    assert th.all(among_samples != 2) and (among_samples == 1).float().mean() > 0.5
    assert th.all(choose_discrete_actions(dist, lambda: q, "deterministic") == 0)
    assert th.all(choose_discrete_actions(dist, lambda: q, "cwp_greedy", beta=100.0) == 2)  # argmax Q, whatever π


@pytest.mark.parametrize(
    "kwargs", [dict(k_step=3), dict(filter="exp", advantage="max"), dict(policy_kwargs=dict(n_critics=2))]
)
def test_options_train_without_nan(kwargs):
    policy_kwargs = {**TINY, "v_min": 0.0, "v_max": 100.0, **kwargs.pop("policy_kwargs", {})}
    model = CRR(
        "MlpPolicy", "CartPole-v1", dataset=cartpole_dataset(), batch_size=32, seed=0, policy_kwargs=policy_kwargs, **kwargs
    ).learn(20)
    for param in model.policy.parameters():
        assert th.isfinite(param).all()


def test_save_load_callbacks_and_seeds(tmp_path):
    def make(seed=0):
        return CRR(
            "MlpPolicy",
            DiscreteBandit(),
            dataset=mostly_wrong_dataset(200),
            batch_size=32,
            seed=seed,
            normalize_observations=True,
            policy_kwargs=TINY,
        )

    assert_round_trip(make().learn(10), tmp_path)
    assert_callbacks_run(make(), tmp_path / "callbacks")
    assert_same_seed_same_parameters(make)


def test_the_default_acting_mode_is_the_policys_most_likely_action():
    model = CRR("MlpPolicy", "CartPole-v1", dataset=cartpole_dataset(), batch_size=16, policy_kwargs=dict(net_arch=[8]))
    assert model.acting_mode == "deterministic" and model.policy.acting_mode == "deterministic"
