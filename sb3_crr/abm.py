"""ABM: the advantage-weighted behaviour model and MPO within it (Siegel et al., ICLR 2020, "Keep doing what worked")."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule

from sb3_crr import losses
from sb3_crr.buffers import SequenceSamples
from sb3_crr.distributions import GaussianMixture
from sb3_crr.offline import OfflineAlgorithm
from sb3_crr.policies import (
    CnnLstmPolicy,
    CnnPolicy,
    DistributionalCritic,
    MixtureActor,
    MultiInputLstmPolicy,
    MultiInputPolicy,
)
from sb3_crr.policies.abm import ABMPolicy, MPODuals, RecurrentABMPolicy
from sb3_crr.settings import check_count, check_positive
from sb3_crr.steps import (
    SEQUENCE_BATCH_SIZE,
    TRANSITION_BATCH_SIZE,
    StepInputs,
    is_recurrent,
    per_step,
    sequence_inputs,
    sequence_settings,
    td_target,
    transition_inputs,
    unroll_actor,
)

_STATS = (
    "critic_loss",
    "prior_loss",
    "policy_loss",
    "q_mean",
    "prior_weight_nonzero",
    "temperature",
    "kl_mean",
    "kl_std",
    "alpha_mean",
    "alpha_std",
)


class ABMCnnPolicy(ABMPolicy, CnnPolicy):
    """ABMPolicy with a NatureCNN features extractor, for image observations."""


class ABMMultiInputPolicy(ABMPolicy, MultiInputPolicy):
    """ABMPolicy with a CombinedExtractor, for Dict observations."""


class RecurrentABMCnnPolicy(RecurrentABMPolicy, CnnLstmPolicy):
    """RecurrentABMPolicy with a NatureCNN features extractor, for image observations."""


class RecurrentABMMultiInputPolicy(RecurrentABMPolicy, MultiInputLstmPolicy):
    """RecurrentABMPolicy with a CombinedExtractor, for Dict observations."""


class ABM(OfflineAlgorithm):
    """
    ABM with MPO (Siegel et al. 2020, section 3): three learners on each minibatch.

    - Policy evaluation: CRR's critic, r + γ Z_target(s', a'), a' ~ π_target(·|s').
    - The prior π_prior, the advantage-weighted behaviour model: regression on the dataset actions whose advantage
      Q(s, a) − mean_j Q(s, a_j), a_j ~ π(·|s), is positive (the binary filter, as in CRR's table 1).
    - Policy improvement within the prior, MPO's two steps: the E-step reweights N samples of π_prior by
      softmax(Q/η), with η the dual of the bound E_s KL(q || π_prior) < ε; the M-step fits the Gaussian π to them
      by weighted maximum likelihood, with the KL from the target policy bounded for the mean (ε_μ) and for the
      covariance (ε_Σ) separately, each by a Lagrange multiplier.

    The E-step's Q is the online critic's before this step's update, as for CRR's weights. Defaults are the CRR
    paper's for this baseline (appendix A.4 and table 4 of Siegel et al.: CRR's optimiser and networks, a Gaussian
    head, the prior at Adam 1e-4, 20 action samples, ε = 0.1, ε_μ = 5e-3, ε_Σ = 1e-5).

    With a recurrent policy (``"MlpLstmPolicy"``, ``"CnnLstmPolicy"``, ``"MultiInputLstmPolicy"``: RABM, the CRR
    paper's tables 5-7) each step trains on ``batch_size`` windows exactly as recurrent CRR does (the same windows,
    burn-in, padding masks and unrolls; the prior unrolled as the actor is), and every loss above is evaluated at
    each step of the windows and averaged over the real ones; ``predict`` takes and returns the LSTM states.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"``, their recurrent ``...LstmPolicy``
        forms, or an ``ABMPolicy`` subclass
    :param env: the env (or its id), for the spaces and for evaluation; ``None`` takes them from the dataset
    :param dataset: an ``OfflineDataset``, a path, or anything ``sb3_crr.datasets.load_dataset`` reads
    :param learning_rate: Adam's learning rate of actor, critic and prior (paper: 1e-4), or a schedule; the duals
        have their own (``policy_kwargs`` ``dual_learning_rate``)
    :param batch_size: minibatch size: transitions, or sequences for a recurrent policy (CRR's, A.4.2: 1024
        transitions, 128 sequences; the default)
    :param gamma: discount (0.99)
    :param n_action_samples: N, the samples of π for the prior's advantage and of π_prior for the E-step (20)
    :param epsilon: ε, the E-step's KL bound (0.1)
    :param epsilon_mean: ε_μ, the M-step's bound on the KL of the mean (5e-3)
    :param epsilon_std: ε_Σ, its bound on the KL of the covariance (1e-5)
    :param sequence_length: recurrent policies only: trained steps per window (default 40, as CRR's)
    :param burn_in: recurrent policies only: steps before each window that advance the LSTM states from zero
        without loss or gradient (R2D2, Kapturowski et al. 2019; default 0)
    :param sequence_period: recurrent policies only: windows start at an episode's steps 0, p, 2p, ... (default 1)
    :param target_update_interval: gradient steps between target copies (100): the M-step's trust region moves with it
    :param tau: 1.0 copies the online networks into the targets; ``tau < 1`` mixes them in softly
    :param max_grad_norm: clip each network's gradient norm, or None
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param reward_scale: multiply rewards by this before the critic sees them
    :param on_nonfinite: ``"raise"`` (stop with a ``DivergenceError``) or ``"skip"`` a minibatch whose loss or
        gradient is not finite (see ``OfflineAlgorithm``)
    :param precision: the networks' precision in the train step, ``"fp32"``, ``"bf16"``, ``"bf16-matmul"`` (CPU) or
        ``"fp16"`` (CUDA): see ``OfflineAlgorithm``
    :param replay_buffer_kwargs: options of the offline replay buffer, e.g. ``dict(relabel=env.unwrapped.compute_reward)``
        for goal relabelling (see ``OfflineAlgorithm``)
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``n_atoms``, ``dual_learning_rate``, ...)
    :param tensorboard_log: log folder for TensorBoard
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the random generators
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": ABMPolicy,
        "CnnPolicy": ABMCnnPolicy,
        "MultiInputPolicy": ABMMultiInputPolicy,
        "MlpLstmPolicy": RecurrentABMPolicy,
        "CnnLstmPolicy": RecurrentABMCnnPolicy,
        "MultiInputLstmPolicy": RecurrentABMMultiInputPolicy,
    }
    policy: ABMPolicy
    stat_names = _STATS
    optimizer_owners = ("critic", "prior", "actor", "duals")
    unscheduled_owners = ("duals",)
    target_pairs = (("critic", "critic_target"), ("actor", "actor_target"))

    def __init__(
        self,
        policy: str | type[ABMPolicy],
        env: GymEnv | str | None,
        dataset: Any = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int | None = None,
        gamma: float = 0.99,
        n_action_samples: int = 20,
        epsilon: float = 0.1,
        epsilon_mean: float = 5e-3,
        epsilon_std: float = 1e-5,
        sequence_length: int | None = None,
        burn_in: int | None = None,
        sequence_period: int | None = None,
        target_update_interval: int = 100,
        tau: float = 1.0,
        max_grad_norm: float | None = None,
        normalize_observations: bool = False,
        reward_scale: float = 1.0,
        on_nonfinite: str = "raise",
        precision: str = "fp32",
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        recurrent = is_recurrent(policy, self.policy_aliases)
        sequence = sequence_settings(recurrent, sequence_length, burn_in, sequence_period)
        if batch_size is None:
            batch_size = SEQUENCE_BATCH_SIZE if recurrent else TRANSITION_BATCH_SIZE  # A.4.2
        super().__init__(
            policy,
            env,
            dataset=dataset,
            learning_rate=learning_rate,
            batch_size=batch_size,
            gamma=gamma,
            target_update_interval=target_update_interval,
            tau=tau,
            max_grad_norm=max_grad_norm,
            normalize_observations=normalize_observations,
            reward_scale=reward_scale,
            on_nonfinite=on_nonfinite,
            precision=precision,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )
        self.n_action_samples = n_action_samples
        self.epsilon = epsilon
        self.epsilon_mean = epsilon_mean
        self.epsilon_std = epsilon_std
        self.sequence_length, self.burn_in, self.sequence_period = sequence
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        super()._check_settings()
        self.n_action_samples = check_count("n_action_samples", self.n_action_samples)
        for name in ("epsilon", "epsilon_mean", "epsilon_std"):
            check_positive(name, getattr(self, name), hint=" (a KL bound)")

    @property
    def actor(self) -> MixtureActor:
        return self.policy.actor

    @property
    def critic(self) -> DistributionalCritic:
        return self.policy.critic

    @property
    def prior(self) -> MixtureActor:
        return self.policy.prior

    @property
    def duals(self) -> MPODuals:
        return self.policy.duals

    @property
    def recurrent(self) -> bool:
        """Whether the policy is recurrent (RABM: it trains on sequence windows)."""
        return isinstance(self.policy, RecurrentABMPolicy)

    def _train_step(self, batch_size: int) -> th.Tensor:
        assert self.replay_buffer is not None
        if self.recurrent:
            assert self.sequence_length is not None
            windows = self.replay_buffer.sample_sequences(
                batch_size, self.sequence_length, self.burn_in, self.sequence_period, time_major=True
            )
            *parts, stats = self._sequence_losses(windows)
        else:
            *parts, stats = self._losses(self.replay_buffer.sample(batch_size))
        self._optimize(sum(parts[1:], parts[0]))
        return stats

    def _losses(self, data: ReplayBufferSamples | DictReplayBufferSamples) -> tuple[th.Tensor, ...]:
        """:meth:`_compose_losses` on 1-step transitions from ``OfflineReplayBuffer.sample``."""
        policy = self.policy
        with th.no_grad():
            reference = policy.actor_target(data.observations)
        step = transition_inputs(policy, data, self.reward_scale)
        return self._compose_losses(step, policy.prior(data.observations), reference)

    def _sequence_losses(self, windows: SequenceSamples) -> tuple[th.Tensor, ...]:
        """:meth:`_compose_losses` at every step of time-major windows, unrolled as recurrent CRR unrolls them."""
        policy = self.policy
        assert isinstance(policy, RecurrentABMPolicy) and self.burn_in is not None
        unrolled = sequence_inputs(policy, windows, self.burn_in, self.gamma, self.reward_scale)
        length = unrolled.inputs.rewards.shape[0]
        prior = policy.prior.distribution(unroll_actor(policy.prior, windows, self.burn_in).flatten(0, 1))
        with th.no_grad():
            reference = policy.actor_target.distribution(unrolled.target_actor_hidden[:length].flatten(0, 1))
        return self._compose_losses(unrolled.inputs, prior, reference)

    def _compose_losses(self, step: StepInputs, prior: GaussianMixture, reference: GaussianMixture) -> tuple[th.Tensor, ...]:
        """
        ABM's losses on a batch of shape ``S`` (transitions, or the steps of sequences; see ``StepInputs``): the
        critic's, the prior's, the policy's and the duals' losses (on disjoint parameters), each a mean over the real
        steps, and the ``_STATS`` values.

        :param step: the step's network outputs and data
        :param prior: π_prior at the prod(S) steps in order, with gradient
        :param reference: π_target there (the M-step's trust region), without gradient
        """
        policy, critic, shape, mask = self.policy, self.policy.critic, step.rewards.shape, step.mask
        target = td_target(policy, step)
        logits = critic.head(step.features, step.actions)  # (n_critics, *S, n_atoms)
        critic_loss = losses.ensemble_critic_loss(logits, target, mask)

        def q_of(actions: th.Tensor) -> th.Tensor:  # (N, *S, A) -> (N, *S), reusing the critic step's features
            return losses.ensemble_min(critic.values(critic.head(step.features.detach(), actions)))

        def samples_of(dist: GaussianMixture) -> th.Tensor:  # (N, *S, A) within the action bounds
            return policy.clip_actions(per_step(dist.sample(self.n_action_samples), shape))

        # The advantage-weighted behaviour model: the binary filter on A = Q(s, a) − mean_j Q(s, a_j), a_j ~ π.
        with th.no_grad():
            q_data = losses.ensemble_min(critic.values(logits.detach()))  # S
            adv = losses.advantage(q_data, q_of(samples_of(step.dist)), "mean")
            prior_weights = losses.filter_weights(adv, "binary")
            prior_samples = samples_of(prior)
            q_prior = q_of(prior_samples)
        log_prob = prior.log_prob(step.actions.reshape(-1, step.actions.shape[-1])).view(shape)
        prior_loss = losses.actor_loss(log_prob, prior_weights, mask)

        policy_loss, dual_loss, mpo_stats = self._mpo_losses(step.dist, reference, prior_samples, q_prior, mask)
        kept = (prior_weights > 0).to(prior_weights.dtype)
        stats = [
            critic_loss.detach(),
            prior_loss.detach(),
            policy_loss.detach(),
            *(losses.masked_mean(x, mask) for x in (q_data, kept)),
        ]
        return critic_loss, prior_loss, policy_loss, dual_loss, th.stack(stats + mpo_stats)

    def _mpo_losses(
        self,
        dist: GaussianMixture,
        reference: GaussianMixture,
        samples: th.Tensor,
        q_samples: th.Tensor,
        mask: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor, list[th.Tensor]]:
        """
        MPO's E-step on the prior's samples and its M-step on the policy (one Gaussian: component 0), over the real
        steps of the batch shape ``S``.

        :param dist: π at the prod(S) steps in order
        :param reference: π_target there
        :param samples: ``(N, *S, A)`` the prior's samples
        :param q_samples: ``(N, *S)`` their values
        :param mask: ``S``, 0 on padded steps, or None
        :return: the policy's loss, the duals' loss and the statistics temperature, KL_μ, KL_Σ, α_μ, α_Σ
        """
        shape = q_samples.shape[1:]
        temperature, alpha_mean, alpha_std = self.policy.duals()
        weights, temperature_loss = losses.mpo_e_step(q_samples, temperature, self.epsilon, mask)
        mean, std = per_step(dist.means[:, 0], shape), per_step(dist.stds[:, 0], shape)
        reference_mean, reference_std = per_step(reference.means[:, 0], shape), per_step(reference.stds[:, 0], shape)
        nll, kl_mean, kl_std = losses.mpo_m_step(samples, weights, mean, std, reference_mean, reference_std, mask)
        penalty_mean, alpha_mean_loss = losses.lagrangian(kl_mean, alpha_mean, self.epsilon_mean)
        penalty_std, alpha_std_loss = losses.lagrangian(kl_std, alpha_std, self.epsilon_std)
        stats = [temperature, kl_mean, kl_std, alpha_mean, alpha_std]
        return (
            nll + penalty_mean + penalty_std,
            temperature_loss + alpha_mean_loss + alpha_std_loss,
            [x.detach() for x in stats],
        )
