import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY, BoxEnv, make_dataset
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN

from sb3_crr import ABM, BCQ, CRR, D4PG, OfflineDataset, make_env
from sb3_crr.networks import PaperNetwork
from sb3_crr.policies import MixtureActor


class DictEnv(gym.Env):
    """Goal-conditioned style Dict observations, as gymnasium-robotics' Fetch tasks have."""

    observation_space = gym.spaces.Dict(
        {
            "observation": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "desired_goal": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
        }
    )
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, True, {}


class ImageEnv(gym.Env):
    observation_space = gym.spaces.Box(0, 255, (36, 36, 3), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, True, {}


def test_multi_input_policy_trains_on_dict_observations():
    base = make_dataset(action_dim=2)
    observations = {"observation": base.observations, "desired_goal": base.observations[:, :2].copy()}
    dataset = OfflineDataset(observations, base.actions, base.rewards, base.terminations, base.truncations)
    model = CRR("MultiInputPolicy", DictEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0).learn(10)
    action, _ = model.predict(DictEnv.observation_space.sample())
    assert action.shape == (2,)
    assert model.normalize_observations is False  # the default normalises flat vectors only


def test_cnn_policy_trains_on_images():
    rng = np.random.default_rng(0)
    n_episodes, length = 2, 10
    images = rng.integers(0, 256, (n_episodes * (length + 1), 36, 36, 3), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (n_episodes * length, 1)).astype(np.float32)
    ends = np.zeros(n_episodes * length, bool)
    ends[length - 1 :: length] = True
    dataset = OfflineDataset(images, actions, rng.uniform(size=n_episodes * length), np.zeros_like(ends), ends)
    model = CRR("CnnPolicy", ImageEnv(), dataset=dataset, batch_size=8, policy_kwargs=dict(net_arch=[16]), seed=0)
    assert model.replay_buffer.observations.dtype == th.uint8  # images stay bytes in the buffer
    assert model.normalize_observations is False  # images keep their own scaling (normalize_images)
    model.learn(3)
    assert model.predict(ImageEnv.observation_space.sample())[0].shape == (1,)


def test_paper_networks_build_and_train():
    network = PaperNetwork(5)
    assert network(th.zeros(2, 5)).shape == (2, 1024)
    assert sum(isinstance(m, th.nn.LayerNorm) for m in network.modules()) == 5  # torso + 4 residual blocks
    model = CRR(
        "MlpPolicy", make_env("Pendulum-v1"), dataset=_pendulum_dataset(), batch_size=4, policy_kwargs=dict(net_arch="paper")
    )
    model.learn(2)


def _pendulum_dataset() -> OfflineDataset:
    dataset = make_dataset(n_episodes=2, length=10, obs_dim=3, action_dim=1)
    return dataset


def test_make_env_gives_flat_float32_dm_control_observations():
    env = make_env("dm_control/cartpole-swingup-v0")
    assert isinstance(env.observation_space, gym.spaces.Box) and env.observation_space.dtype == np.float32
    assert env.observation_space.shape == (5,)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (5,)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and np.isfinite(reward)


def _image_dataset(action_dim: int = 1) -> OfflineDataset:
    rng = np.random.default_rng(0)
    n_episodes, length = 2, 10
    images = rng.integers(0, 256, (n_episodes * (length + 1), 36, 36, 3), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (n_episodes * length, action_dim)).astype(np.float32)
    ends = np.zeros(n_episodes * length, bool)
    ends[length - 1 :: length] = True
    return OfflineDataset(images, actions, rng.uniform(size=n_episodes * length), np.zeros_like(ends), ends)


@pytest.mark.parametrize("algorithm", [D4PG, ABM, BCQ])
def test_the_baselines_train_on_images_and_on_dict_observations(algorithm):
    model = algorithm(
        "CnnPolicy",
        ImageEnv(),
        dataset=_image_dataset(),
        batch_size=4,
        seed=0,
        policy_kwargs=dict(net_arch=[16], features_extractor_kwargs=dict(features_dim=8)),
    )
    assert isinstance(model.policy.actor.features_extractor, NatureCNN)
    model.learn(2)
    assert model.predict(ImageEnv.observation_space.sample())[0].shape == (1,)
    base = make_dataset(action_dim=2)
    observations = {"observation": base.observations, "desired_goal": base.observations[:, :2].copy()}
    dataset = OfflineDataset(observations, base.actions, base.rewards, base.terminations, base.truncations)
    model = algorithm("MultiInputPolicy", DictEnv(), dataset=dataset, batch_size=8, seed=0, policy_kwargs=TINY).learn(3)
    assert model.predict(DictEnv.observation_space.sample())[0].shape == (2,)


def _actor(action_space: gym.spaces.Box, **kwargs) -> MixtureActor:
    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    return MixtureActor(obs_space, action_space, FlattenExtractor(obs_space), 3, net_arch=[16], **kwargs)


def test_tanh_means_stay_inside_the_action_bounds_and_default_means_do_not():
    bounds = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))
    far = th.full((64, 3), 1e4)  # far outside the data: an unbounded mean goes wherever the network takes it
    bounded, free = _actor(bounds, tanh_means=True), _actor(bounds)
    with th.no_grad():
        for actor in (bounded, free):
            actor.means.weight.fill_(1.0)
        bounded_means, free_means = bounded(far).means, free(far).means
    assert th.all(bounded_means >= th.tensor([-2.0, 0.0])) and th.all(bounded_means <= th.tensor([2.0, 1.0]))
    assert th.allclose(bounded_means, th.tensor([2.0, 1.0]).expand_as(bounded_means))  # saturated at the upper bounds
    assert free_means.max() > 100


