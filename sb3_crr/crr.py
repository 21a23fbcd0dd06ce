"""CRR: Critic Regularized Regression (Wang et al., NeurIPS 2020) as an SB3 off-policy algorithm, trained offline."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule

from sb3_crr import losses
from sb3_crr.acting import (
    DEFAULT_ACTING_MODE,
    DEFAULT_BC_ACTING_MODE,
    DEFAULT_DISCRETE_ACTING_MODE,
    check_acting_mode,
    needs_critic,
)
from sb3_crr.buffers import SequenceSamples
from sb3_crr.distributions import MixtureDraws
from sb3_crr.networks import PAPER
from sb3_crr.offline import OfflineAlgorithm
from sb3_crr.policies import (
    CnnLstmPolicy,
    CnnPolicy,
    CRRPolicy,
    DistributionalCritic,
    MixtureActor,
    MlpLstmPolicy,
    MlpPolicy,
    MultiInputLstmPolicy,
    MultiInputPolicy,
    RecurrentCRRPolicy,
)
from sb3_crr.policies.discrete import (
    CategoricalActor,
    DiscreteCnnPolicy,
    DiscreteCritic,
    DiscreteCRRPolicy,
    DiscreteMultiInputPolicy,
)
from sb3_crr.settings import check_choice, check_count, check_positive, policy_setting
from sb3_crr.steps import (
    SEQUENCE_BATCH_SIZE,
    TRANSITION_BATCH_SIZE,
    SequenceInputs,
    StepInputs,
    is_recurrent,
    per_step,
    sequence_inputs,
    sequence_settings,
    td_target,
    transition_inputs,
)

_DISCRETE_POLICIES: dict[type, type[DiscreteCRRPolicy]] = {
    MlpPolicy: DiscreteCRRPolicy,
    CnnPolicy: DiscreteCnnPolicy,
    MultiInputPolicy: DiscreteMultiInputPolicy,
}

# Order of the per-step statistics accumulated on the device and logged as train/<name>.
_STATS = ("critic_loss", "actor_loss", "q_mean", "advantage_mean", "weight_mean", "weight_nonzero", "policy_log_std")
_CRITIC_STATS = ("critic_loss", "q_mean", "advantage_mean")  # meaningless when BC trains without the critic

Samples = ReplayBufferSamples | DictReplayBufferSamples
#: The critic's TD target steps for Box actions with a feed-forward policy: 2 raised CRR's returns over one-step TD
#: on average over five dm-control tasks, 1.20x / 1.16x at 5k / 10k steps and 1.11x at 20k (6 seeds per task), no
#: task behind beyond noise (benchmarks/results/ablations/n_step_2/); recurrent policies, Discrete actions and goal
#: relabelling keep 1.
DEFAULT_N_STEP = 2
#: The critic's first layer followed by LayerNorm and tanh (``CRRPolicy``'s ``critic_layer_norm``) for Box actions
#: with a feed-forward policy and an MLP critic: on top of 2-step TD targets it raised CRR's returns on average over
#: five dm-control tasks, 1.09x / 1.22x at 5k / 10k steps (6 seeds) and 1.01x at 20k (3 seeds), no task behind beyond
#: noise (benchmarks/results/ablations/critic_layer_norm_n_step_2/).
DEFAULT_CRITIC_LAYER_NORM = True
_COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
# the policy's acting settings that CRR sets from its own keywords (a policy_kwargs entry of them would be overwritten)
_ALGORITHM_ACTING_KEYWORDS = ("acting_mode", "cwp_beta", "n_action_samples")


def _check_compile_step(compile_step: Any) -> None:
    """
    :param compile_step: the setting
    :raise ValueError: it is neither a bool nor a ``torch.compile`` mode
    """
    if not isinstance(compile_step, bool) and compile_step not in _COMPILE_MODES:
        raise ValueError(f"compile_step must be True, False or a torch.compile mode {_COMPILE_MODES}, got {compile_step!r}")


def _check_recurrent_n_step(n_step: int) -> None:
    """
    :param n_step: a recurrent policy's TD steps
    :raise ValueError: other than one step
    """
    if n_step != 1:
        raise ValueError(
            f"n_step={n_step}: the n-step TD target is built for transitions; a recurrent policy trains with "
            "one-step TD inside its windows (drop n_step, or use a feed-forward policy)"
        )


class StepNoise(NamedTuple):
    """The policy draws of one train step, drawn before its forward pass from the model's own stream."""

    target: MixtureDraws | None  # n_target_samples actions of π_target at s' for the TD target (None: nothing to draw)
    samples: MixtureDraws | None  # m actions of π at s for the advantage
    later: MixtureDraws | None  # m actions of π at s_{t+K} for the K-step return (k_step > 1 only)


