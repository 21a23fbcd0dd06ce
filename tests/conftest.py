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


# The mixed-quality task of the learning tests: a contextual bandit where half the logged actions are near-optimal.
def best_action(obs: np.ndarray) -> np.ndarray:
    return 0.8 * obs[..., :1]


class ContextualBandit(gym.Env):
    """One-step episodes: reward 1 − |a − 0.8 s_0|, so the best action depends on the observation."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs, {}

    def step(self, action):
        reward = 1.0 - float(np.abs(action - best_action(self._obs)).sum())
        return self._obs, reward, True, False, {}


def mixed_quality_dataset(n: int = 3000, seed: int = 0) -> OfflineDataset:
    """Half the actions near-optimal, half uniformly random: behaviour cloning averages them."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    good = rng.random(n) < 0.5
    actions = np.where(good[:, None], best_action(obs) + rng.normal(0, 0.05, (n, 1)), rng.uniform(-1, 1, (n, 1)))
    actions = np.clip(actions, -1, 1).astype(np.float32)
    rewards = 1.0 - np.abs(actions - best_action(obs)).sum(axis=1)
    observations = np.repeat(obs, 2, axis=0)  # each one-step episode keeps its final observation
    return OfflineDataset(observations, actions, rewards, np.ones(n, bool), np.zeros(n, bool))


def mean_reward(model, n: int = 500) -> float:
    obs = np.random.default_rng(1).uniform(-1, 1, (n, 2)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    return float((1.0 - np.abs(actions - best_action(obs)).sum(axis=1)).mean())


NARROW_ACTION = 0.5


def narrow_dataset(n: int = 1000, seed: int = 0) -> OfflineDataset:
    """The bandit's states with every logged action near 0.5 and reward -a: no data anywhere else."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    actions = np.clip(NARROW_ACTION + rng.normal(0, 0.05, (n, 1)), -1, 1).astype(np.float32)
    return OfflineDataset(np.repeat(obs, 2, axis=0), actions, -actions[:, 0], np.ones(n, bool), np.zeros(n, bool))


@pytest.fixture
def dataset() -> OfflineDataset:
    return make_dataset()


@pytest.fixture
def env() -> BoxEnv:
    return BoxEnv()


# Checks of the SB3 API that every offline algorithm passes (used by each algorithm's test file).
def assert_round_trip(model, tmp_path) -> None:
    """save/load keep the predictions and the optimisers' state; policy.save/load alone too; learning resumes."""
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    th.manual_seed(0)  # some policies draw candidates when they act
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model")
    loaded = type(model).load(tmp_path / "model", env=None)
    assert loaded.replay_buffer is None  # loading for prediction allocates no dataset
    th.manual_seed(0)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    for owner in model.optimizer_owners:
        saved, restored = getattr(model, owner).optimizer.state_dict(), getattr(loaded, owner).optimizer.state_dict()
        assert len(saved["state"]) > 0 and saved["state"].keys() == restored["state"].keys(), owner
        for key, state in saved["state"].items():
            for name, value in state.items():
                assert th.equal(th.as_tensor(value), th.as_tensor(restored["state"][key][name])), (owner, key, name)
    model.policy.save(tmp_path / "policy.pt")
    policy = type(model.policy).load(tmp_path / "policy.pt")
    th.manual_seed(0)
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], action)
    loaded.set_dataset(model.dataset)
    loaded.learn(3, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 3


def assert_callbacks_run(model, tmp_path) -> None:
    """EvalCallback and CheckpointCallback work inside the offline learn, counted in gradient steps."""
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback

    evaluation = EvalCallback(model.get_env(), eval_freq=5, n_eval_episodes=2, log_path=str(tmp_path))
    checkpoint = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"), name_prefix="model")
    model.learn(10, callback=[evaluation, checkpoint])
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [5, 10]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["model_10_steps.zip"]


def assert_same_seed_same_parameters(make_model) -> None:
    """Two models made and trained alike have identical parameters; another seed gives others."""
    first, second, other = make_model(seed=0).learn(20), make_model(seed=0).learn(20), make_model(seed=1).learn(20)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values()):
        assert th.equal(a, b)
    assert any(not th.equal(a, b) for a, b in zip(first.policy.parameters(), other.policy.parameters()))


# Recurrent policies with their memory removed: the L = 1 equivalence tests of the recurrent algorithms.
class Memoryless(th.nn.Module):
    """A recurrent network's features extractor and LSTM, applied to each observation from the zero state."""

    def __init__(self, network):
        super().__init__()
        self.network = network

    def forward(self, obs):
        core = self.network.core
        hidden, _ = core(self.network.features_extractor(obs)[None], core.initial_state(obs.shape[0]))
        return hidden[0]


def share_memoryless_networks(feedforward, recurrent, names) -> None:
    """
    Make the feed-forward policy's networks ``names`` the recurrent policy's, with their memory removed: recurrent
    weights 0 and forget gates shut (each LSTM output depends on its own step's input only), the recurrent network's
    features extractor and LSTM as the feed-forward one's extractor, and its heads shared.
    """
    for name in names:
        ff_net, rec_net = getattr(feedforward, name), getattr(recurrent, name)
        lstm, hidden = rec_net.core.lstm, rec_net.core.hidden_size
        with th.no_grad():
            lstm.weight_hh_l0.zero_()
            lstm.bias_ih_l0[hidden : 2 * hidden] = -1e4
        ff_net.features_extractor = Memoryless(rec_net)
        for part in ("body", "logits", "means", "scales", "q_networks"):
            if hasattr(rec_net, part):
                setattr(ff_net, part, getattr(rec_net, part))
