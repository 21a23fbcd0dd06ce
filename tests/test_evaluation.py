import types

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY, BoxEnv, ContextualBandit, mixed_quality_dataset
from stable_baselines3.common.env_util import make_vec_env

from sb3_crr import CRR, OfflineDataset
from sb3_crr.evaluation import (
    PROTOCOLS,
    SnapshotEvaluation,
    acting_draws,
    aggregate_seeds,
    evaluate,
    normalized_score,
    seed_score,
)
from sb3_crr.presets import PRESETS, preset


def test_protocol_best_snapshot_and_seed_arithmetic():
    # three seeds, snapshots' mean returns made up
    snapshots = {0: [10.0, 50.0, 30.0], 1: [20.0, 40.0, 45.0], 2: [60.0, 5.0, 5.0]}
    scores = [seed_score(means) for means in snapshots.values()]
    assert scores == [50.0, 45.0, 60.0]
    mean, std = aggregate_seeds(scores)
    assert mean == pytest.approx(155 / 3)
    assert std == pytest.approx(np.std([50.0, 45.0, 60.0]))
    with pytest.raises(ValueError):
        seed_score([])
    paper = PROTOCOLS["paper"]
    assert (paper.snapshot_interval, paper.n_episodes, paper.n_seeds) == (50_000, 300, 3)


def test_evaluate_returns_per_episode_results_over_vec_envs(dataset):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    env = make_vec_env(BoxEnv, n_envs=2, seed=0)
    result = evaluate(model, env, n_episodes=4, mode="stochastic")
    assert result.returns.shape == (4,) and (result.lengths == 20).all()
    for mode in ("deterministic", "cwp", "cwp_stochastic", "cwp_components", None):
        assert np.isfinite(evaluate(model, env, n_episodes=2, mode=mode).returns).all()
    assert model.policy.acting_mode == "cwp"  # the default; evaluation names a mode; it changes nothing in the model
    for n_episodes in (0, -1, 1.5):
        with pytest.raises(ValueError, match=f"n_episodes must be a whole number of episodes >= 1, got {n_episodes}"):
            evaluate(model, env, n_episodes=n_episodes)
    with pytest.raises(ValueError, match="acting mode"):
        evaluate(model, env, n_episodes=2, mode="greedy")


def test_evaluate_without_an_env_uses_the_models_and_refuses_one_whose_spaces_do_not_fit(dataset, tmp_path):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model", env=make_vec_env(BoxEnv, n_envs=1, seed=0))  # no dataset, no env id
    assert evaluate(loaded, n_episodes=2, mode="deterministic").returns.shape == (2,)
    with pytest.raises(ValueError, match="no env, no dataset that names one and no env id; pass env="):
        evaluate(CRR.load(tmp_path / "model"), n_episodes=1)
    with pytest.raises(ValueError, match=r"env: its observation space Box\(.*\(4,\).* does not fit the model's Box"):
        evaluate(model, BoxEnv(obs_dim=4), n_episodes=1)
    with pytest.raises(ValueError, match="env: its action space .* does not fit"):
        evaluate(model, BoxEnv(action_dim=2), n_episodes=1)
    wide = BoxEnv()
    wide.observation_space = gym.spaces.Box(-10.0, 10.0, (3,), np.float32)  # other bounds, the same shape: it fits
    assert evaluate(model, wide, n_episodes=1).returns.shape == (1,)
    bandit_model().save(tmp_path / "bandit")
    bandit = CRR.load(tmp_path / "bandit", env=make_vec_env(ContextualBandit, n_envs=1))
    first, again = (evaluate(bandit, n_episodes=5, mode="stochastic", seed=3).returns for _ in range(2))
    np.testing.assert_array_equal(first, again)  # the model's own env is seeded too: the same episodes
    assert not np.array_equal(first, evaluate(bandit, n_episodes=5, mode="stochastic", seed=4).returns)


