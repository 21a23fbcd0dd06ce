import numpy as np
import pytest
import torch as th
from conftest import make_dataset
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_crr import OfflineDataset, OfflineReplayBuffer


def _dataset_with_ids(lengths, terminated):
    """Observation = (episode, step) so that pairs can be checked exactly."""
    obs, actions, rewards, terms, truncs = [], [], [], [], []
    for e, (length, term) in enumerate(zip(lengths, terminated)):
        obs += [[e, t] for t in range(length + 1)]
        actions += [[0.0]] * length
        rewards += [float(t) for t in range(length)]
        terms += [False] * (length - 1) + [term]
        truncs += [False] * (length - 1) + [not term]
    return OfflineDataset(
        np.array(obs, np.float32),
        np.array(actions, np.float32),
        np.array(rewards, np.float32),
        np.array(terms),
        np.array(truncs),
    )


def test_buffer_never_pairs_across_episodes_and_keeps_final_observations():
    buffer = OfflineReplayBuffer(_dataset_with_ids([3, 1, 4], [True, False, True]))
    samples = buffer.get(th.arange(len(buffer)))
    obs, next_obs = samples.observations, samples.next_observations
    assert th.equal(obs[:, 0], next_obs[:, 0]), "a transition pairs two episodes"
    assert th.equal(next_obs[:, 1], obs[:, 1] + 1)


def test_terminal_does_not_bootstrap_and_truncation_does():
    buffer = OfflineReplayBuffer(_dataset_with_ids([3, 2], [True, False]), gamma=0.9)
    samples = buffer.get(th.arange(len(buffer)))
    dones = samples.dones.squeeze(1)
    assert th.equal(dones, th.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))  # the truncated end (index 4) bootstraps
    assert th.allclose(samples.discounts.squeeze(1), th.full((5,), 0.9))
    assert samples.rewards.shape == (5, 1) and samples.observations.shape == (5, 2)


def test_n_step_returns_stop_at_episode_end():
    buffer = OfflineReplayBuffer(_dataset_with_ids([4, 3], [True, False]), gamma=0.5, n_step=3)
    samples = buffer.get(th.arange(len(buffer)))
    # episode 0 rewards 0,1,2,3; episode 1 rewards 0,1,2
    expected_rewards = [0 + 0.5 * 1 + 0.25 * 2, 1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3, 0 + 0.5 + 0.25 * 2, 1 + 0.5 * 2, 2]
    assert th.allclose(samples.rewards.squeeze(1), th.tensor(expected_rewards))
    assert th.allclose(samples.discounts.squeeze(1), th.tensor([0.125, 0.125, 0.25, 0.5, 0.125, 0.25, 0.5]))
    assert th.equal(samples.dones.squeeze(1), th.tensor([0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]))
    assert th.equal(samples.next_observations[:, 1], th.tensor([3.0, 4.0, 4.0, 4.0, 3.0, 3.0, 3.0]))
    assert th.equal(samples.next_observations[:, 0], samples.observations[:, 0])


def test_sequences_are_masked_at_episode_ends():
    buffer = OfflineReplayBuffer(_dataset_with_ids([2, 5], [True, False]))
    th.manual_seed(0)
    windows = buffer.sample_sequences(64, sequence_length=3)
    assert windows.observations.shape == (64, 4, 2) and windows.actions.shape == (64, 3, 1)
    episode = windows.observations[:, :, 0]
    assert th.equal(episode, episode[:, :1].expand_as(episode)), "a window crosses an episode boundary"
    for row in range(64):
        valid = int(windows.mask[row].sum())
        steps = windows.observations[row, : valid + 1, 1]
        assert th.equal(steps, steps[0] + th.arange(valid + 1)), "valid steps must be consecutive"
        assert th.equal(windows.rewards[row, :valid], steps[:valid])


def test_buffer_stores_each_observation_once():
    dataset = make_dataset(n_episodes=10, length=100, obs_dim=17, action_dim=6)
    buffer = OfflineReplayBuffer(dataset)
    per_transition = buffer.nbytes() / len(buffer)
    sb3_per_transition = (2 * 17 + 6 + 1 + 1 + 1) * 4  # SB3 ReplayBuffer: obs, next_obs, action, reward, done, timeout
    assert per_transition < 0.6 * sb3_per_transition


def test_buffer_loads_npz(tmp_path):
    dataset = make_dataset()
    dataset.save(tmp_path / "data.npz")
    buffer = OfflineReplayBuffer(tmp_path / "data.npz")
    assert len(buffer) == dataset.n_transitions
    assert np.array_equal(buffer.observations.numpy(), dataset.observations)


def test_dict_observations():
    dataset = make_dataset()
    dict_dataset = OfflineDataset(
        {"a": dataset.observations, "b": dataset.observations[:, :1] * 2},
        dataset.actions,
        dataset.rewards,
        dataset.terminations,
        dataset.truncations,
    )
    samples = OfflineReplayBuffer(dict_dataset).sample(8)
    assert set(samples.observations) == {"a", "b"}
    assert th.allclose(samples.next_observations["b"], samples.next_observations["a"][:, :1] * 2)


def test_invalid_n_step():
    with pytest.raises(ValueError, match="n_step"):
        OfflineReplayBuffer(make_dataset(), n_step=0)


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 6), min_size=1, max_size=6),
    terminal=st.lists(st.booleans(), min_size=6, max_size=6),
    n_step=st.integers(1, 4),
)
def test_random_episode_layouts_sample_within_episodes_with_right_bootstrap(lengths, terminal, n_step):
    terminated = terminal[: len(lengths)]
    buffer = OfflineReplayBuffer(_dataset_with_ids(lengths, terminated), gamma=0.9, n_step=n_step)
    samples = buffer.get(th.arange(len(buffer)))
    obs, next_obs = samples.observations, samples.next_observations
    assert th.equal(obs[:, 0], next_obs[:, 0]), "a transition crosses an episode boundary"
    episode, step = obs[:, 0].long(), obs[:, 1].long()
    length = th.tensor(lengths)[episode]
    k = th.clamp(length - step, max=n_step)
    assert th.equal(next_obs[:, 1].long(), step + k)
    ends_in_terminal = (step + k == length) & th.tensor(terminated)[episode]
    assert th.equal(samples.dones.squeeze(1).bool(), ends_in_terminal)
    assert th.allclose(samples.discounts.squeeze(1), 0.9 ** k.float())
