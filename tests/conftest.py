import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_crr import OfflineDataset

th.set_num_threads(1)

TINY = dict(net_arch=[32, 32])


def make_dataset(
    n_episodes: int = 4, length: int = 50, obs_dim: int = 3, action_dim: int = 1, terminal_every: int = 2, seed: int = 0
) -> OfflineDataset:
    """Random episodes; every ``terminal_every``-th episode terminates, the others are truncated."""
    rng = np.random.default_rng(seed)
    observations = rng.standard_normal((n_episodes * (length + 1), obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n_episodes * length, action_dim)).astype(np.float32)
    rewards = rng.uniform(0, 1, n_episodes * length).astype(np.float32)
    terminations = np.zeros(n_episodes * length, bool)
    truncations = np.zeros(n_episodes * length, bool)
    for episode in range(n_episodes):
        last = (episode + 1) * length - 1
        if episode % terminal_every == terminal_every - 1:
            terminations[last] = True
        else:
            truncations[last] = True
    return OfflineDataset(observations, actions, rewards, terminations, truncations)


class BoxEnv(gym.Env):
    """A stand-in env with the dataset's spaces; counts its steps so tests can assert that offline learning never steps."""

    def __init__(self, obs_dim: int = 3, action_dim: int = 1) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.n_steps = 0
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.n_steps += 1
        self._t += 1
        obs = self.np_random.standard_normal(self.observation_space.shape).astype(np.float32)
        return obs, float(-np.square(action).sum()), False, self._t >= 20, {}


@pytest.fixture
def dataset() -> OfflineDataset:
    return make_dataset()


@pytest.fixture
def env() -> BoxEnv:
    return BoxEnv()