class StackedFrames(gym.Env):
    """Four stacked RGB frames, channel-last (84, 84, 12), as VecFrameStack gives them."""

    observation_space = gym.spaces.Box(0, 255, (16, 16, 12), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        return self.observation_space.sample(), 0.0, False, self.t >= 3, {}


def test_evaluate_takes_channel_last_stacked_frames_for_a_channel_first_policy():
    from sb3_crr.encoders import PixelEncoder

    rng, n = np.random.default_rng(0), 6
    frames = OfflineDataset(
        rng.integers(0, 255, (n + 1, 12, 16, 16), dtype=np.uint8), rng.uniform(-1, 1, (n, 1)).astype(np.float32),
        np.zeros(n, np.float32), np.arange(n) == n - 1, np.zeros(n, bool),
        observation_space=gym.spaces.Box(0, 255, (12, 16, 16), np.uint8), action_space=StackedFrames.action_space,
    )  # fmt: skip
    encoder = dict(features_extractor_class=PixelEncoder, net_arch=[8])
    model = CRR("CnnPolicy", None, dataset=frames, batch_size=4, policy_kwargs=encoder)
    assert evaluate(model, StackedFrames(), n_episodes=1, mode="deterministic").lengths.tolist() == [3]


def bandit_model(seed: int = 0) -> CRR:
    data = mixed_quality_dataset(200)
    return CRR("MlpPolicy", ContextualBandit(), dataset=data, batch_size=16, policy_kwargs=TINY, seed=seed)


def bandit_returns(model: CRR, mode: str, seed: int | None) -> np.ndarray:
    """20 one-step episodes of the bandit from its env seed 0: they differ only by the policy's draws."""
    return evaluate(model, make_vec_env(ContextualBandit, n_envs=2, seed=0), n_episodes=20, mode=mode, seed=seed).returns


@pytest.mark.parametrize("mode", ["stochastic", "cwp", "cwp_stochastic"])
def test_a_seeded_evaluation_repeats_its_draws_whatever_ran_before_and_gives_torchs_stream_back(mode):
    model = bandit_model()
    first = bandit_returns(model, mode, seed=3)
    th.rand(5)  # the caller's stream moves on between the two evaluations
    before = th.get_rng_state()
    assert np.array_equal(bandit_returns(model, mode, seed=3), first)
    assert th.equal(th.get_rng_state(), before)  # the caller's stream as it was
    assert not np.array_equal(bandit_returns(model, mode, seed=4), first)  # the seed decides the draws
    th.manual_seed(0)
    unseeded = bandit_returns(model, mode, seed=None)
    assert not th.equal(th.get_rng_state(), before)  # no seed: the draws came from torch's stream
    th.manual_seed(0)
    assert np.array_equal(bandit_returns(model, mode, seed=None), unseeded)


def test_a_seeded_evaluation_in_an_env_id_seeds_the_env_it_makes():
    gym.register("SeededEvaluationBandit-v0", entry_point=ContextualBandit)
    model = bandit_model()
    returns = [evaluate(model, "SeededEvaluationBandit-v0", n_episodes=8, mode="cwp", seed=seed).returns for seed in (1, 1, 2)]
    assert np.array_equal(returns[0], returns[1]) and not np.array_equal(returns[0], returns[2])


def test_acting_draws_on_a_device_it_cannot_seed_is_an_error_not_an_unseeded_evaluation():
    with pytest.raises(ValueError, match="cannot be seeded"), acting_draws(types.SimpleNamespace(device=th.device("mps")), 0):
        pass
    with acting_draws(types.SimpleNamespace(device=th.device("mps")), None):
        pass  # no seed: nothing to seed, on any device


def test_seeded_snapshots_do_not_depend_on_torchs_stream():
    scores = []
    for stream_seed in (0, 99):
        model = bandit_model()  # seeds torch's stream too (SB3's set_random_seed)
        th.manual_seed(stream_seed)  # another stream while it learns; its training draws from its own
        callback = SnapshotEvaluation(make_vec_env(ContextualBandit, n_envs=2, seed=0), 10, 20, mode="cwp", seed=7)
        model.learn(20, callback=callback)
        scores.append([result.returns for _, result in callback.snapshots])
    assert all(np.array_equal(a, b) for a, b in zip(*scores, strict=True)) and len(scores[0]) == 2


def test_snapshot_callback_records_the_protocol(dataset):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    seen = []
    callback = SnapshotEvaluation(BoxEnv(), snapshot_interval=10, n_episodes=2, on_snapshot=lambda step, r: seen.append(step))
    model.learn(30, callback=callback)
    assert seen == [10, 20, 30]
    assert callback.score == max(result.mean for _, result in callback.snapshots)


def test_presets_are_valid_crr_keywords(dataset):
    assert {"bc", "crr_exp", "crr_binary", "crr_binary_max", "crr_binary_max_nocwp", "crr_binary_max_kstep5"} <= set(PRESETS)
    for name in PRESETS:
        kwargs = preset(name)
        kwargs["policy_kwargs"] = {**kwargs.get("policy_kwargs", {}), **TINY}
        kwargs["batch_size"] = 8
        model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, **kwargs)
        model.learn(2)
    with pytest.raises(KeyError, match="presets"):
        preset("crr_softmax")


