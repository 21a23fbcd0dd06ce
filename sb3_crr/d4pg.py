"""Offline D4PG (Barth-Maron et al., ICLR 2018, as in DeepMind's Acme): a baseline that ignores the data's support."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule

from sb3_crr import losses
from sb3_crr.offline import OfflineAlgorithm
from sb3_crr.policies import DistributionalCritic
from sb3_crr.policies.d4pg import D4PGCnnPolicy, D4PGMultiInputPolicy, D4PGPolicy, DeterministicActor
from sb3_crr.settings import check_count, check_positive


class D4PG(OfflineAlgorithm):
    """
    Distributed Distributional DDPG, trained from a fixed dataset (one learner, no actors: the "offline D4PG" of the
    CRR paper's tables). A categorical critic learns Z(s, a) by the n-step distributional TD target of the target
    actor, r + γ^n Z_target(s', μ_target(s')); the deterministic actor follows the critic's mean uphill (the DPG,
    with ∂Q/∂a clipped to [-1, 1] as Acme does). Nothing keeps μ near the data: on narrow data the critic's
    extrapolation drives it away, the failure the CRR paper reports on its harder tasks.

    Defaults are the CRR paper's for this baseline (appendix A.4: Adam 1e-4 for actor and critic, target period
    100, 51 atoms on [-150, 150], batch 256) and Acme's D4PG otherwise (``acme/agents/jax/d4pg``: n-step 5,
    ∂Q/∂a clipping 1, its networks; its TF learner clips gradient norms at 40).

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a ``D4PGPolicy`` subclass
    :param env: the env (or its id), for the spaces and for evaluation; ``None`` takes them from the dataset
    :param dataset: an ``OfflineDataset``, a path, or anything ``sb3_crr.datasets.load_dataset`` reads
    :param learning_rate: Adam's learning rate for actor and critic (paper: 1e-4), or a schedule
    :param batch_size: minibatch size (paper: 256; 1024 on the manipulation tasks)
    :param gamma: discount (0.99)
    :param n_step: steps of the TD target's return (Acme: 5; 1 gives one-step TD); the returns stop at episode ends
    :param target_update_interval: gradient steps between target copies (paper: 100)
    :param tau: 1.0 copies the online networks into the targets (Acme); ``tau < 1`` mixes them in softly
    :param dqda_clipping: clip ∂Q/∂a to [-c, c] in the actor's loss (Acme: 1), or None
    :param max_grad_norm: clip each network's gradient norm (Acme's TF learner: 40), or None
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param reward_scale: multiply rewards by this before the critic sees them
    :param on_nonfinite: ``"raise"`` (stop with a ``DivergenceError``) or ``"skip"`` a minibatch whose loss or
        gradient is not finite (see ``OfflineAlgorithm``)
    :param precision: the networks' precision in the train step, ``"fp32"``, ``"bf16"``, ``"bf16-matmul"`` (CPU) or
        ``"fp16"`` (CUDA): see ``OfflineAlgorithm``
    :param replay_buffer_kwargs: options of the offline replay buffer, e.g. ``dict(relabel=env.unwrapped.compute_reward)``
        for goal relabelling (see ``OfflineAlgorithm``)
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``n_atoms``, ``v_min``, ``v_max``, ...)
    :param tensorboard_log: log folder for TensorBoard
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the random generators
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": D4PGPolicy,
        "CnnPolicy": D4PGCnnPolicy,
        "MultiInputPolicy": D4PGMultiInputPolicy,
    }
    policy: D4PGPolicy
    stat_names = ("critic_loss", "actor_loss", "q_mean", "q_policy")
    optimizer_owners = ("critic", "actor")
    target_pairs = (("critic", "critic_target"), ("actor", "actor_target"))

    def __init__(
        self,
        policy: str | type[D4PGPolicy],
        env: GymEnv | str | None,
        dataset: Any = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        gamma: float = 0.99,
        n_step: int = 5,
        target_update_interval: int = 100,
        tau: float = 1.0,
        dqda_clipping: float | None = 1.0,
        max_grad_norm: float | None = 40.0,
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
        self.n_step = n_step
        self.dqda_clipping = dqda_clipping
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        super()._check_settings()
        self.n_step = check_count("n_step", self.n_step)
        if self.dqda_clipping is not None:
            check_positive("dqda_clipping", self.dqda_clipping, hint=" (or None for no clipping)")

    @property
    def actor(self) -> DeterministicActor:
        return self.policy.actor

    @property
    def critic(self) -> DistributionalCritic:
        return self.policy.critic

    def _train_step(self, batch_size: int) -> th.Tensor:
        assert self.replay_buffer is not None
        data = self.replay_buffer.get(self.replay_buffer.sample_indices(batch_size), n_step=self.n_step)
        critic_loss, actor_loss, stats = self._losses(data)
        self._optimize(critic_loss + actor_loss)
        return stats

    def _losses(self, data: ReplayBufferSamples | DictReplayBufferSamples) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The critic loss, the actor loss (their parameters disjoint: each gets only its own loss's gradient from the
        sum) and the ``stat_names`` values on a batch of n-step transitions.
        """
        policy, critic = self.policy, self.policy.critic
        rewards = data.rewards.squeeze(1) * self.reward_scale  # (B,) the n-step discounted reward sum
        bootstrap = data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1))  # (B,) γ^n, 0 after a termination

        # Distributional TD (Barth-Maron et al. 2018, section 3): r + γ^n Z_target(s', μ_target(s')), projected.
        with th.no_grad():
            next_actions = policy.actor_target(data.next_observations)
        target = policy.critic_target.td_target(data.next_observations, next_actions, rewards, bootstrap)
        logits = critic(data.observations, data.actions)
        critic_loss = losses.ensemble_critic_loss(logits, target)

        # DPG on the critic's mean, at the observations the target acts on (Acme's learner uses o_t there).
        actions = policy.actor(data.next_observations)
        probe = actions.detach().requires_grad_(True)  # ∂Q/∂a without a gradient into the critic's parameters
        q_policy = critic.q_value(data.next_observations, probe)
        (dq_da,) = th.autograd.grad(q_policy.sum(), probe)
        actor_loss = losses.dpg_loss(actions, dq_da, self.dqda_clipping)

        q_data = critic.values(logits.detach()).min(dim=0).values
        stats = th.stack([critic_loss.detach(), actor_loss.detach(), q_data.mean(), q_policy.detach().mean()])
        return critic_loss, actor_loss, stats