def test_min_std_is_the_components_scale_floor():
    actor = _actor(gym.spaces.Box(-1.0, 1.0, (2,), np.float32), min_std=0.05, init_std=0.3)
    with th.no_grad():
        actor.scales.bias.fill_(-1e3)  # softplus -> 0: only the floor is left
        assert th.allclose(actor(th.zeros(4, 3)).stds, th.tensor(0.05))


def test_mixture_options_are_checked():
    with pytest.raises(ValueError, match="min_std < init_std"):
        _actor(gym.spaces.Box(-1.0, 1.0, (1,), np.float32), min_std=0.5, init_std=0.5)
    with pytest.raises(ValueError, match="finite action bounds"):
        _actor(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32), tanh_means=True)


def test_tanh_means_survive_save_and_load(tmp_path):
    model = CRR("MlpPolicy", BoxEnv(), dataset=make_dataset(), batch_size=8, policy_kwargs=dict(TINY, tanh_means=True))
    model.learn(2)
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model")
    obs = th.randn(5, 3)
    assert loaded.actor.tanh_means and th.equal(loaded.actor(obs).means, model.actor(obs).means)


def test_predict_refuses_nan_or_inf_observations_naming_the_rows(dataset):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    obs = np.zeros((4, 3), np.float32)
    obs[2, 1], obs[3, 0] = np.nan, np.inf
    with pytest.raises(ValueError, match=r"observation: NaN or inf in the observation\(s\) at batch rows \[2, 3\]"):
        model.predict(obs, deterministic=True)
    recurrent = CRR("MlpLstmPolicy", BoxEnv(), dataset=dataset, batch_size=4, sequence_length=5, policy_kwargs=TINY, seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        recurrent.predict(obs, episode_start=np.ones(4, bool), deterministic=True)
    assert model.predict(obs[:2], deterministic=True)[0].shape == (2, 1)


def test_frames_smaller_than_natures_cnn_takes_are_refused_naming_pixel_encoder():
    from sb3_crr.encoders import PixelEncoder

    rng = np.random.default_rng(0)
    n = 8
    frames = OfflineDataset(
        rng.integers(0, 255, (n + 1, 3, 16, 16), dtype=np.uint8), rng.uniform(-1, 1, (n, 1)).astype(np.float32),
        np.zeros(n, np.float32), np.arange(n) == n - 1, np.zeros(n, bool),
        observation_space=gym.spaces.Box(0, 255, (3, 16, 16), np.uint8), action_space=gym.spaces.Box(-1, 1, (1,)),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"frames of \(16, 16\) pixels are smaller than SB3's NatureCNN takes \(36x36"):
        CRR("CnnPolicy", None, dataset=frames, batch_size=4)
    encoder = dict(features_extractor_class=PixelEncoder, net_arch=[8])
    CRR("CnnPolicy", None, dataset=frames, batch_size=4, policy_kwargs=encoder).learn(1)
