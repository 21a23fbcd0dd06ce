"""Evaluating a CRR policy in its env, and the paper's evaluation protocol (appendix A.2)."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from sb3_crr.acting import check_acting_mode
from sb3_crr.datasets.dataset import SUCCESS_KEYS
from sb3_crr.envs import env_for_dataset, make_env
from sb3_crr.settings import is_count


@dataclasses.dataclass
class EvaluationResult:
    """
    Per-episode returns, lengths and successes of one evaluation.

    :param returns: ``(n,)`` undiscounted return of each episode
    :param lengths: ``(n,)`` steps of each episode
    :param successes: ``(n,)`` bool, the env reported success (``info["success"]`` or ``info["is_success"]``) at
        the episode's last step; None when the env reports no success
    :param reference_scores: D4RL's reference returns ``(random, expert)`` for the normalised score, or None
    """

    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray | None = None
    reference_scores: tuple[float, float] | None = None

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float | None:
        """The fraction of episodes that ended in success, or None when the env reports no success."""
        return None if self.successes is None else float(np.mean(self.successes))

    @property
    def normalized_score(self) -> float | None:
        """D4RL's normalised score of the mean return (0: the random policy, 100: the expert), or None."""
        if self.reference_scores is None:
            return None
        return float(np.mean(normalized_score(self.returns, *self.reference_scores)))

    def summary(self) -> str:
        """One line: return ± std, then the success rate and the normalised score where there are ones."""
        text = f"return {self.mean:.1f} ± {self.std:.1f} over {len(self.returns)} episodes"
        if self.success_rate is not None:
            text += f", success rate {self.success_rate:.2f}"
        if self.normalized_score is not None:
            text += f", normalised score {self.normalized_score:.1f}"
        return text


def normalized_score(returns: np.ndarray | float, ref_min_score: float, ref_max_score: float) -> np.ndarray:
    """
    D4RL's normalised score, 100 · (return − ref_min) / (ref_max − ref_min) (Fu et al. 2020; Minari's
    ``get_normalized_score`` without the factor 100).

    :param returns: episode returns
    :param ref_min_score: the random policy's mean return
    :param ref_max_score: the expert's mean return
    """
    if ref_max_score == ref_min_score:
        raise ValueError(f"reference scores: ref_max_score equals ref_min_score ({ref_min_score}); no scale to normalise by.")
    return 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min_score) / (ref_max_score - ref_min_score)


def reference_scores(dataset: Any) -> tuple[float, float] | None:
    """:return: a dataset's ``(ref_min_score, ref_max_score)`` from its metadata (Minari's D4RL datasets), or None."""
    metadata = getattr(dataset, "metadata", None) or {}
    low, high = metadata.get("ref_min_score"), metadata.get("ref_max_score")
    return None if low is None or high is None else (float(low), float(high))


@dataclasses.dataclass(frozen=True)
class Protocol:
    """
    The evaluation protocol of appendix A.2: a snapshot every ``snapshot_interval`` learner steps, each run for
    ``n_episodes``; a seed's score is its best snapshot's mean return; report mean ± std over ``n_seeds`` seeds.
    """

    snapshot_interval: int = 50_000
    n_episodes: int = 300
    n_seeds: int = 3


PROTOCOLS = {"paper": Protocol()}