class CRR(OfflineAlgorithm):
    """
    Critic Regularized Regression, trained from a fixed dataset; the env is used for its spaces and for evaluation.

    ``learn(n)`` runs ``n`` gradient steps and never steps the env: ``num_timesteps`` counts gradient steps and
    callbacks get ``on_step()`` once per step, so ``EvalCallback`` and ``CheckpointCallback`` work unchanged.
    Defaults are the paper's (appendix A.4.2) except the network sizes (see ``CRRPolicy``).

    With Discrete actions, the aliases give ``DiscreteCRRPolicy``: a categorical policy and a critic Q(s, ·) over
    all actions, so that every expectation over π is exact instead of sampled. The critic's target is the mixture
    Σ_a' π_target(a'|s') Z(s', a'); ``advantage="mean"`` subtracts Σ_a' π(a'|s) Q(s, a') and ``"max"`` the value of
    the best other action (``losses.discrete_advantage`` says why); ``n_action_samples`` only serves the
    ``cwp_stochastic`` acting mode, and ``sb3_crr.acting.DISCRETE_ACTING_MODES`` says what each mode does there.


    With a recurrent policy (``"MlpLstmPolicy"``, ``"CnnLstmPolicy"``, ``"MultiInputLstmPolicy"``: RCRR, paper section
    5) each step trains on ``batch_size`` windows of ``sequence_length`` consecutive steps that never cross an
    episode's end (padded and masked past it), unrolled from the zero state after an optional burn-in prefix; the
    losses are CRR's at every real step of every window.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"``, their recurrent ``...LstmPolicy``
        forms, a ``CRRPolicy`` or a ``DiscreteCRRPolicy`` subclass
    :param env: the env (or its id: ``dm_control/...`` ids come from shimmy with flat float32 observations), used for
        its spaces and for evaluation; ``None`` takes the spaces (and the env, when it names one) from the dataset
    :param dataset: an ``OfflineDataset``, a path, or anything ``sb3_crr.datasets.load_dataset`` reads; when omitted
        and the env is ``dm_control/cartpole-swingup-v0``, the dataset embedded in the package
    :param learning_rate: Adam's learning rate for actor and critic (paper: 1e-4), or a schedule
    :param batch_size: minibatch size: transitions, or sequences for a recurrent policy (paper A.4.2: 1024
        transitions, 128 sequences; the default)
    :param gamma: discount (paper: 0.99)
    :param filter: ``"exp"``, ``"binary"`` or ``"bc"`` (constant 1: behaviour cloning; with a feed-forward policy its
        step trains the critic only when the acting mode uses it, i.e. a CWP mode)
    :param advantage: ``"mean"`` or ``"max"`` over ``n_action_samples`` policy samples (paper table 1)
    :param beta: temperature of the exp filter
    :param max_weight: upper clip of the exp filter (20 in every public implementation)
    :param n_action_samples: m, policy samples per state for the advantage (paper: 4) and for stochastic CWP
    :param n_target_samples: samples of π_target at s' whose distributions (values, for a scalar critic) the TD
        target averages (1: one sample, as the paper's reference code and d3rlpy)
    :param k_step: K of appendix A.3: with ``k_step > 1`` the advantage's Q(s, a) is replaced by the K-step return
        Σ_{i<K} γ^i r_{t+i} + γ^K mean_j Q(s_{t+K}, ã_j) (an ablation that hurts; 1 is CRR proper)
    :param n_step: n, steps of the critic's TD target: Σ_{i<n} γ^i r_{t+i} + γ^n Z(s_{t+n}, a'), a' ~ π_target,
        stopped at the episode's end (D4PG's ``n_step``; 1: one-step TD, the paper's). Feed-forward policies only.
        None: ``DEFAULT_N_STEP`` (2) for Box actions with a feed-forward policy, where it was measured to help, and 1
        otherwise (Discrete actions, recurrent policies, goal relabelling: ``replay_buffer_kwargs=dict(relabel=...)``)
    :param sequence_length: recurrent policies only: trained steps per window (default 40, the length of RL
        Unplugged's locomotion sequence datasets)
    :param burn_in: recurrent policies only: steps before each window that advance the LSTM states from zero
        without loss or gradient (R2D2, Kapturowski et al. 2019; default 0)
    :param sequence_period: recurrent policies only: windows start at an episode's steps 0, p, 2p, ... (default 1:
        at any step; ``sequence_length`` cuts episodes into consecutive windows, as RL Unplugged stores them)
    :param target_update_interval: gradient steps between target updates (paper: 100)
    :param tau: 1.0 copies the online networks into the targets (paper); ``tau < 1`` mixes them in softly
    :param max_grad_norm: clip each network's gradient norm (reference code: 40), or None for no clipping
    :param acting_mode: how ``predict(deterministic=True)``, SB3's ``evaluate_policy``, evaluation and the CLI act:
        one of ``sb3_crr.acting.ACTING_MODES``. None: ``"cwp"`` for Box actions (the Critic Weighted Policy of
        section 3.3 with the noise off, A.7: a random choice among noise-free policy samples, so
        ``deterministic=True`` still draws; ``"deterministic"`` gives a fixed action), and ``"deterministic"`` (π's
        most likely action) for Discrete actions and for BC (``filter="bc"``: no critic to train, feed-forward)
    :param cwp_beta: the temperature of CWP's softmax over Q (the paper uses 1, as for the filter's ``beta``)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        None (default): for flat vector observations (a Box that is not an image), not for images or Dict observations
        (``sb3_crr.offline.normalizes_by_default``), nor for BC (``filter="bc"``). The paper trains on raw
        observations (``preset("paper")``)
    :param reward_scale: multiply rewards by this before the critic sees them
    :param on_nonfinite: ``"raise"``: a non-finite loss, gradient or statistic stops training with a
        ``DivergenceError``; ``"skip"``: such minibatches leave the networks untouched and are counted
        (see ``OfflineAlgorithm``)
    :param compile_step: ``torch.compile`` the step's forward pass (losses and statistics) at the first step; True
        for torch's default mode, or a mode name (``"reduce-overhead"``: CUDA graphs on a GPU). Off by default: on
        CPU it compiles for minutes and gains about 1.0-1.3x (benchmarks/results/speed.md); measure it with
        ``benchmarks/speed.py --compile`` before using it
    :param precision: ``"fp32"``, ``"bf16"``, ``"bf16-matmul"`` (CPU) or ``"fp16"`` (CUDA): the networks' precision
        in the train step (see ``OfflineAlgorithm``)
    :param replay_buffer_kwargs: options of the offline replay buffer, e.g. ``dict(relabel=env.unwrapped.compute_reward)``
        for goal relabelling (see ``OfflineAlgorithm``)
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``n_components``, ``n_atoms``, ``v_min``,
        ``v_max``, ``n_critics``, ``critic_layer_norm``, ...). ``critic_layer_norm`` left out: ``DEFAULT_CRITIC_LAYER_NORM``
        (a LayerNorm torso) for Box actions with a feed-forward policy and an MLP critic, where it was measured to help
    :param tensorboard_log: log folder for TensorBoard
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the random generators
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        "MlpLstmPolicy": MlpLstmPolicy,
        "CnnLstmPolicy": CnnLstmPolicy,
        "MultiInputLstmPolicy": MultiInputLstmPolicy,
    }
    policy: CRRPolicy | DiscreteCRRPolicy
    stat_names = _STATS
    optimizer_owners = ("critic", "actor")
    target_pairs = (("critic", "critic_target"), ("actor", "actor_target"))
    # what the step computes besides the base's hyperparameters: models that agree on them train as one stack
    step_attributes = (
        "filter",
        "advantage",
        "beta",
        "max_weight",
        "n_action_samples",
        "n_target_samples",
        "k_step",
        "n_step",
        "trains_critic",
    )

    def __init__(
        self,
        policy: str | type[CRRPolicy] | type[DiscreteCRRPolicy],
        env: GymEnv | str | None = None,
        dataset: Any = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int | None = None,
        gamma: float = 0.99,
        filter: str = "binary",
        advantage: str = "max",
        beta: float = 1.0,
        max_weight: float = 20.0,
        n_action_samples: int = 4,
        n_target_samples: int = 1,
        k_step: int = 1,
        n_step: int | None = None,
        sequence_length: int | None = None,
        burn_in: int | None = None,
        sequence_period: int | None = None,
        target_update_interval: int = 100,
        tau: float = 1.0,
        max_grad_norm: float | None = None,
        acting_mode: str | None = None,
        cwp_beta: float = 1.0,
        normalize_observations: bool | None = None,
        reward_scale: float = 1.0,
        on_nonfinite: str = "raise",
        compile_step: bool | str = False,
        precision: str = "fp32",
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        check_choice("filter", filter, losses.FILTERS)  # before the defaults below read it
        check_choice("advantage", advantage, losses.ADVANTAGES)
        if n_step is not None:  # before the recurrent check below reads it
            n_step = check_count("n_step", n_step, hint=" (or None for the default)")
        clashes = sorted(set(policy_kwargs or {}) & set(_ALGORITHM_ACTING_KEYWORDS))
        if clashes:
            raise ValueError(
                f"policy_kwargs: {clashes} are CRR's own keywords (the policy gets them from the algorithm); pass them "
                f"as CRR(..., {clashes[0]}=...) instead."
            )
        if acting_mode is not None:
            check_acting_mode(acting_mode)
        _check_compile_step(compile_step)
        recurrent = is_recurrent(policy, self.policy_aliases)
        if recurrent and n_step is not None:
            _check_recurrent_n_step(n_step)
        sequence = sequence_settings(recurrent, sequence_length, burn_in, sequence_period, compile_step)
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
            # BC keeps raw observations unless told: standardising them lowered BC's returns on two of three tasks
            # measured (benchmarks/results/learning_curves/README.md)
            normalize_observations=False if normalize_observations is None and filter == "bc" else normalize_observations,
            reward_scale=reward_scale,
            on_nonfinite=on_nonfinite,
            precision=precision,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            supported_action_spaces=(spaces.Box, spaces.Discrete),
            _init_setup_model=_init_setup_model,
        )
        self.filter = filter
        self.advantage = advantage
        self.beta = beta
        self.max_weight = max_weight
        self.n_target_samples = n_target_samples
        self.k_step = k_step
        if _init_setup_model:
            # a new model takes the defaults measured for Box actions with a feed-forward policy; loading keeps what
            # was saved, and a model saved before these keywords existed trained one-step TD with a plain critic
            box_feed_forward = not self.discrete and not recurrent
            if n_step is None:  # goal relabelling recomputes one-step rewards: it keeps one-step TD
                relabels = (replay_buffer_kwargs or {}).get("relabel") is not None
                n_step = DEFAULT_N_STEP if box_feed_forward and not relabels else 1
            if box_feed_forward and "critic_layer_norm" not in self.policy_kwargs and self._mlp_critic():
                self.policy_kwargs = {**self.policy_kwargs, "critic_layer_norm": DEFAULT_CRITIC_LAYER_NORM}
        elif n_step is None:
            n_step = 1
        self.n_step = n_step
        self.sequence_length, self.burn_in, self.sequence_period = sequence
        self.compile_step = compile_step
        if acting_mode is None:
            discrete = isinstance(getattr(self, "action_space", None), spaces.Discrete)
            if discrete:
                acting_mode = DEFAULT_DISCRETE_ACTING_MODE
            else:
                acting_mode = DEFAULT_BC_ACTING_MODE if filter == "bc" else DEFAULT_ACTING_MODE
        # a copy: the caller's dict stays as given (it may build the next model)
        acting = dict(acting_mode=acting_mode, cwp_beta=cwp_beta, n_action_samples=n_action_samples)
        self.policy_kwargs = {**self.policy_kwargs, **acting}
        self._critic_skipped_steps = 0  # BC's last steps that left the critic untrained (CWP then refuses); saved
        if _init_setup_model:
            self._setup_model()

    def _mlp_critic(self) -> bool:
        """:return: whether the policy is a ``CRRPolicy`` whose critic is an MLP (the paper's network has its own LayerNorm)"""
        net_arch = self.policy_kwargs.get("net_arch")
        critic_arch = net_arch.get("qf") if isinstance(net_arch, dict) else net_arch
        return isinstance(self.policy_class, type) and issubclass(self.policy_class, CRRPolicy) and critic_arch != PAPER

    def _setup_model(self) -> None:
        for name in _ALGORITHM_ACTING_KEYWORDS:  # a file saved when n_action_samples was an attribute of its own
            if name in self.__dict__:
                saved = self.__dict__.pop(name)  # hidden by the property, which reads policy_kwargs
                if saved != self.policy_kwargs.get(name):
                    warnings.warn(
                        f"{name}: this file trained with {name}={saved!r} and acted with {self.policy_kwargs.get(name)!r}; "
                        f"both use {saved!r} now (set model.{name} to change it).",
                        stacklevel=4,
                    )
                    self.policy_kwargs[name] = saved
        if isinstance(self.action_space, spaces.Discrete):  # the aliases name both families; Discrete gets its own
            self.policy_class = _DISCRETE_POLICIES.get(self.policy_class, self.policy_class)
            if "critic_layer_norm" in self.policy_kwargs:
                raise ValueError(
                    "critic_layer_norm: with Discrete actions the critic has no LayerNorm option (one network over all "
                    "actions); drop critic_layer_norm from policy_kwargs (--plain-critic on the command line)"
                )
            if self.n_target_samples != 1:
                raise ValueError(
                    f"n_target_samples={self.n_target_samples}: with Discrete actions the TD target is the exact "
                    "expectation over π_target's actions, nothing is sampled; drop it (n_target_samples=1)"
                )
        space = self.action_space
        if isinstance(space, spaces.Box) and not np.isfinite(np.r_[space.low.ravel(), space.high.ravel()]).all():
            warnings.warn(
                f"the action space {space} is unbounded (the dataset declares no bounds and no env gave them), so "
                "actions are not clipped: sampled and CWP actions may leave the range of the logged ones. Pass the "
                "env, or declare the bounds: dataclasses.replace(dataset, action_space=gymnasium.spaces.Box(low, high)).",
                stacklevel=3,
            )
        super()._setup_model()
        self._compiled_losses: Any = None  # torch.compile of _step_losses, built at the first step with compile_step

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_compiled_losses"]

    @property
    def trains_critic(self) -> bool:
        """
        Whether the train step trains the critic: always, except for feed-forward BC when the acting mode does not
        use it (recurrent BC trains it: its windows unroll both networks).
        """
        return self.filter != "bc" or needs_critic(self.acting_mode) or self.recurrent

    acting_mode = policy_setting("acting_mode", "How ``predict(deterministic=True)`` acts", check_acting_mode)

    cwp_beta = policy_setting("cwp_beta", "CWP's temperature", lambda value: check_positive("cwp_beta", value))
    n_action_samples = policy_setting(
        "n_action_samples",
        "m, the policy samples per state of the advantage and of CWP",
        lambda value: check_count("n_action_samples", value),
    )

    def _check_settings(self) -> None:
        super()._check_settings()
        check_choice("filter", self.filter, losses.FILTERS)
        check_choice("advantage", self.advantage, losses.ADVANTAGES)
        check_positive("beta", self.beta)
        check_positive("max_weight", self.max_weight, finite=False, hint=" (the exp filter's clip of exp(A/beta))")
        check_positive("cwp_beta", self.cwp_beta)
        for name in ("n_action_samples", "n_target_samples", "k_step", "n_step"):
            setattr(self, name, check_count(name, getattr(self, name)))
        _check_compile_step(getattr(self, "compile_step", False))  # (a file saved before the keyword existed has none)
        if getattr(self, "sequence_length", None) is not None:  # recurrent (its windows: the base's check)
            _check_recurrent_n_step(self.n_step)

    @property
    def actor(self) -> MixtureActor | CategoricalActor:
        return self.policy.actor

    @property
    def critic(self) -> DistributionalCritic | DiscreteCritic:
        return self.policy.critic

    @property
    def discrete(self) -> bool:
        """Whether the actions are Discrete (a categorical policy, exact expectations over actions)."""
        return isinstance(self.action_space, spaces.Discrete)

    def predict(
        self,
        observation: Any,
        state: tuple[Any, ...] | None = None,
        episode_start: Any = None,
        deterministic: bool = False,
        mode: str | None = None,
    ) -> tuple[Any, tuple[Any, ...] | None]:
        """
        SB3's ``predict``; ``deterministic=True`` acts by the model's ``acting_mode``, ``False`` samples the policy,
        and ``mode`` names any acting mode of ``sb3_crr.acting.ACTING_MODES`` instead. A recurrent policy takes and
        returns its LSTM states (``state``) and resets them where ``episode_start`` is true, as sb3-contrib's
        ``RecurrentPPO`` does; a feed-forward one returns ``state`` unchanged. The modes that rank actions with the
        critic refuse a BC model whose step skipped it.
        """
        acting = mode if mode is not None else (self.acting_mode if deterministic else "stochastic")
        if needs_critic(acting):
            self.check_critic_trained(f"acting mode {acting!r} ranks actions with the critic")
        return self.policy.predict(observation, state, episode_start, deterministic, mode=mode)

    @property
    def critic_is_trained(self) -> bool:
        """Whether the critic values the policy: False for a BC model whose last gradient steps skipped it."""
        return not self._critic_skipped_steps

    def check_critic_trained(self, use: str = "this use of the critic") -> None:
        """
        :param use: what needs the critic, for the message
        :raise ValueError: this BC model's last gradient steps skipped the critic (``filter="bc"`` trains it only when
            the acting mode uses it), so the critic does not value the policy (predict with a CWP mode, export, the
            dataset metrics)
        """
        if not self.critic_is_trained:
            raise ValueError(
                f"{use}, but this BC model skipped the critic for {self._critic_skipped_steps} gradient steps, its "
                "last (filter='bc' trains it only when the acting mode uses it), so the critic does not value the "
                "policy. Act with mode='deterministic' or 'stochastic', or train on with acting_mode='cwp' first (BC "
                "then trains the critic as well)."
            )

    def _logs_stat(self, name: str) -> bool:
        if name in _CRITIC_STATS:
            return self.trains_critic
        if name == "policy_log_std":
            return not self.discrete  # a categorical has no std
        return name != "weight_nonzero" or self.filter == "binary"  # the binary filter's kept fraction

    # ------------------------------------------------------------------ the train step
    @property
    def recurrent(self) -> bool:
        """Whether the policy is recurrent (it trains on sequence windows)."""
        return isinstance(self.policy, RecurrentCRRPolicy)

    def _train_step(self, batch_size: int) -> th.Tensor:
        assert self.replay_buffer is not None
        if self.recurrent:
            assert self.sequence_length is not None
            windows = self.replay_buffer.sample_sequences(
                batch_size, self.sequence_length, self.burn_in, self.sequence_period, time_major=True
            )
            return self._train_on_sequences(windows)
        return self._train_on(self.replay_buffer.sample_indices(batch_size))  # from the model's stream

    def _train_on(self, indices: th.Tensor, noise: StepNoise | None = None) -> th.Tensor:
        """
        One critic step and one actor step on the transitions at ``indices``; returns the ``_STATS`` values.

        :param indices: ``(B,)`` transition indices
        :param noise: the step's policy draws (drawn from the model's stream, after the minibatch, if None)
        """
        if self.compile_step and self._compiled_losses is None:
            mode = self.compile_step if isinstance(self.compile_step, str) else None
            self._compiled_losses = th.compile(self._step_losses, mode=mode)
        step_losses = self._compiled_losses if self.compile_step else self._step_losses
        loss, stats = step_losses(*self._step_inputs(indices, noise))
        self._optimize(loss)
        return stats

    def _step_inputs(self, indices: th.Tensor, noise: StepNoise | None = None) -> tuple[Samples, Samples | None, StepNoise]:
        """
        Everything random in a step on transitions, drawn before its forward pass: the transitions at ``indices``
        with ``n_step``-step returns (the critic's TD target; 1-step when the critic is not trained), the K-step ones
        of the advantage (``k_step > 1``, else None) and the policy draws. ``sb3_crr.multirun`` stacks
        these per model. Called once per step (alone or side by side), it also counts the steps since the critic last
        trained.
        """
        assert self.replay_buffer is not None
        trains_critic = self.trains_critic
        self._critic_skipped_steps = 0 if trains_critic else self._critic_skipped_steps + 1
        data = self.replay_buffer.get(indices, n_step=self.n_step if trains_critic else 1)
        kdata = self.replay_buffer.get(indices, n_step=self.k_step) if self.k_step > 1 and trains_critic else None
        return data, kdata, noise if noise is not None else self._draw_noise(len(indices))

    def _draw_noise(self, batch_size: int, later_size: int | None = None) -> StepNoise:
        """
        The step's policy draws from the model's own stream, in a fixed order; none when nothing is sampled.

        :param batch_size: the states the step samples at (transitions, or the steps of the windows)
        :param later_size: the states of the K-step bootstrap (``batch_size`` if None)
        """
        if not self.trains_critic or self.discrete:  # Discrete: every expectation over π is exact
            return StepNoise(None, None, None)
        action_dim, m, g = self.actor.action_dim, self.n_action_samples, self._generator
        target = MixtureDraws.draw(self.n_target_samples, batch_size, action_dim, self.device, g)
        samples = MixtureDraws.draw(m, batch_size, action_dim, self.device, g)
        later_size = batch_size if later_size is None else later_size
        later = MixtureDraws.draw(m, later_size, action_dim, self.device, g) if self.k_step > 1 else None
        return StepNoise(target, samples, later)

    def _step_losses(self, data: Samples, kdata: Samples | None, noise: StepNoise) -> tuple[th.Tensor, th.Tensor]:
        """
        The forward pass of one step on transitions, a deterministic function of its inputs (what ``compile_step``
        compiles and ``sb3_crr.multirun`` maps over models): the sum of the critic and actor losses, and the
        ``_STATS`` values. The networks' parameters are disjoint and each loss treats the other network's outputs as
        constants, so one backward pass of the sum gives each network the gradient of its own loss.
        """
        if not self.trains_critic:
            return self._bc_losses(data)
        q_estimate = None if kdata is None else self._kstep_return(kdata, noise.later)
        if self.discrete:
            critic_loss, actor_loss, stats = self._discrete_losses(data, q_estimate)
        else:
            critic_loss, actor_loss, stats = self._losses(data, q_estimate, noise)
        return critic_loss + actor_loss, stats

    def _train_on_sequences(self, windows: SequenceSamples) -> th.Tensor:
        """One critic step and one actor step on time-major windows; returns the ``_STATS`` values."""
        assert isinstance(self.policy, RecurrentCRRPolicy) and self.burn_in is not None
        unrolled = sequence_inputs(self.policy, windows, self.burn_in, self.gamma, self.reward_scale, self.k_step > 1)
        # the policy draws of the L x B steps (and of the L + 1 bootstrap states), from the model's stream
        noise = self._draw_noise(unrolled.inputs.rewards.numel(), unrolled.actor_hidden.shape[:2].numel())
        q_estimate = None if self.k_step == 1 else self._sequence_kstep_return(unrolled.inputs, unrolled, noise.later)
        critic_loss, actor_loss, stats = self._compose_losses(unrolled.inputs, q_estimate, noise)
        self._optimize(critic_loss + actor_loss)
        return stats

    def _losses(
        self, data: Samples, q_estimate: th.Tensor | None = None, noise: StepNoise | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The forward pass of one step on transitions: the critic loss, the actor loss and the ``_STATS`` values.

        :param data: 1-step transitions from ``OfflineReplayBuffer.get``
        :param q_estimate: ``(B,)`` replaces Q(s, a) in the advantage (the K-step return), or None
        :param noise: the step's policy draws (torch's global RNG if None)
        """
        return self._compose_losses(transition_inputs(self.policy, data, self.reward_scale), q_estimate, noise)

    def _compose_losses(
        self, step: StepInputs, q_estimate: th.Tensor | None = None, noise: StepNoise | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        CRR's losses on a batch of shape ``S`` (transitions, or the steps of sequences; see ``StepInputs``): the
        critic loss, the actor loss and the ``_STATS`` values, each a mean over the real steps.

        :param step: the step's network outputs and data
        :param q_estimate: ``S`` replaces Q(s, a) in the advantage (the K-step return), or None
        :param noise: the step's policy draws for the prod(S) steps in order (torch's global RNG if None)
        """
        policy, critic, shape, mask = self.policy, self.policy.critic, step.rewards.shape, step.mask
        target = td_target(policy, step, None if noise is None else noise.target, self.n_target_samples)
        logits = critic.head(step.features, step.actions)  # (n_critics, *S, n_atoms)
        critic_loss = losses.ensemble_critic_loss(logits, target, mask)

        # Policy improvement (eq. 3): weights from the critic before this step's update, without gradient. The m
        # policy samples go through the critic in one batched call that reuses the features of the critic step.
        with th.no_grad():
            draws = None if noise is None else noise.samples
            samples = policy.clip_actions(per_step(step.dist.sample(self.n_action_samples, draws=draws), shape))
            q_samples = losses.ensemble_min(critic.values(critic.head(step.features.detach(), samples)))  # (m, *S)
            q_data = losses.ensemble_min(critic.values(logits.detach()))  # S
            adv = losses.advantage(q_data if q_estimate is None else q_estimate, q_samples, self.advantage)
            weights = losses.filter_weights(adv, self.filter, self.beta, self.max_weight)
        log_prob = step.dist.log_prob(step.actions.reshape(-1, step.actions.shape[-1])).view(shape)
        actor_loss = losses.actor_loss(log_prob, weights, mask)
        spread = step.dist.entropy_proxy().detach().view(shape)
        return critic_loss, actor_loss, _stats(critic_loss, actor_loss, q_data, adv, weights, spread, mask)

    def _bc_losses(self, data: Samples) -> tuple[th.Tensor, th.Tensor]:
        """Behaviour cloning without the critic: eq. 3 with f = 1; the summed loss and ``_STATS`` (critic's at 0)."""
        dist = self.policy.actor(data.observations)
        log_prob = dist.log_prob(data.actions.reshape(-1).long() if self.discrete else data.actions)
        weights = th.ones_like(log_prob)  # the constant filter
        actor_loss = losses.actor_loss(log_prob, weights)
        zeros = th.zeros_like(log_prob)
        return actor_loss, _stats(th.zeros_like(actor_loss), actor_loss, zeros, zeros, weights, dist.entropy_proxy())

    def _discrete_losses(self, data: Samples, q_estimate: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        :meth:`_losses` for Discrete actions: every expectation over π is exact, and the critic gives Q(s, ·) for
        all actions in one pass, so no action is sampled.
        """
        policy, actor, critic = self.policy, self.policy.actor, self.policy.critic
        rewards = data.rewards.squeeze(1) * self.reward_scale
        bootstrap = data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1))
        actions = data.actions.reshape(-1).long()  # (B,)
        with th.no_grad():
            next_probs = policy.actor_target(data.next_observations).probs  # (B, n_actions)
        target = policy.critic_target.td_target(data.next_observations, next_probs, rewards, bootstrap)
        logits_all = critic(data.observations)  # (n_critics, B, n_actions, n_atoms)
        logits = logits_all[:, th.arange(actions.shape[0], device=actions.device), actions]  # (n_critics, B, n_atoms)
        critic_loss = losses.ensemble_critic_loss(logits, target)

        dist = actor(data.observations)
        with th.no_grad():
            q_all = losses.ensemble_min(critic.values(logits_all.detach()))  # (B, n_actions)
            adv = losses.discrete_advantage(q_all, dist.probs, actions, self.advantage, q_estimate)
            weights = losses.filter_weights(adv, self.filter, self.beta, self.max_weight)
            q_data = q_all.gather(1, actions[:, None]).squeeze(1)
        actor_loss = losses.actor_loss(dist.log_prob(actions), weights)
        return critic_loss, actor_loss, _stats(critic_loss, actor_loss, q_data, adv, weights, dist.entropy_proxy())

    @th.no_grad()
    def _kstep_return(self, data: Samples, draws: MixtureDraws | None = None) -> th.Tensor:
        """
        Σ_{i<K} γ^i r_{t+i} + γ^K mean_j Q(s_{t+K}, ã_j), ã_j ~ π(·|s_{t+K}) (appendix A.3); ``(B,)``.

        :param data: K-step transitions from ``OfflineReplayBuffer.get(indices, n_step=k_step)``
        :param draws: the m policy draws at s_{t+K}
        """
        bootstrap = data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1))
        if self.discrete:  # the exact expectation Σ_a π(a|s_{t+K}) Q(s_{t+K}, a), as one "sample"
            probs = self.policy.actor(data.next_observations).probs
            q_later = (probs * self.policy.critic.q_values(data.next_observations)).sum(dim=-1)[None]  # (1, B)
        else:
            later = self.policy.actor(data.next_observations).sample(self.n_action_samples, draws=draws)
            q_later = self.policy.critic.q_value(data.next_observations, self.policy.clip_actions(later))  # (m, B)
        return losses.kstep_return(data.rewards.squeeze(1) * self.reward_scale, bootstrap, q_later)

    @th.no_grad()
    def _sequence_kstep_return(
        self, step: StepInputs, unrolled: SequenceInputs, draws: MixtureDraws | None = None
    ) -> th.Tensor:
        """
        The K-step estimate of appendix A.3 at every step of the windows, ``(L, B)``: k_t = min(K, steps left in the
        episode and in the window), bootstrapped from the online networks' state at step t + k_t.

        :param draws: the m policy draws at each of the ``(L + 1) B`` states
        """
        assert step.mask is not None
        kstep = losses.sequence_kstep(step.rewards, unrolled.terminations, step.mask, self.gamma, self.k_step)
        returns, discounts, index = kstep
        horizon = unrolled.actor_hidden.shape[:2]  # (L + 1, B)
        dist = self.policy.actor.distribution(unrolled.actor_hidden.flatten(0, 1))
        later = self.policy.clip_actions(per_step(dist.sample(self.n_action_samples, draws=draws), horizon))  # (m, L+1, B, A)
        critic = self.policy.critic
        q_later = losses.ensemble_min(critic.values(critic.head(unrolled.critic_hidden.detach(), later)))  # (m, L + 1, B)
        q_bootstrap = q_later.gather(1, index[None].expand(q_later.shape[0], -1, -1))  # (m, L, B)
        return losses.kstep_return(returns, discounts, q_bootstrap)


def _stats(
    critic_loss: th.Tensor,
    actor_loss: th.Tensor,
    q_data: th.Tensor,
    adv: th.Tensor,
    weights: th.Tensor,
    spread: th.Tensor,
    mask: th.Tensor | None = None,
) -> th.Tensor:
    """:return: the ``_STATS`` values of a step (means over its real steps ``S``), one tensor on the device."""
    per_step = (q_data, adv, weights, (weights > 0).to(weights.dtype), spread.detach())
    step_losses = th.stack([critic_loss.detach(), actor_loss.detach()])
    if mask is None:  # every step is real: the five means as one reduction
        return th.cat([step_losses, th.stack(per_step).flatten(1).mean(dim=1)])
    return th.cat([step_losses, th.stack([losses.masked_mean(value, mask) for value in per_step])])