class ScriptedSuccessEnv(BoxEnv):
    """Episodes of 5 steps; episode k succeeds when k % 3 == 0. ``info[key]`` is True at every step before the last,
    so that only the episode's last step may decide its success."""

    def __init__(self, key: str = "is_success") -> None:
        super().__init__()
        self.key = key
        self.episode = -1

    def reset(self, *, seed=None, options=None):
        self.episode += 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, _, _ = super().step(action)
        last = self._t >= 5
        return obs, reward, terminated, last, {self.key: (self.episode % 3 == 0) if last else True}


@pytest.mark.parametrize("key", ["is_success", "success"])
def test_success_rate_counts_the_success_reported_at_each_episodes_last_step(dataset, key):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    env = make_vec_env(lambda: ScriptedSuccessEnv(key), n_envs=1, seed=0)
    result = evaluate(model, env, n_episodes=6)
    np.testing.assert_array_equal(result.successes, [True, False, False, True, False, False])
    assert result.success_rate == pytest.approx(1 / 3)
    assert "success rate 0.33" in result.summary()


def test_an_env_that_reports_no_success_has_no_success_rate(dataset):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    result = evaluate(model, make_vec_env(BoxEnv, n_envs=1, seed=0), n_episodes=2)
    assert result.successes is None and result.success_rate is None and "success" not in result.summary()


def test_normalised_score_is_d4rls_and_comes_from_the_models_dataset(dataset):
    assert normalized_score(np.array([10.0, 30.0]), 10.0, 50.0) == pytest.approx([0.0, 50.0])
    with pytest.raises(ValueError, match="ref_max_score equals ref_min_score"):
        normalized_score(1.0, 2.0, 2.0)
    dataset.metadata.update(ref_min_score=-100.0, ref_max_score=0.0)
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    result = evaluate(model, make_vec_env(BoxEnv, n_envs=1, seed=0), n_episodes=2)
    assert result.reference_scores == (-100.0, 0.0)
    assert result.normalized_score == pytest.approx(100.0 * (result.mean + 100.0) / 100.0)
    given = evaluate(model, make_vec_env(BoxEnv, n_envs=1, seed=0), n_episodes=1, ref_scores=(0.0, 1.0))
    assert given.reference_scores == (0.0, 1.0)  # given scores win over the dataset's


def test_snapshots_log_the_success_rate(dataset):
    model = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, policy_kwargs=TINY, seed=0)
    callback = SnapshotEvaluation(make_vec_env(ScriptedSuccessEnv, n_envs=1, seed=0), snapshot_interval=5, n_episodes=3)
    model.learn(5, callback=callback, log_interval=None)
    assert callback.snapshots[0][1].success_rate == pytest.approx(1 / 3)
    assert model.logger.name_to_value["eval/success_rate"] == pytest.approx(1 / 3)


def test_the_paper_preset_is_the_papers_configuration_and_a_copy():
    paper = preset("paper")
    assert (paper["learning_rate"], paper["batch_size"], paper["acting_mode"]) == (1e-4, 1024, "cwp")
    assert paper["policy_kwargs"]["net_arch"] == "paper" and paper["policy_kwargs"]["n_atoms"] == 21
    paper["policy_kwargs"]["n_atoms"] = 1
    assert preset("paper")["policy_kwargs"]["n_atoms"] == 21
