"""Recurrent ABM (RABM): ABM's losses at every step of recurrent CRR's windows, with the SB3 recurrent API."""

import numpy as np
import pytest
import torch as th
from conftest import BoxEnv, assert_callbacks_run, assert_round_trip, make_dataset, share_memoryless_networks
from stable_baselines3.common.logger import configure
from test_policies import DictEnv, ImageEnv

from sb3_crr import ABM, OfflineDataset
from sb3_crr.policies.abm import RecurrentABMPolicy

LSTM = dict(net_arch=[16], lstm_hidden_size=8, n_atoms=11, v_min=0.0, v_max=100.0)
NETWORKS = ("actor", "critic", "actor_target", "critic_target", "prior")


def tiny(env=None, dataset=None, **kwargs):
    policy_kwargs = {**LSTM, **kwargs.pop("policy_kwargs", {})}
    kwargs.setdefault("sequence_length", 5)
    return ABM(
        kwargs.pop("policy", "MlpLstmPolicy"),
        env if env is not None else BoxEnv(),
        dataset=dataset if dataset is not None else make_dataset(),
        batch_size=kwargs.pop("batch_size", 8),
        n_action_samples=kwargs.pop("n_action_samples", 6),
        seed=0,
        policy_kwargs=policy_kwargs,
        **kwargs,
    )


def losses_on(model, windows, seed=1):
    """The (critic, prior, policy, dual losses, stats) of ``model``'s step on ``windows``, its draws seeded."""
    th.manual_seed(seed)
    return model._sequence_losses(windows)


def windows_of(model, n=16, seed=0):
    model.replay_buffer.generator.manual_seed(seed)
    return model.replay_buffer.sample_sequences(n, model.sequence_length, model.burn_in, time_major=True)


# ---------------------------------------------------------------------- training on sequences
@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(burn_in=3, sequence_period=2),
        dict(max_grad_norm=1.0, tau=0.5, reward_scale=0.1, normalize_observations=True),
        dict(policy_kwargs=dict(n_atoms=1, n_critics=2)),
        dict(policy_kwargs=dict(shared_lstm=True, n_lstm_layers=2)),
    ],
)
def test_rabm_trains_on_sequences_with_finite_losses(kwargs):
    model = tiny(**kwargs)
    assert isinstance(model.policy, RecurrentABMPolicy) and model.recurrent
    model.set_logger(configure(None, []))
    stats = th.stack([model._train_step(model.batch_size) for _ in range(6)])
    assert th.isfinite(stats).all()
    for param in model.policy.parameters():
        assert th.isfinite(param).all()
    critic_loss, prior_loss, policy_loss, dual_loss, _ = losses_on(model, windows_of(model))
    for loss in (critic_loss, prior_loss, policy_loss, dual_loss):
        assert loss.ndim == 0 and th.isfinite(loss)
    action, state = model.predict(np.zeros((2, 3), np.float32), deterministic=False)
    assert action.shape == (2, 1) and np.isfinite(action).all() and len(state) == (2 if model.policy.shared_lstm else 4)


def test_the_prior_has_its_own_lstm_and_each_network_gets_only_its_own_losss_gradient():
    model = tiny(burn_in=2)
    prior, actor = model.policy.prior, model.policy.actor
    assert prior.core is not None and prior.core is not actor.core
    windows = windows_of(model)
    networks = (model.critic, model.prior, model.actor, model.duals)

    def gradients(index):
        model.policy.zero_grad(set_to_none=False)
        parts = losses_on(model, windows)[:4]
        (sum(parts) if index is None else parts[index]).backward()
        return [[th.zeros_like(p) if p.grad is None else p.grad.clone() for p in net.parameters()] for net in networks]

    summed = gradients(None)
    for index in range(4):
        for a, b in zip(summed[index], gradients(index)[index]):
            th.testing.assert_close(a, b)
    assert all(any(g.abs().sum() > 0 for g in grads) for grads in summed)
    gradients(1)
    assert all(p.grad.abs().sum() > 0 for p in prior.core.parameters())  # the prior's loss trains its own LSTM


