"""
The offline base: SB3's off-policy algorithm, trained from a fixed dataset instead of rollouts.

``OfflineAlgorithm`` owns what every offline method here shares: the dataset and its buffer, an env that is only
used for its spaces and for evaluation (or none at all), ``learn`` counted in gradient steps, the logging of the
per-step statistics, target networks and the optimiser step. CRR and the paper's baselines specialise it with their
own ``_train_step``, the way SB3's algorithms specialise ``OffPolicyAlgorithm``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pathlib
import time
import warnings
import zipfile
import zlib
from collections import deque
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import configure_logger, polyak_update
from stable_baselines3.common.vec_env import VecTransposeImage

from sb3_crr.atomic import atomic_path
from sb3_crr.buffers import OfflineReplayBuffer
from sb3_crr.datasets import (
    OfflineDataset,
    check_reward_support,
    embedded_dataset_path,
    implied_support,
    load_dataset,
    load_embedded,
    observation_statistics,
    support_holds,
)
from sb3_crr.datasets.card import dataset_card
from sb3_crr.datasets.mapped import file_region
from sb3_crr.divergence import NONFINITE_ACTIONS, DivergenceError, NonFiniteGuard, describe_values
from sb3_crr.envs import env_for_dataset, make_env
from sb3_crr.policies import MultiInputLstmPolicy, MultiInputPolicy
from sb3_crr.policies.base import PAPER_SUPPORT
from sb3_crr.precision import autocast, autocast_dtype, check_precision, fp32_matmul_math, full_precision, matmul_math
from sb3_crr.resume import capture_rng_states, restore_global_rng_states, restore_sampler_state, sampler_seed
from sb3_crr.settings import check_count, check_positive, check_real, is_count
from sb3_crr.steps import sequence_settings

# Gradient steps between two divergence checks when learn() is not given a log interval.
CHECK_INTERVAL = 1000

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")


def normalizes_by_default(space: spaces.Space | None) -> bool:
    """
    Whether ``normalize_observations=None`` normalises: for flat vector observations (a Box that is not an image),
    where CRR's returns were at or above raw observations' after 5k steps on all five tasks of
    benchmarks/results/ablations/five_tasks/ (and after 10k on four); images keep their own scaling
    (``normalize_images``) and Dict observations are the user's to normalise.

    :param space: the observation space (None before it is known: no)
    """
    return isinstance(space, spaces.Box) and not is_image_space(space, check_channels=False)


def resolve_normalization(normalize_observations: bool | None, space: spaces.Space | None) -> bool:
    """
    :param normalize_observations: the setting (None: :func:`normalizes_by_default`)
    :param space: the observation space
    :return: whether to standardise observations
    :raise ValueError: for ``True`` on image observations, which their ``normalize_images`` scaling (/255) scales
    """
    if normalize_observations is None:
        return normalizes_by_default(space)
    if normalize_observations and isinstance(space, spaces.Box) and is_image_space(space, check_channels=False):
        raise ValueError(
            f"normalize_observations=True on image observations {space.shape}: images are scaled by the policy's "
            "normalize_images (/255), and standardising them as well would scale them twice. Leave "
            "normalize_observations at None (images keep their own scaling)."
        )
    return normalize_observations


class OfflineAlgorithm(OffPolicyAlgorithm):
    """
    An off-policy algorithm that learns from a dataset only; the env is never stepped.

    ``learn(n)`` runs ``n`` gradient steps: ``num_timesteps`` counts gradient steps and callbacks get ``on_step()``
    once per step, so ``EvalCallback`` and ``CheckpointCallback`` work unchanged.

    A saved model resumes exactly: ``learn(a)``, ``save``, ``load(path, dataset=...)``,
    ``learn(b, reset_num_timesteps=False)`` ends with the parameters, optimiser states, targets, update counter and
    learning rate of one ``learn(a + b)``, through the same minibatches and policy samples (same machine and device).
    Both come from the model's own random stream (``_generator``, seeded from ``seed``), which the buffer draws its
    minibatches from and the step its policy samples from, and which is saved with the model; models trained side by
    side (``sb3_crr.multirun``) each draw from theirs exactly what they would draw alone.
    A checkpoint written inside ``learn(a + b)`` (``CheckpointCallback``) resumes with ``learn(b, False)`` the same way.

    Divergence: a non-finite loss, gradient norm or statistic is tracked on the device and checked at every log
    interval (every 1000 steps without one), at the end of ``learn`` and before every ``save``; with
    ``on_nonfinite="raise"`` it stops training with a ``DivergenceError`` that names the step, the values that went
    bad, the last finite statistics and the last checkpoint; a diverged model is never saved.

    A subclass defines ``stat_names`` (logged as ``train/<name>``), ``optimizer_owners`` (its attributes whose
    ``optimizer`` the step uses; saved with the model; ``unscheduled_owners`` among them keep their own learning
    rate), ``target_pairs`` (policy parts and their target copies) and
    ``_train_step(batch_size)``, which samples, computes the losses, calls :meth:`_optimize` and returns the step's
    statistics as one tensor on the device (no host sync per step).

    :param policy: the policy class or its alias
    :param env: the env (or its id), used for the spaces and for evaluation; ``None`` takes the spaces from the
        dataset (and the env from the dataset's metadata when it names one)
    :param dataset: an ``OfflineDataset``, a path, or anything ``sb3_crr.datasets.load_dataset`` reads; when omitted
        and the env is ``dm_control/cartpole-swingup-v0``, the dataset embedded in the package
    :param learning_rate: Adam's learning rate, or a schedule
    :param batch_size: minibatch size
    :param gamma: discount
    :param target_update_interval: gradient steps between target updates
    :param tau: 1.0 copies the online networks into the targets; ``tau < 1`` mixes them in softly
    :param max_grad_norm: clip each network's gradient norm, or None for no clipping
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        None: for flat vector (non-image Box) observations only, ``normalizes_by_default``
    :param reward_scale: multiply rewards by this before the critic sees them
    :param on_nonfinite: ``"raise"`` (stop with a ``DivergenceError``) or ``"skip"``: leave parameters and optimiser
        states untouched on a minibatch whose loss or gradient is not finite, and count it
        (``train/skipped_minibatches``); a check interval where every minibatch was skipped still raises
    :param precision: the networks' precision in the train step, one of ``sb3_crr.precision.PRECISIONS``:
        ``"bf16"`` (CPUs with AMX or AVX512-BF16, recent GPUs) or ``"fp16"`` (CUDA) run the networks under autocast
        with float32 weights, optimiser state and losses; ``"bf16-matmul"`` (CPU) keeps float32 tensors and computes
        the matrix products in bfloat16 (faster than autocast where a step is bound by its number of operations,
        small networks and batches); where the hardware lacks the units, a warning and fp32.
        Saved with the model
    :param replay_buffer_kwargs: options of the ``OfflineReplayBuffer`` the dataset is sampled through (SB3's
        name): ``relabel`` (an env's ``compute_reward``, e.g. ``env.unwrapped.compute_reward`` of a Fetch or maze
        env: HER's "future" goal relabelling of 1-step transitions) and ``relabel_ratio``. A function cannot be
        saved: a model trained with relabelling asks for it again when it is loaded with a dataset (its
        ``relabel_ratio`` is saved, and kept unless given again)
    :param policy_kwargs: keyword arguments of the policy
    :param tensorboard_log: log folder for TensorBoard
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the random generators
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param supported_action_spaces: the action spaces the algorithm accepts
    :param _init_setup_model: build the networks now (False when loading)
    """

    stat_names: ClassVar[tuple[str, ...]] = ()
    optimizer_owners: ClassVar[tuple[str, ...]] = ()
    #: owners whose optimiser keeps its own learning rate instead of following ``learning_rate``'s schedule
    unscheduled_owners: ClassVar[tuple[str, ...]] = ()
    target_pairs: ClassVar[tuple[tuple[str, str], ...]] = ()
    replay_buffer: OfflineReplayBuffer | None  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | None,
        dataset: Any = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 1024,
        gamma: float = 0.99,
        target_update_interval: int = 100,
        tau: float = 1.0,
        max_grad_norm: float | None = None,
        normalize_observations: bool | None = False,
        reward_scale: float = 1.0,
        on_nonfinite: str = "raise",
        precision: str = "fp32",
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        supported_action_spaces: tuple[type[spaces.Space], ...] = (spaces.Box,),
        _init_setup_model: bool = True,
    ) -> None:
        # The base settings checked before the dataset is loaded and the env made (either may take long); the same
        # check runs again on what SB3 stores, and at load and at learn.
        self.batch_size, self.target_update_interval, self.tau, self.gamma = batch_size, target_update_interval, tau, gamma
        self.learning_rate, self.max_grad_norm, self.reward_scale = learning_rate, max_grad_norm, reward_scale
        self.on_nonfinite = on_nonfinite
        OfflineAlgorithm._check_settings(self)
        self.precision = check_precision(precision)
        self.dataset_source = os.fspath(dataset) if isinstance(dataset, str | os.PathLike) else None
        named_env = env if isinstance(env, str) else None
        if _init_setup_model:
            env, dataset = _resolve_env_and_dataset(env, dataset, flatten=not _takes_dicts(policy))
        # Saved with the model (small, JSON): the env id evaluation uses when none is given (the CLI's `evaluate`)
        logged_on = dataset.metadata.get("env_id") if isinstance(dataset, OfflineDataset) else None
        self.env_id: str | None = named_env or _env_id_of(env) or logged_on
        self.algorithm_name: str = type(self).__name__  # saved: load() names the class a file needs
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=0,
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            replay_buffer_kwargs=check_buffer_options(replay_buffer_kwargs),
            policy_kwargs=dict(policy_kwargs or {}),  # a copy: the user's dict is not ours to change
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=supported_action_spaces,
            support_multi_env=True,
        )
        if self.env is None and isinstance(dataset, OfflineDataset):  # training needs no simulator: the data's spaces
            self.observation_space = channels_first_space(dataset.observation_space)
            self.action_space = dataset.action_space
            if not isinstance(self.action_space, supported_action_spaces):
                raise ValueError(
                    f"action space {self.action_space} of the dataset is not supported by {type(self).__name__}; "
                    f"it accepts {[cls.__name__ for cls in supported_action_spaces]}."
                )
        self.dataset = dataset
        self.dataset_card: dict[str, Any] | None = None  # of the dataset it learnt from, for the hub
        self.target_update_interval = target_update_interval
        self.max_grad_norm = max_grad_norm
        self.normalize_observations = resolve_normalization(normalize_observations, getattr(self, "observation_space", None))
        self.reward_scale = reward_scale
        self.on_nonfinite = on_nonfinite
        relabel = self.replay_buffer_kwargs.get("relabel")
        # saved in its place (a function is not): loading with a dataset then asks for the function again
        self.relabelled_with: str | None = None if relabel is None else getattr(relabel, "__qualname__", repr(relabel))
        # and its ratio (a number, saved): a loaded model asked for the function alone goes on with the same ratio
        self.relabelled_ratio: float | None = None if relabel is None else self.replay_buffer_kwargs.get("relabel_ratio")
        self.skipped_minibatches = 0
        self._last_checkpoint: str | None = None
        self._last_finite: tuple[int, dict[str, float]] | None = None

    # ------------------------------------------------------------------ setup
    def _check_settings(self) -> None:
        """
        Refuse a setting out of its range, naming it (``sb3_crr.settings``): run when the model is built, when it
        is loaded (``load``'s keywords set attributes) and when ``learn`` starts. A subclass adds its own settings.
        """
        self.batch_size = check_count("batch_size", self.batch_size)  # 256.0 as 256: whole numbers are taken as ints
        self.target_update_interval = check_count(
            "target_update_interval", self.target_update_interval, hint=" (gradient steps between target updates)"
        )
        check_real("tau", self.tau, 0.0, 1.0, low_open=True)
        check_real("gamma", self.gamma, 0.0, 1.0)
        if not callable(self.learning_rate):  # (0: no learning, as SB3's loaders pass for acting only)
            check_real("learning_rate", self.learning_rate, 0.0, high_open=True, hint=" (or a function of the progress)")
        if self.max_grad_norm is not None:
            check_positive("max_grad_norm", self.max_grad_norm, hint=" (or None for no clipping)")
        check_positive("reward_scale", self.reward_scale)
        if self.on_nonfinite not in NONFINITE_ACTIONS:
            raise ValueError(f"on_nonfinite must be one of {NONFINITE_ACTIONS}, got {self.on_nonfinite!r}")
        if getattr(self, "sequence_length", None) is not None:  # a recurrent policy's windows (CRR's, ABM's)
            names = ("sequence_length", "burn_in", "sequence_period")
            compile_step = getattr(self, "compile_step", False)  # (CRR's; a file saved before it existed has none)
            length, burn_in, period = (getattr(self, name) for name in names)
            windows = sequence_settings(True, length, burn_in, period, compile_step)
            for name, value in zip(names, windows, strict=True):
                setattr(self, name, value)

    def _setup_model(self) -> None:
        self._check_settings()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        dataset = None if self.dataset is None else self._prepare_dataset(self.dataset)
        if dataset is not None:
            self._size_critic_support(dataset)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self._stats_sum = th.zeros(len(self.stat_names), device=self.device)
        self._stats_count = th.zeros((), dtype=th.int64, device=self.device)
        self._setup_step_precision_and_rng()
        # A loaded model's saved random states replace the seed's, now that building the networks has drawn from it.
        resume_state = self.__dict__.pop("_resume_state", None)
        if resume_state is not None:
            restore_global_rng_states(resume_state, self.device)
            restore_sampler_state(resume_state, self._generator)
            self._stats_sum.copy_(resume_state["stats_sum"])
            self._stats_count.fill_(int(resume_state["stats_count"]))
            if self._grad_scaler is not None and resume_state.get("grad_scaler"):
                self._grad_scaler.load_state_dict(resume_state["grad_scaler"])
        grad_names = tuple(f"{owner}_grad_norm" for owner in self.optimizer_owners)
        self._guard = NonFiniteGuard((*self.stat_names, *grad_names, "loss"), self.device)
        self._step_norms: th.Tensor | None = None
        self._step_finite: th.Tensor | None = None
        self._parameters: dict[int, list[th.nn.Parameter]] = {}  # of each optimised network, by id
        self.replay_buffer = None
        if dataset is not None:
            self._build_buffer(dataset, source=self.dataset)
        if self.normalize_observations and self.replay_buffer is not None:
            self._set_observation_statistics()

    # ------------------------------------------------------------------ precision and sampling stream
    def _setup_step_precision_and_rng(self) -> None:
        """
        The autocast dtype of the train step (None: fp32), its gradient scaler (fp16 only), and the model's own
        random stream for minibatches and policy samples, on the model's device: seeded by ``seed`` alone (apart
        from the global generator's stream, see ``sb3_crr.resume.sampler_seed``), so that models trained side by side
        (``sb3_crr.multirun``) draw exactly what each would draw alone, and saved with the model for an exact resume.
        """
        self._amp_dtype = autocast_dtype(self.precision, self.device)
        self._matmul_math = matmul_math(self.precision, self.device)
        self._grad_scaler = th.amp.GradScaler(self.device.type) if self._amp_dtype is th.float16 else None
        self._generator = th.Generator(device=self.device)
        seed = sampler_seed(self.seed)
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def set_dataset(self, dataset: Any) -> None:
        """
        Learn from ``dataset`` (anything ``load_dataset`` reads) from now on, e.g. after ``load(path)``.
        Observation statistics already in the model are kept.
        """
        self._build_buffer(self._prepare_dataset(dataset), source=dataset)
        if self.normalize_observations and not self._has_observation_statistics():
            self._set_observation_statistics()

    def save_replay_buffer(self, path: str | os.PathLike | io.BufferedIOBase) -> None:
        """
        An offline model's replay buffer is its dataset: write that (``OfflineDataset.save``, ``.npz`` appended when
        missing), for :meth:`load_replay_buffer` or ``load_dataset`` to read back.

        :param path: the output file
        """
        if not isinstance(self.dataset, OfflineDataset):
            raise ValueError(
                f"{type(self).__name__} has no dataset to save (a loaded model holds none until set_dataset or "
                "load(path, dataset=...))."
            )
        if isinstance(path, io.IOBase):
            raise ValueError("save_replay_buffer: pass a file path; the dataset is written as one .npz file.")
        self.dataset.save(path)

    def load_replay_buffer(self, path: str | os.PathLike | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Learn from the dataset at ``path`` from now on: a file of :meth:`save_replay_buffer` (``.npz`` found when
        omitted), or anything ``load_dataset`` reads (an SB3 replay buffer pickle among them); see :meth:`set_dataset`.

        :param path: the file
        :param truncate_last_traj: SB3's option for online buffers; an offline dataset's last episode is already
            closed (a truncation), so it changes nothing
        """
        if isinstance(path, io.IOBase):
            raise ValueError("load_replay_buffer: pass a file path (a .npz dataset or an SB3 replay buffer .pkl).")
        found = os.fspath(path)
        if not os.path.exists(found) and os.path.exists(f"{found}.npz"):
            found = f"{found}.npz"
        self.set_dataset(found)

    def _prepare_dataset(self, dataset: Any) -> OfflineDataset:
        """:return: ``dataset`` loaded, its images in the model's layout, checked against the model's spaces"""
        assert self.observation_space is not None and self.action_space is not None
        dataset = channels_first_dataset(load_dataset(dataset), self.observation_space)
        dataset.check_spaces(self.observation_space, self.action_space)
        return dataset

    def _size_critic_support(self, dataset: OfflineDataset) -> None:
        """
        The ends of a categorical critic's support that ``policy_kwargs`` leaves unset (``v_min`` or ``v_max`` None,
        the default of CRR's policies): the paper's [0, 100] where it holds the values the dataset's rewards imply,
        in the critic's units (``implied_support`` times ``reward_scale``: ``[min(0, r_min), max(0, r_max)] / (1 - γ)``),
        and those values' range where it does not (rewards below 0 or above 1 at γ = 0.99), written into
        ``policy_kwargs``, which the model saves. (Narrowing [0, 100] to small rewards measured within noise of it on
        the benchmark's tasks: ``benchmarks/results/ablations/reward_sized_support/``.)
        """
        unset = [key for key in ("v_min", "v_max") if self.policy_kwargs.get(key) is None]
        if not getattr(self.policy_class, "support_from_rewards", False) or not unset or not 0.0 <= self.gamma < 1.0:
            return  # (γ = 1 bounds no value: a categorical critic's check of the dataset says so)
        need_min, need_max = (value * self.reward_scale for value in implied_support(dataset, self.gamma))
        fits = support_holds(PAPER_SUPPORT[0], PAPER_SUPPORT[1], need_min, need_max)
        for key, paper, implied in zip(("v_min", "v_max"), PAPER_SUPPORT, (need_min, need_max), strict=True):
            if key in unset:
                self.policy_kwargs[key] = paper if fits else implied

    def _build_buffer(self, dataset: OfflineDataset, source: Any) -> None:
        """
        :param dataset: the dataset, prepared (``_prepare_dataset``)
        :param source: what it was loaded from (for its card)
        """
        self._check_dataset(dataset)
        options = getattr(self, "replay_buffer_kwargs", None) or {}  # a loaded model gets them as load()'s keywords
        if self.relabelled_with is not None and options.get("relabel") is None:
            raise ValueError(
                f"replay_buffer_kwargs: this model was trained with goal relabelling by {self.relabelled_with}, which "
                "is not saved with it; pass it again, e.g. load(path, dataset=..., replay_buffer_kwargs=dict("
                "relabel=env.unwrapped.compute_reward, relabel_ratio=0.8)), or set model.replay_buffer_kwargs before "
                "set_dataset, to go on training as before."
            )
        if getattr(self, "relabelled_ratio", None) is not None and options.get("relabel") is not None:
            options = {"relabel_ratio": self.relabelled_ratio, **options}  # the saved ratio, unless given anew
        if options.get("relabel") is not None:  # relabelled rewards are one-step rewards
            for name in ("n_step", "k_step"):
                if getattr(self, name, 1) != 1:
                    raise ValueError(
                        f"{name}={getattr(self, name)}: goal relabelling recomputes one-step rewards only, so a "
                        f"multi-step return would mix in rewards for other goals; use {name}=1 with relabelling, or "
                        "relabel=None."
                    )
        # the model's stream: a new dataset's minibatches go on where the last ones left it
        self.replay_buffer = OfflineReplayBuffer(
            dataset, device=self.device, gamma=self.gamma, generator=self._generator, **check_buffer_options(options)
        )
        self.dataset = dataset
        self.dataset_card = dataset_card(dataset, source)

    def _check_dataset(self, dataset: OfflineDataset) -> None:
        """
        Warn when the values the rewards imply overflow a categorical critic's support (a scalar critic has none).
        A subclass whose critic lives elsewhere overrides this.
        """
        critic = getattr(self.policy, "critic", None)
        if critic is not None and getattr(critic, "distributional", False):
            support = critic.support / self.reward_scale  # in the dataset's reward units
            check_reward_support(dataset, self.gamma, float(support.min()), float(support.max()))

    def _set_observation_statistics(self) -> None:
        assert isinstance(self.dataset, OfflineDataset)
        if isinstance(self.dataset.observations, dict):
            raise ValueError("normalize_observations supports Box observations only; normalise Dict observations yourself.")
        mean, std = observation_statistics(self.dataset)
        self.policy.set_observation_statistics(mean, std)  # type: ignore[operator]

    def _has_observation_statistics(self) -> bool:
        return bool(self.policy.observation_statistics_set())  # type: ignore[operator]

    def _excluded_save_params(self) -> list[str]:
        transient = ["_stats_sum", "_stats_count", "_guard", "_step_norms", "_step_finite", "_parameters"]
        # rebuilt from precision and seed (their states: the resume state)
        transient += ["_amp_dtype", "_matmul_math", "_grad_scaler", "_generator"]
        transient.append("replay_buffer_kwargs")  # may hold a function (relabel); relabelled_with is saved instead
        return [*super()._excluded_save_params(), "dataset", "_last_checkpoint", "_last_finite", *transient]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *(f"{owner}.optimizer" for owner in self.optimizer_owners)], []

    def _scheduled_optimizers(self) -> list[th.optim.Optimizer]:
        """The optimisers whose learning rate follows ``learning_rate`` (all but ``unscheduled_owners``'s)."""
        return [getattr(self, owner).optimizer for owner in self.optimizer_owners if owner not in self.unscheduled_owners]

    def predict(
        self,
        observation: Any,
        state: tuple[Any, ...] | None = None,
        episode_start: Any = None,
        deterministic: bool = False,
        mode: str | None = None,
    ) -> tuple[Any, tuple[Any, ...] | None]:
        """
        SB3's ``predict``; ``deterministic=True`` acts by the policy's ``acting_mode``, ``False`` by its sampling mode,
        and ``mode`` names any acting mode of the policy (``policy.acting_modes``) instead.
        """
        return self.policy.predict(observation, state, episode_start, deterministic, mode=mode)  # type: ignore[call-arg]

    # ------------------------------------------------------------------ offline learning
    def learn(
        self: SelfOfflineAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineAlgorithm:
        """
        Run ``total_timesteps`` gradient steps on the dataset; the env is never stepped.

        :param total_timesteps: gradient steps
        :param callback: SB3 callback(s); ``on_step()`` is called once per gradient step
        :param log_interval: gradient steps between two dumps of the logger (and two divergence checks); None: never
            dump (the divergence checks then run every 1000 steps)
        :param tb_log_name: TensorBoard run name (default: the class name)
        :param reset_num_timesteps: start counting from 0 (else continue: a loaded model resumes where it was saved)
        :param progress_bar: show a tqdm/rich progress bar
        """
        total_timesteps = check_count("total_timesteps", total_timesteps, minimum=0, hint=" (the gradient steps to run)")
        log_interval = check_log_interval(log_interval)
        self._check_settings()
        if self.replay_buffer is None:
            raise ValueError(
                f"{type(self).__name__} has no dataset to learn from. Pass one: {type(self).__name__}(..., dataset=...), "
                f"{type(self).__name__}.load(path, dataset=...) or model.set_dataset(...)."
            )
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        check_interval = log_interval or CHECK_INTERVAL
        callback.on_training_start(locals(), globals())
        try:
            while self.num_timesteps < total_timesteps:
                self.train(gradient_steps=1, batch_size=self.batch_size)
                self.num_timesteps += 1
                self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                if self.num_timesteps % check_interval == 0:
                    self._check_finite()
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval is not None and self.num_timesteps % log_interval == 0:
                    self._dump_logs()
            self._check_finite()
        finally:  # a divergence ends training too: progress bars close, callbacks finish
            callback.on_training_end()
        return self

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's setup of ``learn`` without what concerns rollouts: the env is neither reset nor needed."""
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        # The schedule's position follows the step count, whatever the last learn() left (a resumed run included);
        # learn(0) on a new model runs no step and leaves it at the start.
        if total_timesteps > 0:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
        self._guard.reset(self.num_timesteps)
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        return total_timesteps, self._init_callback(callback, progress_bar)

    def _dump_logs(self) -> None:
        count = int(self._stats_count)  # one device-host copy per log interval
        if count > 0:
            means = (self._stats_sum / count).tolist()
            for name, value in zip(self.stat_names, means):
                if self._logs_stat(name):
                    self.logger.record(f"train/{name}", value)
            self._stats_sum.zero_()
            self._stats_count.zero_()
        self.logger.record("train/n_updates", self._n_updates)
        if self.on_nonfinite == "skip":
            self.logger.record("train/skipped_minibatches", self.skipped_minibatches + int(self._guard.skipped))
        super().dump_logs()

    def _logs_stat(self, name: str) -> bool:
        """Whether the statistic ``name`` means something for this configuration (all do, unless overridden)."""
        return True

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        assert self.replay_buffer is not None
        if not self.policy.training:  # learn() calls train() every step; walking the modules each time costs ~70 µs
            self.policy.set_training_mode(True)
        self._update_learning_rate(self._scheduled_optimizers())
        with fp32_matmul_math(self._matmul_math):  # forward and backward
            for _ in range(gradient_steps):
                self._step_norms, self._step_finite = None, None
                with autocast(self.device, self._amp_dtype):  # the networks' forward; _optimize leaves autocast
                    stats = self._train_step(batch_size)
                self._record_step(stats)
                self._n_updates += 1
                if self._n_updates % self.target_update_interval == 0:
                    self._update_targets()

    def _record_step(self, stats: th.Tensor) -> None:
        """Accumulate the step's statistics for the logger and its health for the guard, on the device."""
        norms = self._step_norms if self._step_norms is not None else stats.new_zeros(len(self.optimizer_owners) + 1)
        values = th.cat([stats, norms.to(stats.dtype)])  # a fresh tensor: the guard keeps it
        if self.on_nonfinite == "skip" and self._step_finite is not None:
            kept = self._step_finite
            self._stats_sum += th.where(kept, stats, th.zeros_like(stats))
            self._stats_count += kept
            self._guard.record(values, skipped=~kept)
        else:
            self._stats_sum += stats
            self._stats_count += 1
            self._guard.record(values)

    def _train_step(self, batch_size: int) -> th.Tensor:
        """One gradient step on a minibatch of ``batch_size``; returns the ``stat_names`` values, on the device."""
        raise NotImplementedError

    def _optimize(self, loss: th.Tensor) -> None:
        """
        One backward pass of ``loss``, then each optimiser's (clipped) step, outside autocast. When ``loss`` sums
        the losses of networks with disjoint parameters (each network's loss treats the others' outputs as
        constants), each network gets exactly the gradient of its own loss, for one walk of the autograd graph. A
        network without gradients (BC without its critic) is not stepped.

        The loss and the gradient norms are checked on the device (see :meth:`_track_health`). With
        ``on_nonfinite="skip"`` a non-finite one leaves parameters and optimiser states as they were: on the device
        for optimisers that take AMP's ``found_inf`` (fused Adam, the policy's default), else with one host
        synchronisation per step. With fp16's gradient scaler the loss is scaled, and the gradients unscaled before
        they are clipped and measured.
        """
        owners = [getattr(self, owner) for owner in self.optimizer_owners]
        for model in owners:
            model.optimizer.zero_grad(set_to_none=True)
        scaler = self._grad_scaler
        with full_precision(self.device):
            (loss if scaler is None else scaler.scale(loss)).backward()
            trained = [model for model in owners if any(p.grad is not None for p in self._parameters_of(model))]
            if scaler is not None:
                self._unscale(trained, loss, scaler)
            # the gradient norms and the loss (a constant inf in a loss has a finite gradient): what the guard checks
            norms = th.cat([self._gradient_norms(owners), loss.detach().float()[None]])
            finite = self._track_health(norms)
            self._step(trained, finite)

    def _parameters_of(self, model: th.nn.Module) -> list[th.nn.Parameter]:
        """``model``'s parameters, listed once: walking the module tree every step costs more than the norm."""
        if id(model) not in self._parameters:
            self._parameters[id(model)] = list(model.parameters())
        return self._parameters[id(model)]

    def _gradient_norms(self, models: list[th.nn.Module]) -> th.Tensor:
        """
        ``(len(models),)`` each network's total gradient norm (0 for one without gradients), each clipped to
        ``max_grad_norm`` when set (the norms before clipping). The same arithmetic as torch's ``clip_grad_norm_``
        (a norm per tensor, then the norm of those), for all networks in one ``_foreach_norm``: torch's helpers sort
        the tensors by device and dtype in Python at every call, which costs more than the norms of small networks.
        """
        grads = [[p.grad for p in self._parameters_of(model) if p.grad is not None] for model in models]
        every = [grad for model_grads in grads for grad in model_grads]
        if not every:
            return th.zeros(len(models), device=self.device)
        per_tensor = th.stack(th._foreach_norm(every))
        norms, start = [], 0
        for model_grads in grads:
            norm = th.linalg.vector_norm(per_tensor[start : start + len(model_grads)])  # 0 for no gradients
            start += len(model_grads)
            if self.max_grad_norm is not None and model_grads:
                th._foreach_mul_(model_grads, th.clamp(self.max_grad_norm / (norm + 1e-6), max=1.0))
            norms.append(norm)
        return th.stack(norms)

    def _unscale(self, trained: list[Any], loss: th.Tensor, scaler: th.amp.GradScaler) -> None:
        """
        The scaler's unscaling, before clipping (so that ``max_grad_norm`` bounds the true gradients). To skip a
        minibatch whose loss is not finite, it is made a non-finite gradient first: the scaler then skips the step
        on the device (and lowers its scale, as after an overflow).
        """
        if self.on_nonfinite == "skip":
            poison = th.where(th.isfinite(loss.detach()), 0.0, float("nan"))
            for model in trained:
                next(p for p in self._parameters_of(model) if p.grad is not None).grad.add_(poison)  # type: ignore[union-attr]
        for model in trained:
            scaler.unscale_(model.optimizer)

    def _track_health(self, norms: th.Tensor) -> th.Tensor | None:
        """
        Keep the step's gradient norms and loss for the guard (``_record_step``).

        With fp16's scaler, a non-finite gradient of a finite loss is an overflow of the scaled gradients: the scaler
        skips that step and lowers its scale (dynamic loss scaling, Micikevicius et al. 2018), so it is no
        divergence; the guard then checks the loss (and, at each check, the parameters).

        :param norms: ``(n_owners + 1,)`` each network's gradient norm, then the loss
        :return: with ``on_nonfinite="skip"``, whether the step is finite (on the device); otherwise None
        """
        if self._grad_scaler is not None:
            grads = norms[:-1]
            norms = th.cat([th.where(th.isfinite(grads), grads, th.zeros_like(grads)), norms[-1:]])
        self._step_norms = norms if self._step_norms is None else th.maximum(self._step_norms, norms)
        if self.on_nonfinite != "skip":
            return None
        finite = th.isfinite(norms).all()
        self._step_finite = finite if self._step_finite is None else self._step_finite & finite
        return finite

    def _step(self, trained: list[Any], finite: th.Tensor | None) -> None:
        """Each trained network's optimiser step: skipped where ``finite`` is false (None: never skipped)."""
        scaler = self._grad_scaler
        if scaler is not None:  # skips a step with non-finite gradients (on the device for fused Adam)
            for model in trained:
                scaler.step(model.optimizer)
            scaler.update()
        elif finite is None:  # the guard reads the norms with the statistics (_record_step)
            for model in trained:
                model.optimizer.step()
        elif all(getattr(model.optimizer, "_step_supports_amp_scaling", False) for model in trained):
            found_inf = (~finite).float()
            for model in trained:
                model.optimizer.found_inf = found_inf  # read by the fused step, as with AMP's GradScaler
                model.optimizer.step()
                del model.optimizer.found_inf
        elif bool(finite):
            for model in trained:
                model.optimizer.step()

    @th.no_grad()
    def _check_finite(self) -> None:
        """
        Raise ``DivergenceError`` when a step since the last check was not finite, a parameter is not finite, or
        every minibatch since the last check was skipped. One host synchronisation.
        """
        first = self._guard.first_nonfinite()
        parameters = list(self.policy.parameters())
        params_ok = bool(th.stack([th.isfinite(p).all() for p in parameters]).all()) if parameters else True
        count, skipped = int(self._guard.count), int(self._guard.skipped)
        if first is None and params_ok and (skipped == 0 or skipped < count):
            self.skipped_minibatches += skipped
            count_logged = int(self._stats_count)
            if count_logged > 0:
                self._last_finite = (self.num_timesteps, dict(zip(self.stat_names, (self._stats_sum / count_logged).tolist())))
            self._guard.reset(self.num_timesteps)
            return
        if first is not None:
            step, values = first
            problem = f"at gradient step {step}: non-finite {describe_values(values, nonfinite_only=True)}"
        elif not params_ok:
            bad = [name for name, p in self.policy.named_parameters() if not th.isfinite(p).all()]
            problem = f"by gradient step {self.num_timesteps}: non-finite parameters {bad[:5]}"
        else:
            problem = f"up to gradient step {self.num_timesteps}: all {count} minibatches since the last check were skipped"
        raise DivergenceError(self._divergence_message(problem))

    def _divergence_message(self, problem: str) -> str:
        name = type(self).__name__
        if self._last_finite is not None:
            step, means = self._last_finite
            last = f"Last finite statistics (logged means up to step {step}): {describe_values(means)}."
        else:
            last = "No finite statistics were checked before."
        if self._last_checkpoint is not None:
            checkpoint = (
                f"Last good checkpoint: {self._last_checkpoint} (resume with {name}.load(path, dataset=...) and "
                "learn(n, reset_num_timesteps=False))."
            )
        else:
            checkpoint = "No checkpoint was saved (CheckpointCallback saves some)."
        skip = (
            "" if self.on_nonfinite == "skip" else ", or on_nonfinite='skip' to skip such minibatches"
        )  # with skip on, every minibatch of the interval was skipped: skipping is no fix
        return (
            f"{name}: training diverged {problem}. {last} {checkpoint} Fixes: a lower learning_rate, max_grad_norm "
            f"(e.g. 40), rewards within the critic's support (reward_scale, v_min/v_max){skip}."
        )

    @th.no_grad()
    def _update_targets(self) -> None:
        """Copy (tau = 1) or mix (tau < 1) the online networks into their targets."""
        for online, target in self.target_pairs:
            polyak_update(getattr(self.policy, online).parameters(), getattr(self.policy, target).parameters(), self.tau)

    # ------------------------------------------------------------------ saving and loading
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``, with what an exact resume needs (the random states of sampling and of the policy), written
        atomically (a temporary file, then a rename: an interrupted save leaves the previous file intact). A model
        that diverged is not saved: ``DivergenceError``.

        :param path: the file (``.zip`` is appended when it has no suffix, as SB3 does) or a file object
        :param exclude: attributes not to save, beyond the default ones
        :param include: attributes to save although excluded by default
        """
        self._check_finite()
        state = capture_rng_states(self.device, self._generator)
        state.update(stats_sum=self._stats_sum.cpu(), stats_count=int(self._stats_count))
        state.update(grad_scaler=None if self._grad_scaler is None else self._grad_scaler.state_dict())
        self._resume_state = state
        try:
            if isinstance(path, io.IOBase):
                super().save(path, exclude, include)
                return
            final = model_file_name(path)
            with atomic_path(final) as temporary:
                super().save(temporary, exclude, include)
            self._last_checkpoint = str(final)
        finally:
            del self._resume_state

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfOfflineAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfOfflineAlgorithm:
        """
        SB3's ``load``; a truncated or corrupt file is a clear ``ValueError``. Pass ``dataset=...`` to go on training:
        ``learn(n, reset_num_timesteps=False)`` then resumes exactly where the saved run was. For that exact resume,
        loading restores the global random states (torch's, NumPy's, Python's) the model was saved with: seed after
        loading (``th.manual_seed``) to give stochastic or CWP acting draws of your own.

        :param path: the saved model (``.zip``)
        :param env: the env for evaluation (optional)
        :param device: where to load it
        :param custom_objects: see SB3
        :param print_system_info: see SB3
        :param force_reset: see SB3
        :param kwargs: attributes to set, e.g. ``dataset=...`` or ``acting_mode=...``
        """
        if not isinstance(path, io.IOBase):
            path = check_model_file(path)
            _check_saved_algorithm(path, cls)
        # SB3 writes the keywords into the instance's __dict__, which a property (acting_mode) never reads: set those
        settable = {name: kwargs.pop(name) for name in list(kwargs) if isinstance(getattr(cls, name, None), property)}
        for name in settable:
            if getattr(cls, name).fset is None:
                raise ValueError(f"load: {name} is read-only on {cls.__name__}; it cannot be set when loading.")
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        for name, value in settable.items():
            setattr(model, name, value)
        if not isinstance(path, io.IOBase):
            model._last_checkpoint = str(path)
        return model


def check_log_interval(log_interval: Any) -> int | None:
    """:return: ``log_interval`` as an int (or None); :raise ValueError: neither None nor a whole number of steps >= 1."""
    if log_interval is None:
        return None
    if not is_count(log_interval):
        raise ValueError(
            f"log_interval must be a number of gradient steps >= 1, or None to never dump the logger; got {log_interval!r}"
        )
    return int(log_interval)


BUFFER_OPTIONS = ("relabel", "relabel_ratio")


def check_buffer_options(options: dict[str, Any] | None) -> dict[str, Any]:
    """:return: a copy of ``replay_buffer_kwargs``; :raise ValueError: for a key the buffer does not take from the user."""
    options = dict(options or {})
    if options.get("relabel") is not None and not callable(options["relabel"]):
        raise ValueError(
            f"replay_buffer_kwargs: relabel must be a function, compute_reward(achieved_goal, desired_goal, info) "
            f"(e.g. env.unwrapped.compute_reward), got {options['relabel']!r}"
        )
    if "relabel_ratio" in options and options.get("relabel") is None:
        raise ValueError(
            "replay_buffer_kwargs: relabel_ratio without relabel relabels nothing; pass relabel=... (the env's "
            "compute_reward) as well, or drop relabel_ratio."
        )
    unknown = sorted(set(options) - set(BUFFER_OPTIONS))
    if unknown:
        raise ValueError(
            f"replay_buffer_kwargs: {unknown} are not options of the offline replay buffer; it takes {list(BUFFER_OPTIONS)} "
            "(its device, gamma, seed and random stream are the algorithm's, and n-step returns are the algorithm's "
            "own keyword where it has one)."
        )
    return options


def check_model_file(path: str | os.PathLike) -> pathlib.Path:
    """
    The model file at ``path`` (or ``path.zip``, as SB3 looks it up), checked complete: every member's checksum.

    :param path: the saved model
    :return: the path that exists
    :raises FileNotFoundError: no such file
    :raises ValueError: the file is truncated, corrupt, or not a saved model
    """
    found = _model_path(path)
    try:
        with zipfile.ZipFile(found) as archive:
            broken = archive.testzip()
            names = set(archive.namelist())
    except (zipfile.BadZipFile, EOFError, OSError, zlib.error, ValueError) as error:
        broken, names = f"({type(error).__name__}: {error})", set()
    if broken is not None or not {"data", "policy.pth"} <= names:
        problem = f"member {broken} is damaged" if broken is not None else f"it lacks {sorted({'data', 'policy.pth'} - names)}"
        raise ValueError(
            f"{found}: not a readable saved model ({problem}); the file is truncated or corrupt (an interrupted copy?) "
            "or not written by model.save(). Load an earlier checkpoint or save the model again."
        )
    return found


def model_file_name(path: str | os.PathLike) -> pathlib.Path:
    """:return: the file ``save(path)`` writes: ``path``, with ``.zip`` appended when it has no suffix (as SB3 does)"""
    path = pathlib.Path(path)
    return path.with_name(path.name + ".zip") if path.suffix == "" else path


def _model_path(path: str | os.PathLike) -> pathlib.Path:
    """:return: ``path``, or ``path.zip`` where only that exists (as SB3 looks it up); :raises FileNotFoundError: neither"""
    found = pathlib.Path(path)
    if not found.exists() and pathlib.Path(f"{found}.zip").exists():
        found = pathlib.Path(f"{found}.zip")
    if not found.is_file():
        raise FileNotFoundError(f"{path}: no such model file; pass the .zip written by model.save() or a checkpoint.")
    return found


def load_model(path: str | os.PathLike, device: th.device | str = "auto", **kwargs: Any) -> OfflineAlgorithm:
    """
    Load a model saved by any of this package's algorithms (``CRR``, ``D4PG``, ``BCQ``, ``ABM``) as the class its
    file names; a file saved before the class was recorded loads as ``CRR``.

    :param path: the saved model (``.zip``)
    :param device: where to load it
    :param kwargs: as the class's ``load`` takes them
    """
    import sb3_crr  # every algorithm of the package defined, so that the name the file holds resolves

    path = _model_path(path)  # the class's load checks the file whole
    return (saved_algorithm(path) or sb3_crr.CRR).load(path, device=device, **kwargs)


def saved_algorithm(path: pathlib.Path) -> type[OfflineAlgorithm] | None:
    """:return: this package's algorithm that a saved model names, or None (an older file, or not one SB3 can read)"""
    try:
        with zipfile.ZipFile(path) as archive:
            saved = json.loads(archive.read("data")).get("algorithm_name")
    except (zipfile.BadZipFile, EOFError, OSError, zlib.error, ValueError, AttributeError, KeyError):
        return None  # not a readable zip of a JSON dict: check_model_file or SB3's own load says what is wrong
    return next((algorithm for algorithm in _subclasses(OfflineAlgorithm) if algorithm.__name__ == saved), None)


def _check_saved_algorithm(path: pathlib.Path, cls: type) -> None:
    """:raise ValueError: ``path`` holds another of this package's algorithms than ``cls`` (or a subclass of it) loads."""
    saved = saved_algorithm(path)
    if saved is not None and not issubclass(cls, saved):
        raise ValueError(
            f"{path} holds a {saved.__name__} model, which {cls.__name__}.load cannot read; "
            f"load it with sb3_crr.{saved.__name__}.load."
        )


def _subclasses(cls: type[OfflineAlgorithm]) -> list[type[OfflineAlgorithm]]:
    """:return: every subclass of ``cls``, at any depth"""
    found: list[type[OfflineAlgorithm]] = []
    direct: list[type[OfflineAlgorithm]] = cls.__subclasses__()
    for sub in direct:
        found += [sub, *_subclasses(sub)]
    return found


def _resolve_env_and_dataset(env: GymEnv | str | None, dataset: Any, flatten: bool = True) -> tuple[GymEnv | None, Any]:
    """
    The env (made from its id, flat or with Dicts kept) and the dataset (loaded; the embedded one when none is given
    and the env has one). With no env, the dataset is loaded now and its own env is made when its metadata names one.
    """
    env_id = env if isinstance(env, str) else getattr(getattr(env, "spec", None), "id", None)
    if isinstance(env, str):
        env = make_env(env, flatten=flatten)
    if dataset is None:
        if env is None:
            raise ValueError("an offline algorithm needs an env or a dataset; pass dataset=... (the env is then optional).")
        dataset = _default_dataset(env_id or _env_id_of(env))
    if env is None:
        dataset = load_dataset(dataset)
        try:
            env = env_for_dataset(dataset)
        except (gym.error.Error, ImportError) as error:  # training needs no simulator: go on with the data's spaces
            warnings.warn(f"the dataset's env could not be made ({error}); training from the dataset's spaces alone.")
    return env, dataset


def _takes_dicts(policy: Any) -> bool:
    """:return: whether ``policy`` reads Dict observations (then an env id keeps them for it), recurrent or not."""
    if isinstance(policy, str):
        return policy in ("MultiInputPolicy", "MultiInputLstmPolicy")
    return isinstance(policy, type) and issubclass(policy, MultiInputPolicy | MultiInputLstmPolicy)


def _env_id_of(env: Any) -> str | None:
    if env is None:
        return None
    if isinstance(env, gym.Env):
        return getattr(env.spec, "id", None)
    try:
        spec = env.get_attr("spec")[0]
    except (AttributeError, IndexError):
        return None
    return getattr(spec, "id", None)


def _default_dataset(env_id: str | None) -> OfflineDataset:
    if env_id is None or embedded_dataset_path(env_id) is None:
        raise ValueError(
            f"an offline algorithm learns from a dataset and none was given for env {env_id!r}. Pass one with "
            "dataset=...: an OfflineDataset, a .npz/.hdf5 path, an SB3 replay buffer or a Minari id. "
            "Make one with `python -m sb3_crr collect --env <id> --out <path>`. The package embeds a dataset only "
            "for dm_control/cartpole-swingup-v0."
        )
    return load_embedded(env_id)


def channels_first_space(space: spaces.Space) -> spaces.Space:
    """The space as SB3 sees an image env through ``VecTransposeImage``: channel-last image spaces become CHW."""
    if isinstance(space, spaces.Dict):
        return spaces.Dict({key: channels_first_space(sub) for key, sub in space.spaces.items()})
    if is_image_space(space, check_channels=True) and not is_image_space_channels_first(space):  # type: ignore[arg-type]
        return VecTransposeImage.transpose_space(space)  # type: ignore[arg-type]
    return space


def channels_first_dataset(dataset: OfflineDataset, observation_space: spaces.Space) -> OfflineDataset:
    """
    SB3 wraps image envs in ``VecTransposeImage`` (HWC → CHW); give channel-last image data the same layout, once.
    """

    def transpose(array: np.ndarray, space: spaces.Space) -> np.ndarray:
        if is_image_space(space, check_channels=True) and array.shape[1:] == (*space.shape[1:], space.shape[0]):
            if file_region(array) is not None:
                warnings.warn(
                    f"the memory-mapped image observations {array.shape} are channel-last: transposing them to "
                    f"channel-first reads all {array.nbytes / 2**30:.2f} GiB into memory, and training no longer reads "
                    "them from the file. To keep a large dataset in its file, save it once channel-first: "
                    "dataclasses.replace(dataset, observations=np.moveaxis(dataset.observations, -1, 1), "
                    "observation_space=model.observation_space).save(path, compress=False).",
                    stacklevel=5,
                )
            return np.ascontiguousarray(np.moveaxis(array, -1, 1))
        return array

    observations = dataset.observations
    if isinstance(observations, dict) and isinstance(observation_space, spaces.Dict):
        spaces_of = observation_space.spaces  # a key the space lacks: check_spaces names it next
        changed: Any = {
            key: transpose(value, spaces_of[key]) if key in spaces_of else value for key, value in observations.items()
        }
        if all(changed[key] is observations[key] for key in changed):
            return dataset
    elif isinstance(observations, np.ndarray):
        changed = transpose(observations, observation_space)
        if changed is observations:
            return dataset
    else:
        return dataset
    return dataclasses.replace(dataset, observations=changed, observation_space=observation_space)