def make_eval_env(
    env: str | Callable[[], gym.Env],
    n_envs: int = 1,
    subprocess: bool = False,
    seed: int | None = None,
    flatten: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    :param env: gymnasium id (built by ``make_env``), or a function that makes the env
    :param n_envs: parallel envs
    :param subprocess: one process per env (``SubprocVecEnv``) instead of sequential envs in this process
    :param seed: seed of the envs
    :param flatten: an id's observations as one flat float32 vector; False keeps Dicts (``MultiInputPolicy``)
    :param env_kwargs: keyword arguments of ``make_env`` for an id (a dataset card's ``env_kwargs``: the env it was
        logged on)
    """
    kwargs = dict(env_kwargs or {})
    make = (lambda: make_env(env, flatten=flatten, **kwargs)) if isinstance(env, str) else env
    return make_vec_env(make, n_envs=n_envs, seed=seed, vec_env_cls=SubprocVecEnv if subprocess else DummyVecEnv)


class _ActingIn:
    """What ``evaluate_policy`` calls: the model's ``predict`` in one acting mode, whatever it is asked."""

    def __init__(self, model: Any, mode: str) -> None:
        self.model = model
        self.mode = mode

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> Any:
        return self.model.predict(observation, state, episode_start, mode=self.mode)


def evaluate(
    model: Any,
    env: VecEnv | gym.Env | str | None = None,
    n_episodes: int = 10,
    mode: str | None = None,
    ref_scores: tuple[float, float] | None = None,
    seed: int | None = None,
) -> EvaluationResult:
    """
    Run ``n_episodes`` episodes and return their returns, lengths and, where the env reports it, successes.

    :param model: a trained CRR, or any model whose ``predict`` takes ``mode=`` (one of ``ACTING_MODES``)
    :param env: a VecEnv, an env, an env id (Dict observations kept when the model reads Dicts), or None: the
        evaluation env of the model's dataset (``env_for_dataset(model.dataset, eval_env=True)``), else the env the
        model was given (``model.get_env()``, e.g. by ``load(path, env=...)``), else a new env of ``model.env_id``
    :param n_episodes: episodes in all (spread over the VecEnv's envs)
    :param mode: the acting mode (see ``sb3_crr.acting.ACTING_MODES``); None: the model's own ``acting_mode``
    :param ref_scores: ``(ref_min_score, ref_max_score)`` for the normalised score; by default the model's dataset's
        (Minari's D4RL datasets carry them), if any
    :param seed: seed of the policy's own random draws while acting (the noise-on and CWP modes; the env's episodes
        follow from the env's seed): they come from torch's random stream reseeded to ``seed`` inside a fork that
        gives the caller's stream back unchanged, so the same model, env state and seed give the same returns
        whatever ran before. An env made here (from an id, or the dataset's), or the model's own env when given
        none, is seeded with it too. None: torch's stream as it stands, as SB3's ``predict`` draws, and an env made
        here unseeded
    """
    if not is_count(n_episodes):
        raise ValueError(f"n_episodes must be a whole number of episodes >= 1, got {n_episodes!r}")
    n_episodes = int(n_episodes)
    if env is None:
        env = _default_eval_env(model, seed)
    if isinstance(env, str):
        env = make_eval_env(env, seed=seed, flatten=not isinstance(model.observation_space, spaces.Dict))
    check_env_fits(model, env)
    actor = model if mode is None else _ActingIn(model, check_acting_mode(mode))
    recorder = _SuccessRecorder()
    with acting_draws(model, seed):
        returns, lengths = evaluate_policy(
            actor, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True, callback=recorder
        )
    episode_returns = np.asarray(returns, dtype=np.float64)
    return EvaluationResult(
        episode_returns,
        np.asarray(lengths, dtype=np.int64),
        recorder.successes(len(episode_returns)),
        ref_scores if ref_scores is not None else reference_scores(getattr(model, "dataset", None)),
    )


@contextlib.contextmanager
def acting_draws(model: Any, seed: int | None) -> Iterator[None]:
    """
    Inside: torch's random stream (on the CPU and, for a model on a GPU, on its device) reseeded to ``seed``; after:
    the caller's stream as it was. ``seed=None`` leaves the stream alone.

    :param model: the model that acts (its ``device``, if it has one, says which GPU stream to fork)
    :param seed: the seed of the draws inside
    """
    if seed is None:
        yield
        return
    device = th.device(getattr(model, "device", "cpu"))
    if device.type not in ("cpu", "cuda"):
        raise ValueError(
            f"seed: the acting draws of a model on {device.type!r} cannot be seeded here (CPU and CUDA only); "
            "evaluate with seed=None, or move the model to the CPU"
        )
    cuda = [device.index if device.index is not None else th.cuda.current_device()] if device.type == "cuda" else []
    with th.random.fork_rng(devices=cuda):
        th.default_generator.manual_seed(seed)
        for index in cuda:
            th.cuda.default_generators[index].manual_seed(seed)
        yield


def _default_eval_env(model: Any, seed: int | None) -> VecEnv | str:
    """The env ``evaluate`` runs in when given none (see its ``env``)."""
    dataset = getattr(model, "dataset", None)
    env = env_for_dataset(dataset, eval_env=True) if dataset is not None else None
    if env is not None:
        return make_eval_env(lambda: env, seed=seed)
    given = model.get_env() if hasattr(model, "get_env") else None
    if given is not None:
        if seed is not None:
            given.seed(seed)  # its next reset starts from the seed, as an env made here does
        return given
    if getattr(model, "env_id", None) is not None:
        return model.env_id
    raise ValueError(
        "env: None, and the model has no env, no dataset that names one and no env id; pass env=<id, env or VecEnv>."
    )


def _fits(got: spaces.Space, expected: spaces.Space) -> bool:
    """
    Whether observations or actions of space ``got`` can feed a policy of space ``expected``, as SB3's ``predict``
    takes them: the same Box shape, or an image's channel-last shape where the policy's is channel-first (any number
    of channels: stacked frames too); the same Discrete size; the same Dict keys, each fitting. Bounds may differ.
    """
    if isinstance(expected, spaces.Dict):
        return (
            isinstance(got, spaces.Dict)
            and set(got.spaces) == set(expected.spaces)
            and all(_fits(got[key], expected[key]) for key in expected.spaces)
        )
    if isinstance(expected, spaces.Discrete):
        return isinstance(got, spaces.Discrete) and int(got.n) == int(expected.n)
    if not isinstance(got, spaces.Box) or not isinstance(expected, spaces.Box):
        return type(got) is type(expected) and got.shape == expected.shape
    if got.shape == expected.shape:
        return True
    transposed = (got.shape[-1], *got.shape[:-1]) if len(got.shape) == 3 else None  # HWC → CHW, as VecTransposeImage
    return transposed == expected.shape and is_image_space(got, check_channels=False)


def check_env_fits(model: Any, env: gym.Env | VecEnv) -> None:
    """
    :raise ValueError: ``env``'s observations or actions do not have the shapes of ``model``'s spaces (bounds may
        differ: a model trained from data alone has the data's)
    """
    for kind in ("observation", "action"):
        expected, got = getattr(model, f"{kind}_space", None), getattr(env, f"{kind}_space", None)
        if expected is None or got is None:
            continue
        if not _fits(got, expected):
            named = getattr(model, "env_id", None)
            raise ValueError(
                f"env: its {kind} space {got} does not fit the model's {expected}; evaluate in the env the model was "
                f"trained for{f' ({named})' if named else ''}, or one with the same spaces."
            )


class _SuccessRecorder:
    """``evaluate_policy``'s callback: the success reported at each episode's last step, in the order of the returns."""

    def __init__(self) -> None:
        self.values: list[bool] = []

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        info = locals_["info"]
        if not locals_["done"] or (locals_["is_monitor_wrapped"] and "episode" not in info):
            return  # not an episode's end as evaluate_policy counts them (Monitor: only its "episode" info)
        for key in SUCCESS_KEYS:
            if key in info:
                self.values.append(bool(info[key]))
                return

    def successes(self, n_episodes: int) -> np.ndarray | None:
        if not self.values:
            return None
        if len(self.values) != n_episodes:
            raise ValueError(
                f"info: the env reported success ({' or '.join(SUCCESS_KEYS)}) at the end of {len(self.values)} of "
                f"{n_episodes} episodes; an env reports it at every episode's end or never."
            )
        return np.asarray(self.values, dtype=bool)


class SnapshotEvaluation(BaseCallback):
    """
    The protocol's snapshots during ``learn``: every ``snapshot_interval`` gradient steps, evaluate for
    ``n_episodes`` and record the returns (and the success rate and normalised score, logged as
    ``eval/success_rate`` and ``eval/normalized_score`` where there are ones); ``on_snapshot(step, result)`` is
    called after each one.

    :param eval_env: the env to evaluate in (an id is built when training starts, with the model's observation layout)
    :param snapshot_interval: gradient steps between snapshots
    :param n_episodes: episodes per snapshot
    :param mode: acting mode (see ``sb3_crr.acting.ACTING_MODES``); None: the model's own
    :param on_snapshot: called with the step and its ``EvaluationResult``
    :param seed: seed of the policy's draws while acting (see ``evaluate``): a snapshot at step ``t`` draws from
        ``seed + t``, so its returns do not depend on the snapshots before it; None: torch's stream as it stands
    """

    def __init__(
        self,
        eval_env: VecEnv | gym.Env | str,
        snapshot_interval: int = Protocol.snapshot_interval,
        n_episodes: int = Protocol.n_episodes,
        mode: str | None = None,
        on_snapshot: Callable[[int, EvaluationResult], None] | None = None,
        verbose: int = 0,
        seed: int | None = None,
    ) -> None:
        super().__init__(verbose)
        self.eval_env = eval_env
        self.snapshot_interval = snapshot_interval
        self.n_episodes = n_episodes
        self.mode = mode
        self.on_snapshot = on_snapshot
        self.seed = seed
        self.snapshots: list[tuple[int, EvaluationResult]] = []

    def _init_callback(self) -> None:
        if isinstance(self.eval_env, str):
            self.eval_env = make_eval_env(self.eval_env, flatten=not isinstance(self.model.observation_space, spaces.Dict))

    def _on_step(self) -> bool:
        if self.num_timesteps % self.snapshot_interval == 0:
            seed = None if self.seed is None else self.seed + self.num_timesteps
            result = evaluate(self.model, self.eval_env, self.n_episodes, self.mode, seed=seed)
            self.snapshots.append((self.num_timesteps, result))
            self.logger.record("eval/protocol_mean_return", result.mean)
            if result.success_rate is not None:
                self.logger.record("eval/success_rate", result.success_rate)
            if result.normalized_score is not None:
                self.logger.record("eval/normalized_score", result.normalized_score)
            if self.on_snapshot is not None:
                self.on_snapshot(self.num_timesteps, result)
            if self.verbose:
                print(f"snapshot at {self.num_timesteps} steps: {result.summary()}")
        return True

    @property
    def score(self) -> float:
        """The seed's score: the best snapshot's mean return (A.2)."""
        return seed_score([result.mean for _, result in self.snapshots])


def seed_score(snapshot_means: list[float] | np.ndarray) -> float:
    """A seed's score under A.2: the mean return of its best snapshot."""
    if len(snapshot_means) == 0:
        raise ValueError("no snapshot was evaluated: train for at least one snapshot_interval")
    return float(np.max(snapshot_means))


def aggregate_seeds(seed_scores: list[float] | np.ndarray) -> tuple[float, float]:
    """Mean over seeds ± standard deviation of the seed scores (A.2; population std, as numpy's default)."""
    scores = np.asarray(seed_scores, dtype=np.float64)
    if scores.size == 0:
        raise ValueError("no seed scores to aggregate")
    return float(scores.mean()), float(scores.std())
