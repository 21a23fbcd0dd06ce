"""``OfflineReplayBuffer``: a whole offline dataset as torch tensors on the model's device."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from sb3_crr.datasets import OfflineDataset
from sb3_crr.datasets.mapped import FileRows, file_region, is_mapped, release_pages


class FileTensor:
    """
    Rows of a memory-mapped array that are read from the file when indexed: ``x[rows]`` is the tensor of
    ``array[rows]`` for an index tensor of any shape (see ``sb3_crr.datasets.mapped.FileRows``).
    """

    def __init__(self, array: np.ndarray) -> None:
        self.rows = FileRows(array)
        self.shape = th.Size(array.shape)
        self.dtype = th.from_numpy(np.empty(0, array.dtype)).dtype

    def __getitem__(self, index: th.Tensor) -> th.Tensor:
        return th.from_numpy(self.rows.read(index.cpu().numpy()))

    def consecutive(self, index: th.Tensor, count: int) -> th.Tensor:
        """``(*index.shape, count, *row_shape)``: ``count`` consecutive rows from each index, one read each."""
        return th.from_numpy(self.rows.read(index.cpu().numpy(), count))

    def __len__(self) -> int:
        return self.shape[0]

    def element_size(self) -> int:
        return self.rows.dtype.itemsize

    def nelement(self) -> int:
        return self.shape.numel()


TensorObs = th.Tensor | FileTensor | dict[str, th.Tensor | FileTensor]


class SequenceSamples(NamedTuple):
    """
    Windows of ``W`` consecutive steps that never cross an episode boundary: a burn-in prefix of ``burn_in`` steps,
    then the ``L`` steps that are trained on (``W = burn_in + L``).

    ``observations`` is ``(B, W + 1, *obs_shape)`` (the observation after the last step included), ``actions``
    ``(B, W, *action_shape)``, ``rewards``, ``terminations`` and ``mask`` ``(B, W)``; ``mask`` is 0 on padding:
    steps past the end of the episode, and steps of the prefix before the episode's start. Time-major samples
    swap the first two axes: ``(W + 1, B, ...)`` and ``(W, B)``.
    """

    observations: TensorObs
    actions: th.Tensor
    rewards: th.Tensor
    terminations: th.Tensor
    mask: th.Tensor


class OfflineReplayBuffer:
    """
    The dataset held once, in torch, for sampling minibatches without host-device copies.

    Each observation is stored once: the next observation of a transition is the following row of the same
    episode, and each episode keeps its final observation. Termination and truncation are kept apart: a
    transition is ``done`` (no bootstrap) only if it ends its episode in a terminal state; a truncation bootstraps.

    A memory-mapped dataset (``load_dataset(path, mmap=True)``) stays in its file: its observations and actions
    are read row by row for each minibatch (through the page cache, on the CPU, then moved to ``device``), so the
    memory the buffer holds is its rewards and episode index, whatever the size of the file.

    :param dataset: an ``OfflineDataset`` or a path to a ``.npz`` file (see ``OfflineDataset.load``)
    :param device: where the tensors live (the model's device)
    :param gamma: discount, for n-step returns
    :param n_step: the number of steps in the returns that :meth:`sample` gives (1: plain TD(0) transitions)
    :param seed: seed of the buffer's generator when ``generator`` is not given (None: seeded by the OS)
    :param generator: the random stream every minibatch is drawn from (indices, sequence starts, relabelled goals);
        an offline algorithm passes its own (``OfflineAlgorithm._generator``), which its step's policy samples also
        draw from and whose state is saved with the model, so that a resumed run draws what an uninterrupted one
        would. On another device than the rows (a memory-mapped dataset for a CUDA model), draws are moved to them
    :param relabel: goal relabelling, off by default: the env's ``compute_reward(achieved_goal, desired_goal, info)``
        (e.g. ``env.unwrapped.compute_reward`` of a Fetch or maze env). With it, a fraction ``relabel_ratio`` of the
        transitions that :meth:`get` gives are relabelled as in HER (see :meth:`_relabel`); Dict observations with
        ``achieved_goal`` and ``desired_goal`` keys, 1-step transitions only
    :param relabel_ratio: the fraction of relabelled transitions (HER's "future" strategy with k = 4 goals per
        transition relabels 4 / 5 of them, Andrychowicz et al. 2017)
    """

    def __init__(
        self,
        dataset: OfflineDataset | str | os.PathLike,
        device: th.device | str = "cpu",
        gamma: float = 0.99,
        n_step: int = 1,
        seed: int | None = None,
        generator: th.Generator | None = None,
        relabel: Callable[[np.ndarray, np.ndarray, Any], Any] | None = None,
        relabel_ratio: float = 0.8,
    ) -> None:
        if not isinstance(dataset, OfflineDataset):
            dataset = OfflineDataset.load(dataset)
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        if relabel is not None:
            _check_goals(dataset.observations, n_step, relabel_ratio)
        self.relabel = relabel
        self.relabel_ratio = relabel_ratio
        self.device = th.device(device)
        self.gamma = gamma
        self.n_step = n_step
        self.observation_space = dataset.observation_space
        self.action_space = dataset.action_space
        self.n_transitions = dataset.n_transitions
        self.n_episodes = dataset.n_episodes

        observations = dataset.observations
        arrays = list(observations.values()) if isinstance(observations, dict) else [observations]
        self._mapped = [array for array in [*arrays, dataset.actions] if file_region(array) is not None]
        self.storage_device = th.device("cpu") if self._mapped else self.device
        if isinstance(observations, dict):
            self.observations: TensorObs = {key: self._to_tensor(value) for key, value in observations.items()}
        else:
            self.observations = self._to_tensor(observations)
        actions = dataset.actions
        if isinstance(self.action_space, spaces.Box) and file_region(actions) is None:
            actions = actions.astype(np.float32, copy=False)
        self.actions = self._to_tensor(actions)
        self.rewards = th.as_tensor(np.array(dataset.rewards, dtype=np.float32), device=self.storage_device)
        # Per episode, not per transition: its end (exclusive transition index) and whether it terminated.
        self.episode_ends = th.as_tensor(dataset.episode_ends, dtype=th.int64, device=self.storage_device)
        self.episode_terminated = th.as_tensor(dataset.episode_terminated, device=self.storage_device)
        self.episode_starts = th.cat([self.episode_ends.new_zeros(1), self.episode_ends[:-1]])  # first transition index
        self._period_starts: dict[int, th.Tensor] = {}  # sequence starts on a grid, per period (sample_sequences)
        mapped = [dataset.rewards, dataset.terminations, dataset.truncations, *self._mapped]
        release_pages([array for array in mapped if is_mapped(array)])  # what building the index read stays cached only
        if generator is not None and seed is not None:
            raise ValueError("seed: the buffer draws from the generator it is given; pass a seed or a generator, not both.")
        if generator is None:
            generator = th.Generator(device=self.storage_device)
            if seed is None:
                generator.seed()
            else:
                generator.manual_seed(seed)
        self.generator = generator

    # ------------------------------------------------------------------ indexing
    def __len__(self) -> int:
        return self.n_transitions

    def _to_tensor(self, array: np.ndarray) -> th.Tensor | FileTensor:
        if file_region(array) is not None:
            return FileTensor(array)
        # float64 data would double the memory and the cost of every matmul: keep float32 on the device
        if array.dtype == np.float64:
            array = array.astype(np.float32)
        return th.as_tensor(np.ascontiguousarray(array), device=self.storage_device)

    def _out(self, tensor: th.Tensor) -> th.Tensor:
        """A gathered minibatch tensor on the model's device, float64 (of a mapped file) as float32."""
        dtype = th.float32 if tensor.dtype == th.float64 else None
        return tensor.to(self.device, dtype=dtype, non_blocking=True)

    def sample_indices(self, batch_size: int) -> th.Tensor:
        """:return: ``(batch_size,)`` transition indices drawn uniformly with replacement by the buffer's generator."""
        return self._randint(self.n_transitions, batch_size)

    def _randint(self, high: int, size: int) -> th.Tensor:
        """``(size,)`` integers uniform in ``[0, high)`` from the buffer's generator, where the rows are."""
        drawn = th.randint(high, (size,), device=self.generator.device, generator=self.generator)
        return drawn.to(self.storage_device)

    def _rand(self, size: int) -> th.Tensor:
        """``(size,)`` uniforms in ``[0, 1)`` from the buffer's generator, where the rows are."""
        return th.rand(size, device=self.generator.device, generator=self.generator).to(self.storage_device)

    def _episode_of(self, indices: th.Tensor) -> th.Tensor:
        return th.searchsorted(self.episode_ends, indices, right=True)

    def _obs(self, rows: th.Tensor) -> TensorObs:
        if isinstance(self.observations, dict):
            return {key: self._out(_gather(value, rows)) for key, value in self.observations.items()}
        return self._out(_gather(self.observations, rows))

    def _obs_pairs(self, rows: th.Tensor) -> tuple[TensorObs, TensorObs]:
        """The observations at ``rows`` and ``rows + 1``; from a file, both in one read per row."""

        def pair(value: th.Tensor | FileTensor) -> tuple[th.Tensor, th.Tensor]:
            if isinstance(value, FileTensor):
                both = value.consecutive(rows, 2)
                return self._out(both[:, 0]), self._out(both[:, 1])
            return self._out(_gather(value, rows)), self._out(_gather(value, rows + 1))

        if isinstance(self.observations, dict):
            pairs = {key: pair(value) for key, value in self.observations.items()}
            return {k: p[0] for k, p in pairs.items()}, {k: p[1] for k, p in pairs.items()}
        return pair(self.observations)

    def get(self, indices: th.Tensor, n_step: int | None = None) -> ReplayBufferSamples | DictReplayBufferSamples:
        """
        The transitions at ``indices`` with ``n_step``-step returns that stop at their episode's end.

        ``rewards`` holds Σ_{i<k} γ^i r_{t+i} with k = min(n_step, steps left in the episode), ``next_observations``
        the observation k steps later, ``dones`` whether the episode terminated within those k steps, and
        ``discounts`` γ^k. The bootstrap factor is ``discounts * (1 - dones)``. Shapes follow SB3: ``(B, 1)``.

        :param indices: ``(B,)`` int64 transition indices
        :param n_step: defaults to the buffer's ``n_step``
        """
        n_step = self.n_step if n_step is None else n_step
        indices = indices.to(self.storage_device)
        episode = self._episode_of(indices)
        obs_rows = indices + episode  # episode e's observations are shifted by e rows (one final observation each)
        end = self.episode_ends[episode]
        if self.relabel is not None and n_step != 1:
            raise ValueError(f"n_step: goal relabelling recomputes 1-step rewards; n_step={n_step} needs relabel=None.")
        if n_step == 1:  # k = 1 always (an episode ends after its last transition): no clamp, no powers
            rewards = self.rewards[indices]
            dones = ((indices + 1 == end) & self.episode_terminated[episode]).to(rewards.dtype)
            discounts = th.full_like(rewards, self.gamma)
            observations, next_observations = self._obs_pairs(obs_rows)
            samples = self._samples(observations, indices, next_observations, dones, rewards, discounts)
            return samples if self.relabel is None else self._relabel(samples, obs_rows, end - indices)
        steps = th.clamp(end - indices, max=n_step)  # (B,) k
        offsets = th.arange(n_step, device=self.storage_device)
        valid = offsets[None, :] < steps[:, None]  # (B, n_step)
        window = th.clamp(indices[:, None] + offsets[None, :], max=self.n_transitions - 1)
        powers = self.gamma ** offsets.to(self.rewards.dtype)
        rewards = (self.rewards[window] * powers * valid).sum(dim=1)
        dones = ((indices + steps == end) & self.episode_terminated[episode]).to(self.rewards.dtype)
        discounts = self.gamma ** steps.to(self.rewards.dtype)
        return self._samples(self._obs(obs_rows), indices, self._obs(obs_rows + steps), dones, rewards, discounts)

    def _samples(
        self,
        observations: TensorObs,
        indices: th.Tensor,
        next_observations: TensorObs,
        dones: th.Tensor,
        rewards: th.Tensor,
        discounts: th.Tensor,
    ) -> ReplayBufferSamples | DictReplayBufferSamples:
        """SB3's samples tuple from the gathered observations and the ``(B,)`` values."""
        cls = DictReplayBufferSamples if isinstance(self.observations, dict) else ReplayBufferSamples
        return cls(
            observations,
            self._out(self.actions[indices]),
            next_observations,
            self._out(dones[:, None]),
            self._out(rewards[:, None]),
            self._out(discounts[:, None]),
        )

    def _relabel(
        self, samples: DictReplayBufferSamples, obs_rows: th.Tensor, steps_left: th.Tensor
    ) -> DictReplayBufferSamples:
        """
        HER's "future" strategy (Andrychowicz et al. 2017, section 4.5): each transition is relabelled with
        probability ``relabel_ratio``; its goal becomes the achieved goal of a state drawn uniformly from the ones
        after it in its episode (s_{t+1} .. s_T), in both observations, and its reward ``compute_reward(achieved goal
        of s_{t+1}, new goal, {})``. Terminations stay as logged (gymnasium-robotics' goal envs truncate, never
        terminate). One device-host copy of the relabelled goals per batch: ``compute_reward`` is NumPy.

        :param samples: the 1-step transitions
        :param obs_rows: ``(B,)`` their first observations' rows
        :param steps_left: ``(B,)`` transitions from each one to its episode's end, itself included (>= 1)
        """
        assert isinstance(self.observations, dict) and self.relabel is not None
        achieved, desired = self.observations["achieved_goal"], samples.observations["desired_goal"]
        # drawn from the buffer's stream, used where the rows are (the CPU for a memory-mapped dataset), the goals then
        # moved to the model's device
        chosen = (self._rand(len(obs_rows)) < self.relabel_ratio).nonzero(as_tuple=True)[0]
        offsets = 1 + (self._rand(len(chosen)) * steps_left[chosen]).long()  # in 1..steps_left
        goals = desired.clone()
        goals[chosen.to(goals.device)] = self._out(achieved[obs_rows[chosen] + offsets]).to(goals.dtype)
        chosen = chosen.to(self.device)
        next_achieved = samples.next_observations["achieved_goal"][chosen]
        new_rewards = np.asarray(
            self.relabel(next_achieved.cpu().numpy(), goals[chosen].cpu().numpy(), [{} for _ in range(len(chosen))])
        )
        name = getattr(self.relabel, "__qualname__", self.relabel)
        if new_rewards.size != len(chosen):
            raise ValueError(
                f"relabel: {name} returned shape {new_rewards.shape} for {len(chosen)} goals; it must return one reward "
                "per goal (a batch of achieved and desired goals in, a 1-d array of rewards out, as "
                "gymnasium-robotics' compute_reward)."
            )
        if new_rewards.dtype.kind not in "biuf":  # booleans (success as the reward) count as 0 and 1
            raise ValueError(f"relabel: {name} returned {new_rewards.dtype} rewards; it must return numbers.")
        if not np.isfinite(new_rewards).all():
            raise ValueError(
                f"relabel: {name} returned NaN or inf rewards; a critic cannot learn from them. Check the function "
                "on the dataset's goals."
            )
        rewards = samples.rewards.clone()
        rewards[chosen, 0] = th.as_tensor(new_rewards, dtype=rewards.dtype, device=self.device).reshape(-1)
        return samples._replace(
            observations={**samples.observations, "desired_goal": goals},
            next_observations={**samples.next_observations, "desired_goal": goals},
            rewards=rewards,
        )

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples | DictReplayBufferSamples:
        """
        A uniform minibatch, as SB3's ``ReplayBuffer.sample`` returns it.

        :param batch_size: number of transitions
        :param env: accepted for SB3 compatibility; observations are stored as they are in the dataset
        """
        return self.get(self.sample_indices(batch_size))

    def sample_sequences(
        self, batch_size: int, sequence_length: int, burn_in: int = 0, period: int = 1, time_major: bool = False
    ) -> SequenceSamples:
        """
        Windows of consecutive steps, padded past episode ends; each window's ``sequence_length`` trained steps start
        at a drawn step and follow a prefix of the ``burn_in`` steps before it, left-padded where the episode starts
        later (R2D2's burn-in, Kapturowski et al. 2019).

        :param batch_size: number of windows
        :param sequence_length: ``L``, trained steps per window
        :param burn_in: steps of the prefix
        :param period: the trained steps start at an episode's steps 0, period, 2·period, ... (drawn uniformly among
            them); 1 draws every step alike, ``period = L`` cuts each episode into consecutive windows
        :param time_major: ``(W + 1, B, ...)`` instead of ``(B, W + 1, ...)`` (gathered so, without a copy)
        """
        if self.relabel is not None:
            raise ValueError("relabel: goal relabelling applies to transitions (get, sample), not to sequences.")
        if sequence_length < 1 or burn_in < 0 or period < 1:
            raise ValueError(
                f"sequence_length and period must be >= 1 and burn_in >= 0, got {sequence_length}, {period}, {burn_in}"
            )
        starts = self.sample_indices(batch_size) if period == 1 else self._sample_period_starts(batch_size, period)
        episode = self._episode_of(starts)
        end = self.episode_ends[episode][:, None]
        first = self.episode_starts[episode][:, None]
        steps = starts[:, None] + th.arange(-burn_in, sequence_length, device=self.storage_device)[None, :]  # (B, W)
        mask = (steps >= first) & (steps < end)
        steps = th.minimum(th.maximum(steps, first), end - 1)  # padding repeats the episode's first or last step
        # observation t of the window, t = 0..W; outside the episode it stays on its first or final observation
        window = starts[:, None] + th.arange(-burn_in, sequence_length + 1, device=self.storage_device)[None, :]
        obs_rows = th.minimum(th.maximum(window, first), end) + episode[:, None]
        terminations = (steps == end - 1) & self.episode_terminated[episode][:, None] & mask
        if time_major:
            steps, obs_rows, mask, terminations = steps.T, obs_rows.T, mask.T, terminations.T
        return SequenceSamples(
            self._obs(obs_rows),
            self._out(self.actions[steps]),
            self._out(self.rewards[steps] * mask),
            self._out(terminations.to(self.rewards.dtype)),
            self._out(mask.to(self.rewards.dtype)),
        )

    def _sample_period_starts(self, batch_size: int, period: int) -> th.Tensor:
        """:return: ``(batch_size,)`` steps drawn uniformly among every episode's steps 0, period, 2·period, ..."""
        if period not in self._period_starts:  # built once per period, ~n_transitions / period indices
            first = self.episode_starts
            counts = (self.episode_ends - first + period - 1) // period  # ceil(length / period)
            episode = th.repeat_interleave(th.arange(len(counts), device=self.storage_device), counts)
            rank = th.arange(len(episode), device=self.storage_device) - th.repeat_interleave(
                th.cumsum(counts, 0) - counts, counts
            )
            self._period_starts[period] = first[episode] + rank * period
        grid = self._period_starts[period]
        return grid[self._randint(len(grid), batch_size)]

    # ------------------------------------------------------------------ accounting
    @property
    def mapped(self) -> bool:
        """Whether the data stays in its file (memory-mapped) rather than in memory."""
        return bool(self._mapped)

    def nbytes(self) -> int:
        """Bytes of the buffer's tensors (for a mapped dataset, mostly bytes of its file: see ``mapped``)."""
        tensors = list(self.observations.values()) if isinstance(self.observations, dict) else [self.observations]
        tensors += [self.actions, self.rewards, self.episode_ends, self.episode_starts, self.episode_terminated]
        tensors += list(self._period_starts.values())
        return sum(t.element_size() * t.nelement() for t in tensors)

    def reward_range(self) -> tuple[float, float]:
        return float(self.rewards.min()), float(self.rewards.max())


def _check_goals(observations: Any, n_step: int, relabel_ratio: float) -> None:
    """Relabelling needs Box ``achieved_goal`` and ``desired_goal`` observations of one shape, and 1-step returns."""
    if not isinstance(observations, dict) or not {"achieved_goal", "desired_goal"} <= set(observations):
        keys = sorted(observations) if isinstance(observations, dict) else "an array"
        raise ValueError(
            f"relabel: goal relabelling needs Dict observations with 'achieved_goal' and 'desired_goal' keys (the "
            f"dataset has {keys}); load the dataset without flattening its observations, or pass relabel=None."
        )
    if observations["achieved_goal"].shape[1:] != observations["desired_goal"].shape[1:]:
        raise ValueError(
            f"relabel: achieved_goal {observations['achieved_goal'].shape[1:]} and desired_goal "
            f"{observations['desired_goal'].shape[1:]} differ in shape; an achieved goal must be a possible goal."
        )
    if n_step != 1:
        raise ValueError(f"n_step: goal relabelling recomputes 1-step rewards; n_step={n_step} needs relabel=None.")
    if not 0.0 < relabel_ratio <= 1.0:
        raise ValueError(f"relabel_ratio must be in (0, 1], got {relabel_ratio}")


def _gather(value: th.Tensor | FileTensor, rows: th.Tensor) -> th.Tensor:
    """``value[rows]`` for an index tensor of any shape. ``index_select`` copies whole rows: for image rows on CPU it
    is about 3x faster than advanced indexing (benchmarks/image_memory.py). Rows of a file are read by the file's own
    indexing."""
    if isinstance(value, FileTensor):
        return value[rows]
    return value.index_select(0, rows.reshape(-1)).view(*rows.shape, *value.shape[1:])
