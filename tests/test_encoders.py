"""The pixel encoder: the paper's ResNet torso per camera (A.4.2), with SB3's policies, and CRR learning from pixels."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_crr import CRR, OfflineDataset
from sb3_crr.encoders import RESNET_SIZES, PixelEncoder, ResNetStack

SIZE = 12  # pixels per side of the tiny images


def dict_space(cameras=("left", "right"), proprio_dim=5, channels_first=True) -> spaces.Dict:
    shape = (3, SIZE, SIZE) if channels_first else (SIZE, SIZE, 3)
    space = {key: spaces.Box(0, 255, shape, np.uint8) for key in cameras}
    space["proprio"] = spaces.Box(-np.inf, np.inf, (proprio_dim,), np.float32)
    return spaces.Dict(space)


def test_the_paper_size_is_the_impala_resnet():
    encoder = PixelEncoder(dict_space(cameras=("camera",)), size="paper")
    stack = encoder.stacks["camera"]
    convolutions = [m for m in stack.modules() if isinstance(m, th.nn.Conv2d)]
    assert [c.out_channels for c in convolutions] == [16] * 5 + [32] * 10  # per group: 1 + 2 blocks x 2 convs
    assert all(c.kernel_size == (3, 3) for c in convolutions)
    assert sum(isinstance(m, th.nn.MaxPool2d) for m in stack.modules()) == 3
    assert stack.output_dim == 256 == RESNET_SIZES["paper"]["output_dim"]


def test_each_camera_has_its_own_stack_and_the_features_end_with_the_proprioception():
    encoder = PixelEncoder(dict_space(), size="small", output_dim=8)
    assert encoder.features_dim == 2 * 8 + 5
    assert encoder.stacks["left"] is not encoder.stacks["right"]
    assert not set(map(id, encoder.stacks["left"].parameters())) & set(map(id, encoder.stacks["right"].parameters()))
    obs = {"left": th.rand(4, 3, SIZE, SIZE), "right": th.rand(4, 3, SIZE, SIZE), "proprio": th.randn(4, 5)}
    features = encoder(obs)
    assert features.shape == (4, 21)
    th.testing.assert_close(features[:, 16:], obs["proprio"])
    changed = encoder({**obs, "right": th.rand(4, 3, SIZE, SIZE)})
    th.testing.assert_close(changed[:, :8], features[:, :8])  # the left camera's features see the left camera only
    assert not th.allclose(changed[:, 8:16], features[:, 8:16])


def test_camera_keys_that_would_share_one_encoder_are_an_error():
    with pytest.raises(ValueError, match="name the same module once '.' becomes '_'"):
        PixelEncoder(dict_space(cameras=("cam.left", "cam_left")), size="small", output_dim=8)


def test_a_single_image_box_is_encoded_like_one_camera():
    encoder = PixelEncoder(spaces.Box(0, 255, (3, SIZE, SIZE), np.uint8), output_dim=8)
    assert encoder(th.rand(2, 3, SIZE, SIZE)).shape == (2, 8)


def test_bad_spaces_and_sizes_are_errors_naming_the_problem():
    with pytest.raises(ValueError, match=r"observation_space\['left'\].*channel-last"):
        PixelEncoder(dict_space(channels_first=False))
    with pytest.raises(ValueError, match="no image key"):
        PixelEncoder(spaces.Dict({"proprio": spaces.Box(-1, 1, (3,), np.float32)}))
    with pytest.raises(ValueError, match="size: 'huge'"):
        PixelEncoder(dict_space(), size="huge")
    with pytest.raises(ValueError, match="one entry per group"):
        ResNetStack((3, SIZE, SIZE), channels=(8, 8), blocks=(1,), output_dim=4)


# ------------------------------------------------------------------ CRR from pixels
def best_action(position: np.ndarray) -> np.ndarray:
    return 0.8 * position


class BarBandit(gym.Env):
    """
    One-step episodes whose observation is a camera image with a bright vertical bar at a random column, and a
    proprioceptive vector of noise: the reward 1 − |a − 0.8 p| depends on the bar's position p ∈ [-1, 1] alone.
    """

    observation_space = spaces.Dict(
        {"camera": spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8), "proprio": spaces.Box(-np.inf, np.inf, (2,), np.float32)}
    )
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._column = int(self.np_random.integers(SIZE))
        return observe(np.array([self._column]), self.np_random), {}

    def step(self, action):
        reward = 1.0 - float(np.abs(action - best_action(position(np.array([self._column])))).sum())
        return observe(np.array([self._column]), self.np_random), reward, True, False, {}


def position(columns: np.ndarray) -> np.ndarray:
    return (2 * columns / (SIZE - 1) - 1)[:, None].astype(np.float32)


def observe(columns: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    images = np.zeros((len(columns), SIZE, SIZE, 3), np.uint8)
    images[np.arange(len(columns)), :, columns] = 255
    observation = {"camera": images, "proprio": rng.standard_normal((len(columns), 2)).astype(np.float32)}
    return observation if len(columns) > 1 else {key: value[0] for key, value in observation.items()}


def bar_dataset(n: int = 1000, seed: int = 0) -> OfflineDataset:
    """Half the actions near-optimal, half near the opposite action (channel-last images, as an env logs them)."""
    rng = np.random.default_rng(seed)
    columns = rng.integers(SIZE, size=n)
    good = rng.random(n) < 0.5
    best = best_action(position(columns))
    actions = np.where(good, 1.0, -1.0)[:, None] * best + rng.normal(0, 0.05, (n, 1))
    actions = np.clip(actions, -1, 1).astype(np.float32)
    rewards = 1.0 - np.abs(actions - best).sum(axis=1)
    observations = {key: np.repeat(value, 2, axis=0) for key, value in observe(columns, rng).items()}
    return OfflineDataset(observations, actions, rewards, np.ones(n, bool), np.zeros(n, bool))


def mean_reward(model: CRR, n: int = 300) -> float:
    columns = np.random.default_rng(1).integers(SIZE, size=n)
    actions, _ = model.predict(observe(columns, np.random.default_rng(2)), deterministic=True)
    return float((1.0 - np.abs(actions - best_action(position(columns))).sum(axis=1)).mean())


def test_crr_with_the_pixel_encoder_beats_bc_and_the_behaviour_data_from_pixels():
    dataset = bar_dataset()
    common = dict(
        dataset=dataset,
        batch_size=64,
        learning_rate=1e-3,
        seed=0,
        target_update_interval=10,
        policy_kwargs=dict(
            net_arch=[32],
            n_components=1,
            n_atoms=21,
            v_min=-1.0,
            v_max=1.0,
            features_extractor_class=PixelEncoder,
            features_extractor_kwargs=dict(channels=(8,), blocks=(1,), output_dim=32),
        ),
    )
    # exp with beta = 0.1 (the low end of the paper's sweep, A.4.2): rewards in [-1, 1] give advantages of a few
    # tenths, which beta = 1 would weigh almost uniformly
    crr = CRR("MultiInputPolicy", BarBandit(), filter="exp", advantage="mean", beta=0.1, **common)
    assert crr.replay_buffer.observations["camera"].dtype == th.uint8  # the buffer keeps the frames as bytes
    assert crr.replay_buffer.observations["camera"].shape[1:] == (3, SIZE, SIZE)  # transposed once, to CHW
    crr.learn(400)
    bc = CRR("MultiInputPolicy", BarBandit(), filter="bc", **common).learn(400)
    behaviour = float(dataset.rewards.mean())
    crr_score, bc_score = mean_reward(crr), mean_reward(bc)
    # the Gaussian BC policy averages the good and the opposite actions; CRR's filter keeps the good ones
    assert crr_score > bc_score + 0.05, (crr_score, bc_score)  # margins 0.10 to 0.24 over seeds 0-2
    assert crr_score > behaviour + 0.05, (crr_score, behaviour)


def test_a_pixel_model_saves_and_loads_with_its_encoder(tmp_path):
    dataset = bar_dataset(n=50)
    kwargs = dict(features_extractor_class=PixelEncoder, features_extractor_kwargs=dict(output_dim=8))
    model = CRR(
        "MultiInputPolicy", BarBandit(), dataset=dataset, batch_size=8, seed=0, policy_kwargs=dict(net_arch=[8], **kwargs)
    )
    model.learn(2)
    model.save(tmp_path / "pixels")
    loaded = CRR.load(tmp_path / "pixels", env=BarBandit())
    assert isinstance(loaded.actor.features_extractor, PixelEncoder)
    obs = observe(np.arange(4), np.random.default_rng(0))
    np.testing.assert_allclose(loaded.predict(obs, mode="deterministic")[0], model.predict(obs, mode="deterministic")[0])