# ---------------------------------------------------------------------- L = 1 equals the feed-forward step
@pytest.mark.parametrize("policy_kwargs", [dict(n_atoms=21, v_min=0.0, v_max=100.0), dict(n_atoms=1, n_critics=2)])
def test_rabm_losses_at_length_one_equal_the_feed_forward_abms(policy_kwargs):
    dataset = make_dataset(n_episodes=4, length=20)
    common = dict(dataset=dataset, n_action_samples=6, seed=0)
    recurrent = ABM("MlpLstmPolicy", BoxEnv(), sequence_length=1, policy_kwargs={**LSTM, **policy_kwargs}, **common)
    feedforward = ABM("MlpPolicy", BoxEnv(), policy_kwargs=dict(net_arch=[16], **policy_kwargs), **common)
    ff, rec = feedforward.policy, recurrent.policy
    share_memoryless_networks(ff, rec, NETWORKS)
    with th.no_grad():  # targets apart from the online networks (their LSTMs kept memoryless): a misread target shows
        for network in (rec.actor_target, rec.critic_target):
            for name, parameter in network.named_parameters():
                if not name.startswith("core."):
                    parameter.add_(0.1 * th.randn_like(parameter))
    assert th.equal(ff.duals.raw, rec.duals.raw)
    recurrent.replay_buffer.generator.manual_seed(0)  # windows and transitions start at the same drawn steps
    starts = recurrent.replay_buffer.sample_indices(40)
    windows = windows_of(recurrent, 40)
    rec_losses = losses_on(recurrent, windows)
    th.manual_seed(1)  # the same policy draws: one a' per step, then N of π, then N of the prior
    ff_losses = feedforward._losses(feedforward.replay_buffer.get(starts))
    assert len(rec_losses) == len(ff_losses) == 5
    for rec_value, ff_value in zip(rec_losses, ff_losses):
        th.testing.assert_close(rec_value, ff_value, rtol=1e-5, atol=1e-6)
    shared = [*rec.actor.parameters(), *rec.critic.parameters(), *rec.prior.parameters()]  # the ff networks' too

    def gradients(loss, duals):
        rec.zero_grad()
        ff.duals.zero_grad()
        loss.backward()
        return [p.grad.clone() for p in shared if p.grad is not None] + [duals.raw.grad.clone()]

    rec_gradients, ff_gradients = gradients(sum(rec_losses[:4]), rec.duals), gradients(sum(ff_losses[:4]), ff.duals)
    assert len(rec_gradients) == len(ff_gradients) > 1
    for rec_grad, ff_grad in zip(rec_gradients, ff_gradients):
        th.testing.assert_close(rec_grad, ff_grad, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------- masking and burn-in
def test_padded_steps_give_no_loss():
    model = tiny(dataset=make_dataset(n_episodes=4, length=6), sequence_length=5, burn_in=3)
    windows = windows_of(model, 32)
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
    windows = windows_of(model)
    observations = windows.observations.clone().requires_grad_(True)
    sum(losses_on(model, windows._replace(observations=observations))[:4]).backward()
    assert observations.grad[:3].abs().max() == 0, "gradient flowed into the burn-in prefix"
    assert observations.grad[3:].abs().max() > 0
    # the prefix's actions and rewards are not trained on; its observations do set the state
    other_prefix = windows._replace(actions=windows.actions.clone(), rewards=windows.rewards.clone())
    other_prefix.actions[:3], other_prefix.rewards[:3] = 0.5, 9.0
    th.testing.assert_close(losses_on(model, windows)[:4], losses_on(model, other_prefix)[:4])
    shifted = windows._replace(observations=windows.observations.clone())
    shifted.observations[:3] += 1.0
    clean, moved = losses_on(model, windows), losses_on(model, shifted)
    for index in range(3):  # the critic's, the prior's and the policy's states all read the prefix
        assert clean[index].item() != moved[index].item(), index


# ---------------------------------------------------------------------- acting with a state
def test_predict_carries_the_state_and_resets_it_at_episode_starts():
    model = tiny().learn(5)
    observations = np.random.default_rng(0).standard_normal((6, 2, 3)).astype(np.float32)
    fresh, fresh_state = model.predict(observations[0], deterministic=True)
    assert [s.shape for s in fresh_state] == [(1, 2, 8)] * 4  # (h_pi, c_pi, h_qf, c_qf): the prior only trains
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


def _rollout(model, observations):
    """The actions of ``model`` along ``(T, n_envs, ...)`` observations, one episode per env."""
    th.manual_seed(0)
    state, actions = None, []
    for t, obs in enumerate(observations):
        action, state = model.predict(obs, state=state, episode_start=np.full(len(obs), t == 0), deterministic=False)
        actions.append(action)
    return np.stack(actions)


def test_save_load_keeps_the_recurrent_options_and_the_actions_for_an_observation_sequence(tmp_path):
    observations = np.random.default_rng(1).standard_normal((8, 3, 3)).astype(np.float32)
    model = tiny(burn_in=2, sequence_period=3, normalize_observations=True, policy_kwargs=dict(dual_learning_rate=3e-3))
    model.learn(10)
    model.save(tmp_path / "rabm")
    loaded = ABM.load(tmp_path / "rabm", env=None)
    assert isinstance(loaded.policy, RecurrentABMPolicy) and loaded.replay_buffer is None
    assert (loaded.sequence_length, loaded.burn_in, loaded.sequence_period, loaded.batch_size) == (5, 2, 3, 8)
    assert loaded.policy.lstm_hidden_size == 8 and loaded.policy.dual_learning_rate == 3e-3
    np.testing.assert_array_equal(_rollout(loaded, observations), _rollout(model, observations))
    for name in NETWORKS:
        for a, b in zip(getattr(model.policy, name).parameters(), getattr(loaded.policy, name).parameters()):
            assert th.equal(a, b), name
    assert_round_trip(model, tmp_path)  # optimiser states, policy.save/load alone, learning resumes


def test_callbacks_run_inside_learn(tmp_path):
    assert_callbacks_run(tiny(), tmp_path)


def test_image_and_dict_observations_train_and_act_recurrent():
    rng = np.random.default_rng(0)
    base = make_dataset(n_episodes=2, length=10, action_dim=2)
    observations = {"observation": base.observations, "desired_goal": base.observations[:, :2].copy()}
    dicts = OfflineDataset(observations, base.actions, base.rewards, base.terminations, base.truncations)
    model = tiny(DictEnv(), dicts, policy="MultiInputLstmPolicy", sequence_length=3, burn_in=1).learn(3)
    action, state = model.predict(DictEnv.observation_space.sample())
    assert action.shape == (2,) and len(state) == 4
    images = rng.integers(0, 256, (2 * 11, 36, 36, 3), dtype=np.uint8)  # channel-last: transposed once
    pictures = OfflineDataset(images, base.actions[:, :1], base.rewards, base.terminations, base.truncations)
    model = tiny(ImageEnv(), pictures, policy="CnnLstmPolicy", sequence_length=3, batch_size=2).learn(2)
    assert model.replay_buffer.observations.dtype == th.uint8
    assert model.predict(ImageEnv.observation_space.sample())[0].shape == (1,)


# ---------------------------------------------------------------------- defaults and bad input
def test_defaults_follow_the_paper_for_recurrent_and_feed_forward_abm():
    model = tiny(sequence_length=None, batch_size=None)
    assert (model.batch_size, model.sequence_length, model.burn_in, model.sequence_period) == (128, 40, 0, 1)
    feedforward = ABM("MlpPolicy", BoxEnv(), dataset=make_dataset())
    assert (feedforward.batch_size, feedforward.sequence_length, feedforward.recurrent) == (1024, None, False)


def test_bad_recurrent_settings_raise_clear_errors():
    for option in (dict(sequence_length=10), dict(burn_in=2), dict(sequence_period=3)):
        with pytest.raises(ValueError, match=f"{next(iter(option))}: only recurrent policies train on sequences"):
            ABM("MlpPolicy", BoxEnv(), dataset=make_dataset(), **option)
    with pytest.raises(ValueError, match="burn_in"):
        tiny(burn_in=-1)
    with pytest.raises(ValueError, match="sequence_length"):
        tiny(sequence_length=0)
    with pytest.raises(ValueError, match="n_components"):
        tiny(policy_kwargs=dict(n_components=3))
    with pytest.raises(ValueError, match="batch_first"):
        tiny(policy_kwargs=dict(lstm_kwargs=dict(batch_first=True)))
    with pytest.raises(TypeError, match="acts with a state"):
        tiny().policy.act(th.zeros(1, 3), "deterministic")


def test_same_seed_gives_identical_recurrent_parameters():
    first, second = tiny(burn_in=2).learn(6), tiny(burn_in=2).learn(6)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values()):
        assert th.equal(a, b)
