"""
The forward passes of a train step: what its losses are computed from, for a minibatch of transitions
(feed-forward policies) or of sequence windows (recurrent policies, unrolled), in one form, so that one loss
composition per algorithm (``CRR._compose_losses``, ``ABM._compose_losses``) serves both; and the settings of
training on sequence windows, which CRR and ABM share.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch as th
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, PyTorchObs, ReplayBufferSamples

from sb3_crr import losses
from sb3_crr.buffers import SequenceSamples
from sb3_crr.distributions import GaussianMixture, MixtureDraws
from sb3_crr.policies import CRRPolicy, RecurrentCRRPolicy, RecurrentMixtureActor
from sb3_crr.policies.recurrent import map_obs
from sb3_crr.settings import check_count

#: the default minibatch (paper A.4.2): 1024 transitions, or 128 sequences for a recurrent policy
TRANSITION_BATCH_SIZE, SEQUENCE_BATCH_SIZE = 1024, 128


class StepInputs(NamedTuple):
    """
    What one step's losses are computed from, for a batch of shape ``S``: ``(B,)`` transitions, or ``(T, B)``
    steps of ``B`` sequences (time-major).

    ``features``: ``(*S, F)`` the critic's features of s_t (with gradient); ``dist``: π(·|s_t) over the ``prod(S)``
    steps in order; ``next_features`` and ``next_dist``: the target critic's features and the target policy at
    s_{t+1} (no gradient); ``actions``: ``(*S, A)``; ``rewards``: ``S`` (scaled); ``bootstrap``: ``S``
    γ(1 − terminal); ``mask``: ``S`` (1 on real steps, 0 on padding), or None when every step is real.
    """

    features: th.Tensor
    dist: GaussianMixture
    next_features: th.Tensor
    next_dist: GaussianMixture
    actions: th.Tensor
    rewards: th.Tensor
    bootstrap: th.Tensor
    mask: th.Tensor | None


def transition_inputs(
    policy: CRRPolicy, data: ReplayBufferSamples | DictReplayBufferSamples, reward_scale: float
) -> StepInputs:
    """:param data: 1-step transitions from ``OfflineReplayBuffer.get``, ``S = (B,)``."""
    with th.no_grad():
        next_features = policy.critic_target.features(data.next_observations)
        next_dist = policy.actor_target(data.next_observations)
    return StepInputs(
        features=policy.critic.features(data.observations),
        dist=policy.actor(data.observations),
        next_features=next_features,
        next_dist=next_dist,
        actions=data.actions,
        rewards=data.rewards.squeeze(1) * reward_scale,
        bootstrap=data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1)),  # γ(1 - terminal): truncation bootstraps
        mask=None,
    )


class SequenceInputs(NamedTuple):
    """
    ``inputs`` for the ``L`` trained steps of each window (``S = (L, B)``), with what the K-step estimate needs:
    the online hidden states ``(L', B, H)`` of the actor and the critic (``L' = L + 1`` when the observation after
    the last step was unrolled too) and the terminations ``(L, B)``; and the target actor's hidden states
    ``(L + 1, B, H)`` (no gradient), at s_t and at the observation after the last step (ABM's trust region).
    """

    inputs: StepInputs
    actor_hidden: th.Tensor
    critic_hidden: th.Tensor
    terminations: th.Tensor
    target_actor_hidden: th.Tensor


def _time_slice(observations: PyTorchObs, start: int, stop: int | None = None) -> PyTorchObs:
    return map_obs(lambda x: x[start:stop], observations)


def sequence_inputs(
    policy: RecurrentCRRPolicy,
    samples: SequenceSamples,
    burn_in: int,
    gamma: float,
    reward_scale: float,
    unroll_last: bool = False,
) -> SequenceInputs:
    """
    Unroll the online and the target networks over time-major windows (``OfflineReplayBuffer.sample_sequences``
    with ``time_major=True``): each from the zero state, advanced without gradient over the ``burn_in`` prefix
    (R2D2), then over the ``L`` trained steps; the targets also over the observation after the last one, so that
    step t's target reads the targets' state after s_{t+1} (the same unroll, one step further).

    :param samples: windows of ``burn_in + L`` steps
    :param burn_in: steps of the prefix (they give no loss and no gradient)
    :param gamma: discount
    :param reward_scale: multiplies the rewards
    :param unroll_last: unroll the online networks over the observation after the last step too (K-step estimate)
    """
    observations, mask = samples.observations, samples.mask[burn_in:]
    length = mask.shape[0]
    prefix, window = _time_slice(observations, 0, burn_in), _time_slice(observations, burn_in)
    valid = samples.mask[:burn_in]
    online = window if unroll_last else _time_slice(window, 0, length)
    actor_hidden, critic_hidden, _ = policy.unroll(online, policy.burn_in(prefix, valid))
    with th.no_grad():
        target_actor_hidden, target_critic_hidden, _ = policy.unroll(window, policy.burn_in(prefix, valid, True), True)
        next_dist = policy.actor_target.distribution(target_actor_hidden[1:].flatten(0, 1))
    terminations = samples.terminations[burn_in:]
    inputs = StepInputs(
        features=critic_hidden[:length],
        dist=policy.actor.distribution(actor_hidden[:length].flatten(0, 1)),
        next_features=target_critic_hidden[1:],
        next_dist=next_dist,
        actions=samples.actions[burn_in:],
        rewards=samples.rewards[burn_in:] * reward_scale,
        bootstrap=gamma * (1.0 - terminations),
        mask=mask,
    )
    return SequenceInputs(inputs, actor_hidden, critic_hidden, terminations, target_actor_hidden)


def unroll_actor(actor: RecurrentMixtureActor, samples: SequenceSamples, burn_in: int) -> th.Tensor:
    """
    A further recurrent network (ABM's prior) unrolled over the windows as :func:`sequence_inputs` unrolls the
    actor: from the zero state, advanced without gradient over the ``burn_in`` prefix, then over the ``L`` trained
    steps with gradient.

    :return: ``(L, B, lstm_hidden_size)`` its LSTM's outputs at the trained steps
    """
    assert actor.core is not None
    observations, mask = samples.observations, samples.mask
    state = actor.core.initial_state(mask.shape[1], mask.device)
    if burn_in > 0:
        state = actor.burn_in(_time_slice(observations, 0, burn_in), mask[:burn_in], state)
    hidden, _ = actor.unroll(_time_slice(observations, burn_in, mask.shape[0]), state)
    return hidden


def per_step(actions: th.Tensor, shape: tuple[int, ...] | th.Size) -> th.Tensor:
    """``(..., N, A)`` actions of the ``N = prod(S)`` steps in order, viewed as ``(..., *S, A)``."""
    return actions if len(shape) == 1 else actions.view(*actions.shape[:-2], *shape, actions.shape[-1])


@th.no_grad()
def td_target(policy: CRRPolicy, step: StepInputs, draws: MixtureDraws | None = None, n_samples: int = 1) -> th.Tensor:
    """
    Policy evaluation target (CRR section 3): r + γ Z_target(s', a'), a' ~ π_target(·|s'); one sample (ref code), or
    the mean over ``n_samples`` of them (the mixture of their distributions for a categorical critic, the mean of
    their values for a scalar one); projected onto the support ``(*S, n_atoms)`` for a categorical critic, ``S``
    for a scalar one.

    :param draws: the draws of a' at each of the prod(S) steps, ``n_samples`` per step (torch's global RNG if None)
    :param n_samples: policy samples at s' per step
    """
    critic, shape = policy.critic, step.rewards.shape
    samples = step.next_dist.sample(n_samples, draws=draws)  # (n, prod(S), A)
    # one sample: (n_critics, *S, n_atoms) outputs; several: (n_critics, n, *S, n_atoms), averaged over n below
    actions = samples[0] if n_samples == 1 else samples
    target_logits = policy.critic_target.head(step.next_features, policy.clip_actions(per_step(actions, shape)))
    if not critic.distributional:
        next_q = policy.critic_target.values(target_logits)
        return losses.scalar_td_target(next_q if n_samples == 1 else next_q.mean(dim=1), step.rewards, step.bootstrap)
    next_probs = th.softmax(target_logits, dim=-1)
    next_probs = next_probs if n_samples == 1 else next_probs.mean(dim=1)
    return losses.categorical_td_target(next_probs, step.rewards, step.bootstrap, critic.support)


def is_recurrent(policy: Any, aliases: dict[str, Any]) -> bool:
    """:return: whether ``policy`` (a class, or its alias in ``aliases``) is recurrent (it trains on windows)."""
    policy = aliases.get(policy, policy) if isinstance(policy, str) else policy
    return isinstance(policy, type) and issubclass(policy, RecurrentCRRPolicy)


def sequence_settings(
    recurrent: bool, sequence_length: int | None, burn_in: int | None, period: int | None, compile_step: bool = False
) -> tuple[int | None, int | None, int | None]:
    """:return: ``(sequence_length, burn_in, sequence_period)`` with their defaults, checked against the policy."""
    given = {"sequence_length": sequence_length, "burn_in": burn_in, "sequence_period": period}
    if not recurrent:
        if any(value is not None for value in given.values()):
            names = ", ".join(name for name, value in given.items() if value is not None)
            raise ValueError(
                f"{names}: only recurrent policies train on sequences; use MlpLstmPolicy, CnnLstmPolicy or "
                "MultiInputLstmPolicy, or drop them (a feed-forward policy trains on transitions)"
            )
        return None, None, None
    if compile_step:
        raise ValueError("compile_step is not supported with recurrent policies yet; drop it (compile_step=False)")
    sequence_length = 40 if sequence_length is None else sequence_length
    burn_in = 0 if burn_in is None else burn_in
    period = 1 if period is None else period
    return (
        check_count("sequence_length", sequence_length, hint=" (steps of a training window)"),
        check_count("burn_in", burn_in, minimum=0, hint=" (steps that only warm the LSTM up)"),
        check_count("sequence_period", period, hint=" (steps between two windows' starts)"),
    )
