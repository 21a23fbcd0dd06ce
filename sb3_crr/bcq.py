"""BCQ: Batch-Constrained deep Q-learning (Fujimoto, Meger and Precup, ICML 2019), continuous actions, trained offline."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule

from sb3_crr import losses
from sb3_crr.offline import OfflineAlgorithm
from sb3_crr.policies import DistributionalCritic
from sb3_crr.policies.bcq import ActionVAE, BCQCnnPolicy, BCQMultiInputPolicy, BCQPolicy, PerturbationActor
from sb3_crr.settings import check_count, check_real


class BCQ(OfflineAlgorithm):
    """
    Batch-Constrained Q-learning: a VAE models the data's actions; the policy takes the best of a few VAE samples,
    each moved by a small learnt perturbation (at most Φ of the half-range), so that it stays near the data. Twin
    critics learn by soft clipped double Q-learning over ``n_action_samples`` such actions at the next state.

    Defaults are the authors' (github.com/sfujim/BCQ, continuous_BCQ: Adam 1e-3 for VAE, actor and critics, soft
    target updates every step with τ = 0.005, λ = 0.75, Φ = 0.05, 10 samples in the target, 100 when acting, the
    VAE's KL weighted by 0.5), with the CRR paper's batch of 1024 (appendix A.4; the authors use 100). The actor's
    step uses the critic before this step's update (one backward pass for the three networks), where the authors
    update the critic first: a one-step lag, as in CRR's and D4PG's steps.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a ``BCQPolicy`` subclass
    :param env: the env (or its id), for the spaces and for evaluation; ``None`` takes them from the dataset
    :param dataset: an ``OfflineDataset``, a path, or anything ``sb3_crr.datasets.load_dataset`` reads
    :param learning_rate: Adam's learning rate of the VAE, the actor and the critics (authors: 1e-3), or a schedule
    :param batch_size: minibatch size (CRR paper: 1024)
    :param gamma: discount (0.99)
    :param lmbda: λ, the weight of the minimum in the soft clipped double Q target (authors: 0.75)
    :param n_action_samples: VAE samples, perturbed by the target actor, over which the target maximises (authors: 10)
    :param kl_weight: the weight of the VAE's KL term (authors: 0.5)
    :param target_update_interval: gradient steps between target updates (authors: 1)
    :param tau: the soft update's rate (authors: 0.005)
    :param max_grad_norm: clip each network's gradient norm, or None (authors: None)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param reward_scale: multiply rewards by this before the critics see them
    :param on_nonfinite: ``"raise"`` (stop with a ``DivergenceError``) or ``"skip"`` a minibatch whose loss or
        gradient is not finite (see ``OfflineAlgorithm``)
    :param precision: the networks' precision in the train step, ``"fp32"``, ``"bf16"``, ``"bf16-matmul"`` (CPU) or
        ``"fp16"`` (CUDA): see ``OfflineAlgorithm``
    :param replay_buffer_kwargs: options of the offline replay buffer, e.g. ``dict(relabel=env.unwrapped.compute_reward)``
        for goal relabelling (see ``OfflineAlgorithm``)
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``phi``, ``n_acting_samples``, ...)
    :param tensorboard_log: log folder for TensorBoard
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the random generators
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": BCQPolicy,
        "CnnPolicy": BCQCnnPolicy,
        "MultiInputPolicy": BCQMultiInputPolicy,
    }
    policy: BCQPolicy
    stat_names = ("vae_loss", "critic_loss", "actor_q", "q_mean")
    optimizer_owners = ("vae", "critic", "actor")
    target_pairs = (("critic", "critic_target"), ("actor", "actor_target"))

    def __init__(
        self,
        policy: str | type[BCQPolicy],
        env: GymEnv | str | None,
        dataset: Any = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 1024,
        gamma: float = 0.99,
        lmbda: float = 0.75,
        n_action_samples: int = 10,
        kl_weight: float = 0.5,
        target_update_interval: int = 1,
        tau: float = 0.005,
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
        self.lmbda = lmbda
        self.n_action_samples = n_action_samples
        self.kl_weight = kl_weight
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        super()._check_settings()
        check_real("lmbda", self.lmbda, 0.0, 1.0)
        self.n_action_samples = check_count("n_action_samples", self.n_action_samples)
        check_real("kl_weight", self.kl_weight, 0.0, high_open=True)

    @property
    def vae(self) -> ActionVAE:
        return self.policy.vae

    @property
    def actor(self) -> PerturbationActor:
        return self.policy.actor

    @property
    def critic(self) -> DistributionalCritic:
        return self.policy.critic

    def _train_step(self, batch_size: int) -> th.Tensor:
        assert self.replay_buffer is not None
        vae_loss, critic_loss, actor_loss, stats = self._losses(self.replay_buffer.sample(batch_size))
        self._optimize(vae_loss + critic_loss + actor_loss)
        return stats

    def _losses(
        self, data: ReplayBufferSamples | DictReplayBufferSamples
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        The VAE's, the critics' and the actor's losses (on disjoint parameters) and the ``stat_names`` values.
        """
        policy, vae, critic = self.policy, self.policy.vae, self.policy.critic
        obs, next_obs = data.observations, data.next_observations
        rewards = data.rewards.squeeze(1) * self.reward_scale
        bootstrap = data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1))

        reconstruction, mean, std = vae(obs, data.actions)
        vae_loss = losses.vae_loss(reconstruction, data.actions, mean, std, self.kl_weight)

        # The target (section 4): r + γ max_j [λ min_k + (1 − λ) max_k] Q_k'(s', a_j), a_j perturbed VAE samples.
        with th.no_grad():
            next_actions = policy.actor_target(next_obs, vae.decode(next_obs, self.n_action_samples))  # (m, B, A)
            next_q = policy.critic_target.values(policy.critic_target(next_obs, next_actions))  # (n_critics, m, B)
            target = rewards + bootstrap * losses.soft_clipped_double_q(next_q, self.lmbda)
        logits = critic(obs, data.actions)
        critic_loss = losses.ensemble_critic_loss(logits, target)

        # The perturbation maximises the first critic at VAE samples (DPG); the VAE gets no gradient from it.
        with th.no_grad():
            sampled = vae.decode(obs, 1)[0]
        perturbed = policy.actor(obs, sampled)
        probe = perturbed.detach().requires_grad_(True)  # ∂Q/∂a without a gradient into the critics' parameters
        actor_q = critic.values(critic(obs, probe, n_members=1))[0]  # the first critic, as the authors
        (dq_da,) = th.autograd.grad(actor_q.sum(), probe)
        actor_loss = losses.dpg_loss(perturbed, dq_da)  # its gradient is that of −Q_1(s, ξ(s, a))

        stats = th.stack([vae_loss.detach(), critic_loss.detach(), actor_q.detach().mean(), logits.detach()[0].mean()])
        return vae_loss, critic_loss, actor_loss, stats
