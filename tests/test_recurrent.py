"""Recurrent CRR (RCRR): sequence windows, masking, burn-in, state handling, the L = 1 equivalence, save/load."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import BoxEnv, make_dataset, share_memoryless_networks
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv
from test_buffers import _dataset_with_ids
from test_policies import DictEnv, ImageEnv

from sb3_crr import CRR, OfflineDataset, OfflineReplayBuffer
from sb3_crr.evaluation import evaluate
from sb3_crr.networks import LstmCore, PaperNetwork, Torso
from sb3_crr.policies import RecurrentCRRPolicy
from sb3_crr.steps import sequence_inputs

LSTM = dict(net_arch=[16], lstm_hidden_size=8)


def tiny(env=None, dataset=None, **kwargs):
    policy_kwargs = {**LSTM, **kwargs.pop("policy_kwargs", {})}
    kwargs.setdefault("sequence_length", 5)
    return CRR(
        kwargs.pop("policy", "MlpLstmPolicy"),
        env if env is not None else BoxEnv(),
        dataset=dataset if dataset is not None else make_dataset(),
        batch_size=kwargs.pop("batch_size", 8),
        seed=0,
        policy_kwargs=policy_kwargs,
        **kwargs,
    )


def losses_on(model, windows, seed=1):
    """The (critic loss, actor loss, stats) of ``model``'s step on ``windows``, with the policy's draws seeded."""
    th.manual_seed(seed)
    unrolled = sequence_inputs(model.policy, windows, model.burn_in, model.gamma, model.reward_scale, model.k_step > 1)
    q_estimate = None if model.k_step == 1 else model._sequence_kstep_return(unrolled.inputs, unrolled)
    return model._compose_losses(unrolled.inputs, q_estimate)


# ---------------------------------------------------------------------- windows
def test_windows_never_cross_an_episode_end_and_left_pad_the_burn_in():
    buffer = OfflineReplayBuffer(_dataset_with_ids([2, 7, 3], [True, False, True]))
    th.manual_seed(0)
    windows = buffer.sample_sequences(256, sequence_length=3, burn_in=4, time_major=True)
    assert windows.observations.shape == (8, 256, 2) and windows.actions.shape == (7, 256, 1)
    episode, step = windows.observations[..., 0], windows.observations[..., 1]
    assert th.equal(episode, episode[:1].expand_as(episode)), "a window crosses an episode boundary"
    lengths = th.tensor([2, 7, 3])[episode[0].long()]
    for column in range(256):
        valid = windows.mask[:, column].bool()
        steps = step[:-1, column][valid]
        assert th.equal(steps, steps[0] + th.arange(len(steps))), "real steps must be consecutive"
        assert valid[4], "the first trained step is always real"
        first_real = int(valid.int().argmax())
        assert first_real == 0 or steps[0] == 0, "left padding only before the episode's first step"
        assert int(steps[-1]) == min(int(lengths[column]) - 1, int(step[4, column]) + 2)
        assert th.equal(windows.rewards[:, column][valid], steps)  # the reward of step t is t in this dataset
    assert (windows.mask[:4] == 0).any() and (windows.mask[4:] == 0).any()  # both kinds of padding were drawn


def test_period_windows_start_on_the_episode_grid():
    buffer = OfflineReplayBuffer(_dataset_with_ids([5, 3, 8], [True, False, True]))
    th.manual_seed(0)
    windows = buffer.sample_sequences(512, sequence_length=2, period=3)
    starts = {(int(e), int(t)) for e, t in windows.observations[:, 0].tolist()}
    assert starts == {(0, 0), (0, 3), (1, 0), (2, 0), (2, 3), (2, 6)}


# ---------------------------------------------------------------------- masking and burn-in
def test_padded_steps_give_no_loss():
    model = tiny(dataset=make_dataset(n_episodes=4, length=6), sequence_length=5, burn_in=3, policy_kwargs=dict(n_atoms=11))
    th.manual_seed(0)
    windows = model.replay_buffer.sample_sequences(32, 5, burn_in=3, time_major=True)
    assert (windows.mask[3:] == 0).any() and (windows.mask[:3] == 0).any()
    pad = windows.mask == 0
    # observation j is real when step j is, or step j - 1 is (the episode's final observation)
    valid = th.nn.functional.pad(windows.mask, (0, 0, 1, 1)).bool()  # (W + 2, B): steps -1 .. W
    pad_obs = ~(valid[1:] | valid[:-1])
    garbage = windows._replace(
        observations=th.where(pad_obs[..., None], 1e3, windows.observations),
        actions=th.where(pad[..., None], -7.0, windows.actions),
        rewards=th.where(pad, 1e3, windows.rewards),
    )
    for clean, dirty in zip(losses_on(model, windows), losses_on(model, garbage)):
        th.testing.assert_close(clean, dirty)


def test_burn_in_steps_give_no_gradient_and_no_loss_but_set_the_state():
    model = tiny(sequence_length=4, burn_in=3)
    th.manual_seed(0)
    windows = model.replay_buffer.sample_sequences(16, 4, burn_in=3, time_major=True)
    observations = windows.observations.clone().requires_grad_(True)
    critic_loss, actor_loss, _ = losses_on(model, windows._replace(observations=observations))
    (critic_loss + actor_loss).backward()
    assert observations.grad[:3].abs().max() == 0, "gradient flowed into the burn-in prefix"
    assert observations.grad[3:].abs().max() > 0
    # the prefix's actions and rewards are not trained on; its observations do set the state
    other_prefix = windows._replace(actions=windows.actions.clone(), rewards=windows.rewards.clone())
    other_prefix.actions[:3], other_prefix.rewards[:3] = 0.5, 9.0
    th.testing.assert_close(losses_on(model, windows)[:2], losses_on(model, other_prefix)[:2])
    shifted = windows._replace(observations=windows.observations.clone())
    shifted.observations[:3] += 1.0
    # the same draws (losses_on seeds them): without the prefix's effect on the state the losses would be bit-equal
    assert losses_on(model, windows)[0].item() != losses_on(model, shifted)[0].item()


# ---------------------------------------------------------------------- L = 1 equals the feed-forward step
@pytest.mark.parametrize(
    "policy_kwargs, filter_, advantage",
    [
        (dict(n_atoms=21, v_min=0.0, v_max=100.0, n_components=1), "exp", "mean"),
        (dict(n_atoms=1, n_components=1, n_critics=2), "binary", "max"),
    ],
)
def test_recurrent_loss_at_length_one_equals_the_feed_forward_loss(policy_kwargs, filter_, advantage):
    dataset = make_dataset(n_episodes=4, length=20)
    common = dict(dataset=dataset, filter=filter_, advantage=advantage, seed=0, policy_kwargs={**LSTM, **policy_kwargs})
    recurrent = CRR("MlpLstmPolicy", BoxEnv(), sequence_length=1, **common)
    feedforward = CRR("MlpPolicy", BoxEnv(), **{**common, "policy_kwargs": {"net_arch": [16], **policy_kwargs}})
    ff, rec = feedforward.policy, recurrent.policy
    share_memoryless_networks(ff, rec, ("actor", "critic", "actor_target", "critic_target"))
    recurrent.replay_buffer.generator.manual_seed(0)  # the buffer draws from its own generator
    starts = recurrent.replay_buffer.sample_indices(40)
    recurrent.replay_buffer.generator.manual_seed(0)
    windows = recurrent.replay_buffer.sample_sequences(40, 1, time_major=True)
    rec_losses = losses_on(recurrent, windows)
    th.manual_seed(1)
    ff_losses = feedforward._losses(feedforward.replay_buffer.get(starts))
    for rec_value, ff_value in zip(rec_losses, ff_losses):
        th.testing.assert_close(rec_value, ff_value, rtol=1e-5, atol=1e-6)
    gradients = []
    for loss in (rec_losses[0] + rec_losses[1], ff_losses[0] + ff_losses[1]):
        rec.zero_grad()
        loss.backward()
        gradients.append([p.grad.clone() for p in (*rec.actor.parameters(), *rec.critic.parameters()) if p.grad is not None])
    assert len(gradients[0]) == len(gradients[1]) > 0
    for rec_grad, ff_grad in zip(*gradients):
        th.testing.assert_close(rec_grad, ff_grad, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------- acting with a state
def test_predict_carries_the_state_and_resets_it_at_episode_starts():
    model = tiny(acting_mode="deterministic").learn(5)  # a fixed action per state, so that states are compared
    observations = np.random.default_rng(0).standard_normal((6, 2, 3)).astype(np.float32)
    fresh, fresh_state = model.predict(observations[0], deterministic=True)
    assert [s.shape for s in fresh_state] == [(1, 2, 8)] * 4  # (h_pi, c_pi, h_qf, c_qf)
    state = fresh_state
    for obs in observations[1:]:
        _, state = model.predict(obs, state=state, deterministic=True)
    remembered, _ = model.predict(observations[0], state=state, deterministic=True)
    assert not np.allclose(remembered, fresh), "the state changes the action"
    reset, reset_state = model.predict(observations[0], state=state, episode_start=np.array([True, False]), deterministic=True)
    np.testing.assert_allclose(reset[0], fresh[0], rtol=1e-6)  # env 0 starts afresh, env 1 remembers
    np.testing.assert_allclose(reset[1], remembered[1], rtol=1e-6)
    for part, expected in zip(reset_state, fresh_state):
        np.testing.assert_allclose(part[:, 0], expected[:, 0], rtol=1e-6)
    with pytest.raises(ValueError, match="state must be"):
        model.predict(observations[0], state=state[:2])


def _rollout(model, observations):
    """The actions of ``model`` along ``(T, n_envs, ...)`` observations, one episode per env."""
    th.manual_seed(0)  # CWP samples its candidates
    state, actions = None, []
    for t, obs in enumerate(observations):
        action, state = model.predict(obs, state=state, episode_start=np.full(len(obs), t == 0), deterministic=True)
        actions.append(action)
    return np.stack(actions)


def test_save_load_gives_the_same_actions_for_the_same_observation_sequence(tmp_path):
    observations = np.random.default_rng(1).standard_normal((8, 3, 3)).astype(np.float32)
    for shared in (False, True):
        model = tiny(normalize_observations=True, acting_mode="cwp", policy_kwargs=dict(shared_lstm=shared)).learn(10)
        model.save(tmp_path / f"rcrr_{shared}")
        loaded = CRR.load(tmp_path / f"rcrr_{shared}", env=None)
        assert isinstance(loaded.policy, RecurrentCRRPolicy) and loaded.policy.shared_lstm is shared
        assert loaded.replay_buffer is None and loaded.sequence_length == 5
        np.testing.assert_array_equal(_rollout(loaded, observations), _rollout(model, observations))
        model.policy.save(tmp_path / f"policy_{shared}")  # the policy alone, as SB3's policy.save / Policy.load
        policy = RecurrentCRRPolicy.load(tmp_path / f"policy_{shared}")
        np.testing.assert_array_equal(_rollout(policy, observations), _rollout(model, observations))
        loaded.set_dataset(make_dataset())
        loaded.learn(3)


# ---------------------------------------------------------------------- every option, recurrent
@pytest.mark.parametrize(
    "kwargs",
    [
        dict(filter="exp", advantage="mean"),
        dict(filter="binary", advantage="max", acting_mode="cwp"),
        dict(filter="bc", acting_mode="cwp_components"),
        dict(k_step=3, advantage="mean"),
        dict(burn_in=4, sequence_period=5),
        dict(max_grad_norm=1.0, tau=0.5, reward_scale=0.1, normalize_observations=True),
        dict(policy_kwargs=dict(n_atoms=1, n_critics=2)),
        dict(n_target_samples=3),
        dict(policy_kwargs=dict(n_atoms=11, n_critics=2, shared_lstm=True, n_lstm_layers=2)),
        dict(policy_kwargs=dict(net_arch=dict(pi=[8], qf=[16, 16]), critic_layer_norm=True)),
    ],
)
def test_every_option_trains_recurrent_without_nan(kwargs):
    model = tiny(**kwargs)
    model.set_logger(configure(None, []))
    model.learn(6)
    for param in model.policy.parameters():
        assert th.isfinite(param).all()
    action, state = model.predict(np.zeros((2, 3), np.float32), mode="cwp")
    assert action.shape == (2, 1) and np.isfinite(action).all()


def test_shared_lstm_is_trained_by_the_actor_loss_only():
    model = tiny(policy_kwargs=dict(shared_lstm=True))
    assert model.policy.critic.core is None and model.policy.critic.features_extractor is None
    critic_params = {id(p) for p in model.critic.parameters()}
    assert not critic_params & {id(p) for p in model.actor.core.parameters()}
    th.manual_seed(0)
    windows = model.replay_buffer.sample_sequences(8, 5, time_major=True)
    critic_loss, _, _ = losses_on(model, windows)
    critic_loss.backward()
    assert all(p.grad is None for p in model.actor.parameters())


def test_image_and_dict_observations_train_and_act_recurrent():
    rng = np.random.default_rng(0)
    base = make_dataset(n_episodes=2, length=10, action_dim=2)
    observations = {"observation": base.observations, "desired_goal": base.observations[:, :2].copy()}
    dicts = OfflineDataset(observations, base.actions, base.rewards, base.terminations, base.truncations)
    model = tiny(DictEnv(), dicts, policy="MultiInputLstmPolicy", sequence_length=3).learn(3)
    action, state = model.predict(DictEnv.observation_space.sample())
    assert action.shape == (2,) and len(state) == 4
    images = rng.integers(0, 256, (2 * 11, 36, 36, 3), dtype=np.uint8)  # channel-last: transposed once
    pictures = OfflineDataset(images, base.actions[:, :1], base.rewards, base.terminations, base.truncations)
    model = tiny(ImageEnv(), pictures, policy="CnnLstmPolicy", sequence_length=3, batch_size=2).learn(2)
    assert model.replay_buffer.observations.dtype == th.uint8
    assert model.predict(ImageEnv.observation_space.sample(), mode="cwp")[0].shape == (1,)


def test_evaluate_passes_the_state_back_and_resets_it_at_episode_starts(monkeypatch):
    model = tiny(acting_mode="cwp").learn(3)
    calls = []
    predict = RecurrentCRRPolicy.predict

    def recording(self, observation, state=None, episode_start=None, deterministic=False, mode=None):
        calls.append((state is None, np.asarray(episode_start).tolist(), mode))
        return predict(self, observation, state, episode_start, deterministic, mode)

    monkeypatch.setattr(RecurrentCRRPolicy, "predict", recording)
    result = evaluate(model, DummyVecEnv([BoxEnv]), n_episodes=2, mode="cwp")
    assert result.lengths.tolist() == [20, 20] and len(calls) == 40
    assert calls[0] == (True, [True], "cwp") and not any(none for none, _, _ in calls[1:])
    assert [t for t, (_, start, _) in enumerate(calls) if start == [True]] == [0, 20]


def test_eval_callback_evaluates_with_the_state_inside_learn(tmp_path):
    model = tiny()
    callback = EvalCallback(BoxEnv(), eval_freq=5, n_eval_episodes=2, log_path=str(tmp_path))
    model.learn(10, callback=callback)
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [5, 10]


def test_defaults_follow_the_paper_and_the_paper_networks_build():
    model = tiny(sequence_length=None, batch_size=None)
    assert (model.batch_size, model.sequence_length, model.burn_in, model.sequence_period) == (128, 40, 0, 1)
    assert CRR("MlpPolicy", BoxEnv(), dataset=make_dataset()).batch_size == 1024
    space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    policy = RecurrentCRRPolicy(space, gym.spaces.Box(-1.0, 1.0, (2,), np.float32), lambda _: 1e-4, net_arch="paper")
    for network in (policy.actor, policy.critic):
        core = network.core
        assert isinstance(core, LstmCore) and isinstance(core.pre, PaperNetwork)
        assert (core.lstm.hidden_size, core.lstm.num_layers) == (1024, 2)
    assert isinstance(policy.critic.q_networks[0][0], Torso) and policy.critic.q_networks[0][0].output_dim == 400
    assert policy.actor.core.pre.net[0].out_features == 300 and policy.critic.core.pre.net[0].out_features == 400
    hidden, critic_hidden, _ = policy.unroll(th.zeros(2, 4, 3), policy.initial_state(4))
    assert hidden.shape == critic_hidden.shape == (2, 4, 1024)


def test_bad_recurrent_settings_raise_clear_errors():
    with pytest.raises(ValueError, match="sequence_length.*only recurrent policies"):
        CRR("MlpPolicy", BoxEnv(), dataset=make_dataset(), sequence_length=10)
    with pytest.raises(ValueError, match="compile_step is not supported"):
        tiny(compile_step=True)
    with pytest.raises(ValueError, match="burn_in"):
        tiny(burn_in=-1)
    with pytest.raises(ValueError, match="batch_first"):
        tiny(policy_kwargs=dict(lstm_kwargs=dict(batch_first=True)))
    with pytest.raises(TypeError, match="acts with a state"):
        tiny().policy.act(th.zeros(1, 3), "deterministic")


def test_same_seed_gives_identical_recurrent_parameters():
    first, second = tiny(burn_in=2).learn(8), tiny(burn_in=2).learn(8)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values()):
        assert th.equal(a, b)
    assert not th.equal(copy.deepcopy(first.policy.actor.core.lstm.weight_ih_l0), tiny().policy.actor.core.lstm.weight_ih_l0)
