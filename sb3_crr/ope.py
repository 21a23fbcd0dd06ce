"""
Off-policy evaluation from a dataset alone: a validation split by episode, dataset metrics of a model (logged
during ``learn`` by :class:`DatasetMetricsCallback`), and Fitted Q Evaluation (:class:`FQE`).

Values are in the dataset's reward units (a model's ``reward_scale`` divided out) and discounted: an estimate of
E[Σ_t γ^t r_t], not the undiscounted episode return that an evaluation in the env reports.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor
from stable_baselines3.common.utils import get_device, obs_as_tensor, set_random_seed

from sb3_crr import losses
from sb3_crr.buffers import OfflineReplayBuffer
from sb3_crr.datasets import OfflineDataset, implied_support, load_dataset, observation_statistics
from sb3_crr.datasets.dataset import ObsArray
from sb3_crr.datasets.mapped import file_region
from sb3_crr.encoders import PixelEncoder
from sb3_crr.offline import channels_first_dataset, channels_first_space, resolve_normalization
from sb3_crr.policies import DistributionalCritic
from sb3_crr.resume import sampler_seed
from sb3_crr.settings import check_count, check_real

SPLIT_BY = ("episode",)
#: The dataset metrics of :func:`dataset_metrics`, logged as ``ope/<name>``.
METRICS = ("td_error", "initial_state_value", "average_value", "action_difference")

Actor = Callable[[ObsArray], np.ndarray]
QFunction = Callable[[ObsArray, np.ndarray], np.ndarray]


def split_dataset(
    dataset: Any, validation_fraction: float, by: str = "episode", seed: int = 0
) -> tuple[OfflineDataset, OfflineDataset]:
    """
    Split a dataset into training and validation datasets of whole episodes, drawn at random.

    :param dataset: an ``OfflineDataset`` or anything ``sb3_crr.datasets.load_dataset`` reads
    :param validation_fraction: the share of the episodes that go to validation, rounded to whole episodes
    :param by: ``"episode"`` (the only unit: a transition's next observation stays in its own side)
    :param seed: the same seed gives the same split
    :return: ``(train, validation)``, each with its episodes in their original order; in memory, also for a
        memory-mapped dataset (a warning says so and how to keep the sides in files)
    """
    if by not in SPLIT_BY:
        raise ValueError(f"by: {by!r} is not a unit of splitting; use one of {SPLIT_BY}.")
    dataset = load_dataset(dataset)
    arrays = list(dataset.observations.values()) if isinstance(dataset.observations, dict) else [dataset.observations]
    if any(file_region(array) is not None for array in [*arrays, dataset.actions]):
        warnings.warn(
            "split_dataset: the dataset is memory-mapped, and its two sides are copies in memory (episodes picked "
            "at random are not one region of the file). To keep them in files, save each side once "
            "(side.save(path, compress=False)) and load it with load_dataset(path, mmap=True).",
            stacklevel=2,
        )
    n_episodes = dataset.n_episodes
    if not 0.0 < validation_fraction < 1.0:
        raise ValueError(f"validation_fraction: {validation_fraction} must lie strictly between 0 and 1.")
    n_validation = int(np.floor(validation_fraction * n_episodes + 0.5))  # half up: the bounds the message gives
    if not 0 < n_validation < n_episodes:
        side = "validation" if n_validation == 0 else "training"
        raise ValueError(
            f"validation_fraction: {validation_fraction} of {n_episodes} episodes leaves the {side} side empty "
            f"({n_validation} validation episodes); choose a fraction in [{0.5 / n_episodes:.3g}, "
            f"{1 - 0.5 / n_episodes:.3g}) or a dataset with more episodes."
        )
    order = np.random.default_rng(seed).permutation(n_episodes)
    validation = np.sort(order[:n_validation])
    train = np.sort(order[n_validation:])
    return dataset.select_episodes(train), dataset.select_episodes(validation)


# ---------------------------------------------------------------------- the pieces: actors, Q functions, batches
def as_actor(policy: Any, deterministic: bool = True, mode: str | None = None) -> Actor:
    """
    :param policy: an SB3 model or policy (anything with ``predict(obs, deterministic=...)``), or a function from a
        batch of observations to a batch of actions
    :param deterministic: passed to ``predict``
    :param mode: an acting mode of this package's models (``predict(obs, mode=...)``), instead of ``deterministic``
    :return: a function from a batch of observations to a ``(B, *action_shape)`` array of actions
    """
    if mode is not None and not hasattr(policy, "predict"):
        raise ValueError(f"mode={mode!r}: a function of observations has no acting modes; pass the model instead.")
    acting = {"deterministic": deterministic} if mode is None else {"mode": mode}
    if hasattr(policy, "predict"):

        def act(obs: ObsArray) -> np.ndarray:
            actions, state = policy.predict(obs, **acting)
            if state is not None:
                raise ValueError(
                    f"policy: a {type(policy).__name__} with a recurrent policy acts from its memory of the episode, "
                    "and the offline evaluation tools act on each observation alone; they would score a memoryless "
                    "policy. Evaluate a recurrent policy in its env (sb3_crr.evaluation.evaluate)."
                )
            return np.asarray(actions)

        return act
    if callable(policy):
        return lambda obs: np.asarray(policy(obs))
    raise TypeError(f"policy: a {type(policy).__name__} is neither an SB3 model/policy nor a function of observations.")


def check_fits(dataset: Any, model: Any) -> None:
    """
    :param dataset: an ``OfflineDataset``
    :param model: an SB3 model or policy, or a function (nothing to check)
    :raise ValueError: the dataset's actions or observations have another shape than ``model``'s spaces (image
        observations may be channel-last where the model's space is channel-first: its ``predict`` transposes them)
    """
    model_actions = getattr(model, "action_space", None)
    if isinstance(model_actions, spaces.Box) and dataset.actions.shape[1:] != model_actions.shape:
        raise ValueError(
            f"dataset: actions of shape {dataset.actions.shape[1:]} per step, but the model acts in {model_actions}; "
            "judge the model on data of its own env."
        )
    model_observations = getattr(model, "observation_space", None)
    observations = dataset.observations
    if isinstance(model_observations, spaces.Box) and isinstance(observations, np.ndarray):
        shape = model_observations.shape
        if observations.shape[1:] not in (shape, (*shape[1:], shape[0])):
            raise ValueError(
                f"dataset: observations of shape {observations.shape[1:]} per step, but the model observes "
                f"{model_observations}; judge the model on data of its own env."
            )


def model_q_function(model: Any) -> QFunction:
    """
    :param model: a CRR model (its ``policy.critic`` gives Q(s, a): the minimum over the ensemble of the means)
    :return: a function of a batch of observations and actions to ``(B,)`` Q values in the dataset's reward units
    """
    policy = model.policy
    scale = float(getattr(model, "reward_scale", 1.0))

    def q_function(obs: ObsArray, actions: np.ndarray) -> np.ndarray:
        policy.set_training_mode(False)
        obs_tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            if isinstance(getattr(model, "action_space", None), spaces.Discrete):  # Q(s, ·), then the taken action's
                chosen = th.as_tensor(actions, device=policy.device).long().reshape(-1, 1)
                q = policy.critic.q_values(obs_tensor).gather(1, chosen).squeeze(1)
            else:
                q = policy.critic.q_value(obs_tensor, th.as_tensor(actions, dtype=th.float32, device=policy.device))
        return (q / scale).cpu().numpy()

    return q_function


def take_rows(observations: ObsArray, rows: np.ndarray) -> ObsArray:
    """:return: the given rows of an observation array, or of each array of a Dict of them."""
    if isinstance(observations, dict):
        return {key: value[rows] for key, value in observations.items()}
    return observations[rows]


def _in_batches(function: Callable[[np.ndarray], np.ndarray], indices: np.ndarray, batch_size: int) -> np.ndarray:
    """:return: ``function`` applied to consecutive chunks of ``indices``, the results concatenated."""
    return np.concatenate([function(indices[i : i + batch_size]) for i in range(0, len(indices), batch_size)])


# ---------------------------------------------------------------------- dataset metrics
def dataset_metrics(model: Any, dataset: Any, batch_size: int = 4096, mode: str | None = None) -> dict[str, float]:
    """
    Metrics of a model on a dataset that need no env (d3rlpy's evaluators have the same definitions). With π the
    model's ``predict(obs, deterministic=True)`` (for CRR: its ``acting_mode``), Q its critic and transitions
    (s, a, r, s') of the dataset:

    - ``td_error``: mean of (Q(s, a) − r − γ (1 − terminal) Q(s', π(s')))²: on validation episodes, large values
      mean the critic overfits the training episodes (a truncation bootstraps);
    - ``initial_state_value``: mean over episodes of Q(s_0, π(s_0)) at their first observation, the critic's own
      estimate of the policy's discounted value;
    - ``average_value``: mean of Q(s, π(s)) over the transitions' observations;
    - ``action_difference``: mean of ||π(s) − a||² (summed over action dimensions) to the dataset's actions; for
      discrete actions, the fraction of states where π(s) ≠ a.

    A recurrent policy is an error (these metrics act on each observation alone, not from a memory of the episode).

    :param model: a CRR model, continuous or discrete (or one with ``predict``, ``gamma`` and ``policy.critic.q_value``)
    :param dataset: an ``OfflineDataset`` or anything ``load_dataset`` reads (e.g. the validation side of
        :func:`split_dataset`)
    :param batch_size: observations per forward pass
    :param mode: π acts by this acting mode instead (``predict(obs, mode=mode)``)
    :return: the metrics named in ``METRICS``
    """
    batch_size = check_count("batch_size", batch_size)
    dataset = load_dataset(dataset)
    if hasattr(model, "check_critic_trained"):  # a BC model whose critic skipped its last steps
        model.check_critic_trained("the dataset metrics value the policy with the critic")
    check_fits(dataset, model)
    act, q_function = as_actor(model, mode=mode), model_q_function(model)
    observations, actions = dataset.observations, dataset.actions
    rows = dataset.observation_rows()
    all_rows = np.arange(dataset.n_transitions + dataset.n_episodes)
    policy_actions = _in_batches(lambda r: act(take_rows(observations, r)), all_rows, batch_size)
    values = _in_batches(lambda r: q_function(take_rows(observations, r), policy_actions[r]), all_rows, batch_size)
    q_data = _in_batches(
        lambda i: q_function(take_rows(observations, rows[i]), actions[i]), np.arange(dataset.n_transitions), batch_size
    )
    bootstrap = model.gamma * (1.0 - dataset.terminations.astype(np.float64))
    td_target = dataset.rewards.astype(np.float64) + bootstrap * values[rows + 1]
    if isinstance(dataset.action_space, spaces.Discrete):  # how often π disagrees with the data
        action_difference = np.mean(policy_actions[rows].reshape(-1) != actions.reshape(-1))
    else:
        difference = (policy_actions[rows] - actions).reshape(dataset.n_transitions, -1)
        action_difference = np.mean(np.sum(difference**2, axis=1))
    return {
        "td_error": float(np.mean((q_data - td_target) ** 2)),
        "initial_state_value": float(np.mean(values[dataset.episode_start_rows()])),
        "average_value": float(np.mean(values[rows])),
        "action_difference": float(action_difference),
    }


class DatasetMetricsCallback(BaseCallback):
    """
    Log :func:`dataset_metrics` on a (validation) dataset as ``ope/<name>`` every ``eval_freq`` calls; CRR calls
    its callbacks once per gradient step, so ``eval_freq`` counts gradient steps. The values are also kept in
    ``history`` as ``(num_timesteps, metrics)``. With a CWP or stochastic ``acting_mode`` the policy's choice draws
    from torch's random generator, so a run with the callback then differs from one without it.

    :param dataset: the dataset to measure on, e.g. the validation side of :func:`split_dataset`
    :param eval_freq: calls between two measurements
    :param batch_size: observations per forward pass
    :param verbose: 1 prints each measurement
    """

    def __init__(self, dataset: Any, eval_freq: int = 1000, batch_size: int = 4096, verbose: int = 0) -> None:
        super().__init__(verbose)
        eval_freq = check_count("eval_freq", eval_freq, hint=" (calls between two measurements)")
        batch_size = check_count("batch_size", batch_size, hint=" (observations per forward pass)")
        self.dataset = load_dataset(dataset)
        self.eval_freq = eval_freq
        self.batch_size = batch_size
        self.history: list[tuple[int, dict[str, float]]] = []

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0:
            metrics = dataset_metrics(self.model, self.dataset, self.batch_size)
            for name, value in metrics.items():
                self.logger.record(f"ope/{name}", value)
            self.history.append((self.num_timesteps, metrics))
            if self.verbose:
                print(f"step {self.num_timesteps}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
        return True


# ---------------------------------------------------------------------- Fitted Q Evaluation
class FQE:
    """
    Fitted Q Evaluation (Le, Voloshin & Yue, "Batch Policy Learning under Constraints", ICML 2019, algorithm 3): the
    value of a fixed policy π estimated from the dataset alone. Iteration k regresses Q_k(s, a) onto
    r + γ (1 − terminal) Q_{k−1}(s', π(s')); here an iteration is ``target_update_interval`` Adam steps against a
    frozen target critic, as in d3rlpy's FQE (whose defaults, learning rate 1e-4 and 100 steps, are ours too).
    π's actions at every observation of the dataset are computed once, before fitting: π is fixed.

    Iteration k (from a critic near 0) holds the rewards of about k steps ahead: Q_k = T^k Q_0 is the k-step
    truncated value when each regression is exact. So ``n_steps`` should give at least as many iterations as the
    steps that matter, about 1 / (1 − γ) and more where rewards come late in an episode: raise it until the
    estimate stops changing.

    :param policy: the evaluated policy: an SB3 model or policy (its ``predict(obs, deterministic)``), or a function
        from a batch of observations to a batch of actions
    :param dataset: an ``OfflineDataset`` or anything ``sb3_crr.datasets.load_dataset`` reads
    :param gamma: discount (default: the policy's ``gamma`` when it has one, else 0.99)
    :param deterministic: evaluate ``predict(obs, deterministic=True)``; with False, the policy's stochastic actions
        through ``n_action_samples`` draws at each observation (drawn once), averaged in the target
    :param n_action_samples: draws of a stochastic policy's action per observation
    :param mode: evaluate the policy acting by this acting mode of this package's models (``predict(obs,
        mode=...)``) instead of ``deterministic``; a mode that draws at random is drawn ``n_action_samples`` times
    :param learning_rate: Adam's learning rate
    :param batch_size: transitions per gradient step
    :param target_update_interval: gradient steps per FQE iteration (between two copies into the target)
    :param net_arch: the critic's hidden layers (or ``"paper"``)
    :param n_atoms: 1: a scalar critic regressed by MSE (as in Le et al.); > 1: a categorical critic (C51) on
        ``[v_min, v_max]``
    :param v_min: lowest atom (default: the value range the rewards imply, ``implied_support``)
    :param v_max: highest atom (default: likewise)
    :param normalize_observations: normalise the critic's input by the dataset's mean and std; None: for flat Box
        observations (not images, which the critic scales by /255, nor Dicts), as CRR does by default
    :param seed: seeds numpy, torch and random (SB3's ``set_random_seed``), or None
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    """

    def __init__(
        self,
        policy: Any,
        dataset: Any,
        gamma: float | None = None,
        deterministic: bool = True,
        n_action_samples: int = 1,
        mode: str | None = None,
        learning_rate: float = 1e-4,
        batch_size: int = 256,
        target_update_interval: int = 100,
        net_arch: list[int] | str | None = None,
        n_atoms: int = 1,
        v_min: float | None = None,
        v_max: float | None = None,
        normalize_observations: bool | None = None,
        seed: int | None = 0,
        device: th.device | str = "auto",
    ) -> None:
        n_action_samples, batch_size = check_count("n_action_samples", n_action_samples), check_count("batch_size", batch_size)
        target_update_interval = check_count("target_update_interval", target_update_interval)
        if gamma is not None:
            check_real("gamma", gamma, 0.0, 1.0)
        check_real("learning_rate", learning_rate, 0.0, high_open=True)
        if seed is not None:
            set_random_seed(seed)
        self.dataset = load_dataset(dataset)
        check_fits(self.dataset, policy)
        self.gamma = float(getattr(policy, "gamma", 0.99) if gamma is None else gamma)
        self.batch_size = batch_size
        self.target_update_interval = target_update_interval
        self.device = get_device(device)
        self.n_updates = 0
        space = self.dataset.observation_space
        assert space is not None  # an OfflineDataset always has its spaces
        # the critic's copy of the data: images channel-first, as SB3's extractors take them (the policy acts on the
        # dataset as it is: its predict transposes images itself)
        self._critic_data = channels_first_dataset(self.dataset, channels_first_space(space))
        self.critic = self._make_critic([256, 256] if net_arch is None else net_arch, n_atoms, v_min, v_max)
        if resolve_normalization(normalize_observations, space):
            if not isinstance(space, spaces.Box):
                raise ValueError(
                    "normalize_observations supports Box observations only (the critic scales images by 1/255 itself); "
                    "normalise Dict observations yourself, or drop it."
                )
            mean, std = observation_statistics(self._critic_data)
            assert isinstance(mean, np.ndarray) and isinstance(std, np.ndarray)  # a Box's statistics are arrays
            self.critic.normalizer.set_statistics(mean, std)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.optimizer = th.optim.Adam(self.critic.parameters(), lr=learning_rate)
        self.buffer = OfflineReplayBuffer(self._critic_data, device=self.device, gamma=self.gamma, seed=sampler_seed(seed))
        draws = 1 if deterministic and mode is None else n_action_samples
        actions = self._policy_actions(as_actor(policy, deterministic, mode), draws)  # (draws, N + E, *action_shape)
        self._next_actions = actions[:, th.as_tensor(self.dataset.observation_rows() + 1, device=self.device)]
        self._start_actions = actions[:, th.as_tensor(self.dataset.episode_start_rows(), device=self.device)]

    def _make_critic(
        self, net_arch: list[int] | str, n_atoms: int, v_min: float | None, v_max: float | None
    ) -> DistributionalCritic:
        observation_space, action_space = self._critic_data.observation_space, self._critic_data.action_space
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"FQE needs a continuous (Box) action space, the dataset has {action_space}.")
        if n_atoms > 1 and (v_min is None or v_max is None):
            implied = implied_support(self.dataset, self.gamma)
            v_min, v_max = implied[0] if v_min is None else v_min, implied[1] if v_max is None else v_max
        assert observation_space is not None  # an OfflineDataset always has its spaces
        if isinstance(observation_space, spaces.Dict) and any(map(is_image_space, observation_space.spaces.values())):
            extractor: BaseFeaturesExtractor = PixelEncoder(observation_space)  # images of any size (NatureCNN: >= 36)
        elif isinstance(observation_space, spaces.Dict):
            extractor = CombinedExtractor(observation_space)
        else:
            extractor = FlattenExtractor(observation_space)
        critic = DistributionalCritic(
            observation_space,
            action_space,
            extractor,
            extractor.features_dim,
            net_arch=net_arch,
            n_atoms=n_atoms,
            v_min=0.0 if v_min is None else v_min,
            v_max=1.0 if v_max is None else v_max,  # unused by a scalar critic
        )
        return critic.to(self.device)

    def _policy_actions(self, act: Actor, draws: int) -> th.Tensor:
        """:return: ``(draws, N + E, *action_shape)`` the policy's actions at every observation row of the dataset."""
        rows = np.arange(self.dataset.n_transitions + self.dataset.n_episodes)
        observations = self.dataset.observations
        samples = [_in_batches(lambda r: act(take_rows(observations, r)), rows, 4096) for _ in range(draws)]
        expected = (len(rows), *self.dataset.actions.shape[1:])
        if samples[0].shape != expected:
            raise ValueError(
                f"policy: gave actions of shape {samples[0].shape} for {len(rows)} observations; FQE needs {expected}, "
                "one action of the dataset's shape per observation."
            )
        return th.as_tensor(np.stack(samples), dtype=th.float32, device=self.device)

    def _q(self, critic: DistributionalCritic, obs: Any, actions: th.Tensor) -> th.Tensor:
        """:return: ``(draws, B)`` Q values of each draw of actions ``(draws, B, A)``."""
        return critic.values(critic(obs, actions)[0])

    def fit(self, n_steps: int) -> FQE:
        """
        Run ``n_steps`` gradient steps of TD on the dataset (``n_steps / target_update_interval`` FQE iterations).

        :param n_steps: gradient steps
        :return: self
        """
        n_steps = check_count("n_steps", n_steps, minimum=0)
        critic, target = self.critic, self.critic_target
        critic.set_training_mode(True)
        for _ in range(n_steps):
            indices = self.buffer.sample_indices(self.batch_size)
            data = self.buffer.get(indices)
            rewards = data.rewards.squeeze(1)
            assert data.discounts is not None  # the buffer always gives them
            bootstrap = data.discounts.squeeze(1) * (1.0 - data.dones.squeeze(1))
            next_actions = self._next_actions[:, indices]  # (draws, B, A)
            with th.no_grad():
                next_logits = target(data.next_observations, next_actions)[0]  # (draws, B, n_atoms)
                if critic.distributional:  # the mixture over draws, projected (the projection is linear)
                    next_probs = th.softmax(next_logits, dim=-1).mean(dim=0)
                    support = cast(th.Tensor, target.support)  # a registered buffer (typed Tensor | Module by torch)
                    td_target = losses.categorical_projection(next_probs, rewards, bootstrap, support)
                else:
                    td_target = rewards + bootstrap * target.values(next_logits).mean(dim=0)
            logits = critic(data.observations, data.actions)[0]  # (B, n_atoms)
            if critic.distributional:
                loss = losses.categorical_critic_loss(logits, td_target)
            else:
                loss = losses.scalar_critic_loss(logits.squeeze(-1), td_target)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.n_updates += 1
            if self.n_updates % self.target_update_interval == 0:  # the next FQE iteration
                target.load_state_dict(critic.state_dict())
        return self

    @property
    def n_iterations(self) -> int:
        """FQE iterations so far: target copies, each carrying the value one more step back."""
        return self.n_updates // self.target_update_interval

    @th.no_grad()
    def initial_state_values(self) -> np.ndarray:
        """:return: ``(E,)`` the fitted Q(s_0, π(s_0)) at each episode's first observation: discounted values."""
        self.critic.set_training_mode(False)
        obs = obs_as_tensor(take_rows(self._critic_data.observations, self.dataset.episode_start_rows()), self.device)
        return self._q(self.critic, obs, self._start_actions).mean(dim=0).cpu().numpy().astype(np.float64)

    def initial_state_value(self) -> float:
        """
        :return: the estimated value of the initial-state distribution: the mean over the dataset's episodes of the
            fitted Q(s_0, π(s_0)), discounted with ``gamma`` (E[Σ_t γ^t r_t], in the dataset's reward units)
        """
        return float(np.mean(self.initial_state_values()))
