"""``OfflineDataset``: the one in-memory form of a logged dataset, whatever file it came from."""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_crr.datasets.checks import as_field, as_flags, check_finite, check_fit, space_pairs
from sb3_crr.datasets.errors import DatasetError

__all__ = ["DatasetError", "ObsArray", "OfflineDataset"]

ObsArray = np.ndarray | dict[str, np.ndarray]
HEADER_KEY = "__sb3_crr__"  # the npz member holding our JSON header

# The info keys through which envs report success: gymnasium-robotics' Fetch envs ("is_success", as SB3's HER),
# its mazes, Adroit hands ("success").
SUCCESS_KEYS = ("success", "is_success")


def _obs_len(observations: ObsArray) -> int:
    if isinstance(observations, dict):
        lengths = {key: len(value) for key, value in observations.items()}
        if len(set(lengths.values())) > 1:
            raise DatasetError(f"observations: the keys have different lengths {lengths}; every key needs one row per step.")
        return next(iter(lengths.values())) if lengths else 0
    return len(observations)


def _obs_items(observations: ObsArray) -> list[tuple[str, np.ndarray]]:
    if isinstance(observations, dict):
        return [(f"observations[{key!r}]", value) for key, value in observations.items()]
    return [("observations", observations)]


@dataclasses.dataclass
class OfflineDataset:
    """
    Logged transitions grouped in episodes, in the layout Minari uses.

    With ``N`` transitions in ``E`` episodes, episode ``e`` of length ``T_e`` owns ``T_e + 1`` consecutive rows of
    ``observations`` (its last row is the observation after its last action) and ``T_e`` consecutive rows of the
    other arrays. Episodes end where ``terminations | truncations`` is true; the last step must end an episode.

    :param observations: ``(N + E, *obs_shape)`` array, or a dict of such arrays for Dict observation spaces
    :param actions: ``(N, *action_shape)``
    :param rewards: ``(N,)`` float
    :param terminations: ``(N,)`` bool, the episode ended in a terminal state (no bootstrap)
    :param truncations: ``(N,)`` bool, the episode was cut (time limit): the critic bootstraps through it
    :param observation_space: the observation space (inferred from the data when omitted)
    :param action_space: the action space (inferred from the data when omitted)
    :param metadata: free-form description (the dataset card): env id, behaviour policy, seed, ...
    :param infos: per-transition values the env reported in ``info`` after each step, ``(N,)`` arrays by key (e.g.
        ``"success"``)
    :param source_layout: the layout of the file it was read from (``sb3_crr.datasets.layouts``), set by the readers;
        not saved
    """

    observations: ObsArray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    observation_space: spaces.Space | None = None
    action_space: spaces.Space | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    infos: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    source_layout: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.observations, dict):
            if not self.observations:
                raise DatasetError("observations: an empty dict; pass one array per observation key.")
            self.observations = {key: as_field(f"observations[{key!r}]", v, True) for key, v in self.observations.items()}
        else:
            self.observations = as_field("observations", self.observations, allow_bool=True)
        self.actions = as_field("actions", self.actions)
        self.rewards = as_field("rewards", self.rewards)
        self.infos = {key: np.asarray(value) for key, value in self.infos.items()}
        self._check_consistency()
        declared = self.observation_space is not None or self.action_space is not None
        if self.observation_space is None:
            self.observation_space = _infer_space(self.observations)
        if self.action_space is None:
            self.action_space = _infer_space(self.actions)
        if isinstance(self.action_space, spaces.Box) and self.action_space.shape == ():
            raise DatasetError(
                f"actions: shape {self.actions.shape}, one number per step, but a continuous action is a vector; pass "
                "shape (N, action_dim), e.g. actions[:, None] for one action dimension (or integers for Discrete actions)."
            )
        if declared:  # a file's declared spaces must describe its data (actions outside a Box warn: see check_spaces)
            self._check_against(self.observation_space, self.action_space, "the dataset's declared", "warn")

    # ------------------------------------------------------------------ structure
    @property
    def n_transitions(self) -> int:
        return len(self.actions)

    @property
    def episode_ends(self) -> np.ndarray:
        """``(E,)`` int64: one past the index of each episode's last transition."""
        return np.flatnonzero(self.terminations | self.truncations) + 1

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self.episode_ends, prepend=0)

    @property
    def episode_returns(self) -> np.ndarray:
        """``(E,)`` undiscounted return of each episode."""
        return np.add.reduceat(self.rewards.astype(np.float64), np.r_[0, self.episode_ends[:-1]])

    @property
    def episode_successes(self) -> np.ndarray | None:
        """``(E,)`` bool: the env reported success (``info["success"]`` or ``info["is_success"]``) at the episode's
        last step; None when the data holds no such info."""
        for key in SUCCESS_KEYS:
            if key in self.infos:
                return self.infos[key][self.episode_ends - 1].astype(bool)
        return None

    @property
    def episode_terminated(self) -> np.ndarray:
        """``(E,)`` bool: the episode ended in a terminal state (rather than a truncation)."""
        return self.terminations[self.episode_ends - 1]

    def observation_rows(self) -> np.ndarray:
        """``(N,)`` int64: the row of ``observations`` that holds each transition's first observation."""
        episode_of = np.repeat(np.arange(self.n_episodes), self.episode_lengths)
        return np.arange(self.n_transitions) + episode_of

    def episode_start_rows(self) -> np.ndarray:
        """``(E,)`` int64: the row of ``observations`` that holds each episode's first observation."""
        return np.r_[0, self.episode_ends[:-1]] + np.arange(self.n_episodes)

    def select_episodes(self, episodes: np.ndarray | list[int]) -> OfflineDataset:
        """
        A new dataset of the given whole episodes, in the given order; the spaces and the card are kept, the card's
        summary of the data (``n_transitions``, ``n_episodes``, ``episode_returns``, where present) recomputed, and
        ``metadata["selected_episodes"]`` records which episodes of how many were taken.

        :param episodes: episode indices in ``[0, n_episodes)``, each at most once
        """
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        if len(episodes) == 0:
            raise DatasetError("episodes: no episode selected; pass at least one episode index.")
        if episodes.min() < 0 or episodes.max() >= self.n_episodes or len(np.unique(episodes)) != len(episodes):
            raise DatasetError(
                f"episodes: indices must be distinct and in [0, {self.n_episodes}), got range "
                f"[{episodes.min()}, {episodes.max()}] with {len(episodes) - len(np.unique(episodes))} repeated."
            )
        starts, ends = np.r_[0, self.episode_ends[:-1]], self.episode_ends
        steps = np.concatenate([np.arange(starts[e], ends[e]) for e in episodes])
        rows = np.concatenate([np.arange(starts[e] + e, ends[e] + e + 1) for e in episodes])
        if isinstance(self.observations, dict):
            observations: ObsArray = {key: value[rows] for key, value in self.observations.items()}
        else:
            observations = self.observations[rows]
        metadata = {**self.metadata, "selected_episodes": {"of": self.n_episodes, "episodes": episodes.tolist()}}
        selected = OfflineDataset(
            observations,
            self.actions[steps],
            self.rewards[steps],
            self.terminations[steps],
            self.truncations[steps],
            observation_space=self.observation_space,
            action_space=self.action_space,
            metadata=metadata,
            infos={key: value[steps] for key, value in self.infos.items()},
        )
        from sb3_crr.datasets.card import return_statistics

        summary: dict[str, Any] = {"n_transitions": selected.n_transitions, "n_episodes": len(episodes)}
        summary["episode_returns"] = return_statistics(selected)
        selected.metadata.update({key: value for key, value in summary.items() if key in self.metadata})
        return selected

    def __repr__(self) -> str:
        returns = self.episode_returns
        return (
            f"OfflineDataset({self.n_transitions} transitions, {self.n_episodes} episodes, "
            f"return min/mean/max {returns.min():.1f}/{returns.mean():.1f}/{returns.max():.1f}, "
            f"observation_space={self.observation_space}, action_space={self.action_space})"
        )

    # ------------------------------------------------------------------ validation
    def _check_consistency(self) -> None:
        n = len(self.actions)
        if n == 0:
            raise DatasetError("actions: the dataset is empty (0 transitions); pass a dataset with at least one step.")
        if self.rewards.shape == (n, 1):
            raise DatasetError(
                f"rewards: shape {self.rewards.shape}, one column of {n} rows; the dataset takes a 1-d array of length "
                f"{n} (one value per transition): pass rewards.reshape(-1)."
            )
        if self.rewards.ndim != 1 or len(self.rewards) != n:
            raise DatasetError(
                f"rewards: shape {self.rewards.shape} does not match actions' {n} transitions; it must be a 1-d array of "
                f"length {n} (one value per transition)."
            )
        self.terminations = as_flags("terminations", self.terminations, n)
        self.truncations = as_flags("truncations", self.truncations, n)
        for key, array in self.infos.items():
            if array.ndim == 0 or len(array) != n:
                rows = f"{len(array)} rows" if array.ndim else "a scalar"
                raise DatasetError(
                    f"infos[{key!r}]: {rows}, but the dataset has {n} transitions; infos hold one row per "
                    "transition (the info after each step)."
                )
        if not (self.terminations[-1] or self.truncations[-1]):
            warnings.warn(
                "The last episode neither terminates nor truncates at the end of the data; it is treated as truncated "
                "(the critic bootstraps from its last observation). Set truncations[-1] or terminations[-1] to silence this.",
                stacklevel=4,
            )
            self.truncations = self.truncations.copy()
            self.truncations[-1] = True
        n_episodes = int(np.count_nonzero(self.terminations | self.truncations))
        n_obs = _obs_len(self.observations)
        if n_obs != n + n_episodes:
            raise DatasetError(
                f"observations: {n_obs} rows, but {n} transitions in {n_episodes} episodes need {n + n_episodes} "
                "(each episode keeps its final observation: T + 1 rows per episode of T steps). If your file stores "
                "`next_observations` separately, build the dataset with `OfflineDataset.from_transitions`."
            )
        for name, array in [*_obs_items(self.observations), ("actions", self.actions), ("rewards", self.rewards)]:
            check_finite(name, array)

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space, rescale_actions: bool = False) -> None:
        """
        Check that the data fits the env's spaces; raise ``DatasetError`` naming the field otherwise.

        :param observation_space: the env's observation space
        :param action_space: the env's action space
        :param rescale_actions: when actions lie outside a Box's bounds, rescale them linearly from their own range
            into the bounds instead of raising (the dataset is modified in place)
        """
        outside = self._check_against(observation_space, action_space, "the env's", "return" if rescale_actions else "raise")
        if outside and isinstance(action_space, spaces.Box):
            low, high = action_space.low, action_space.high
            data_low, data_high = self.actions.min(axis=0), self.actions.max(axis=0)
            span = np.where(data_high > data_low, data_high - data_low, 1.0)
            scaled = low + (self.actions - data_low) / span * (high - low)
            self.actions = np.clip(scaled, low, high).astype(self.actions.dtype)  # clip only float round-off
            self.metadata["rescaled_actions_from"] = [data_low.tolist(), data_high.tolist()]

    def _check_against(self, observation_space: Any, action_space: Any, whose: str, outside: str) -> bool:
        """Check every field against the spaces; :return: whether actions lie outside a Box's bounds."""
        actions_outside = False
        for name, array, space in space_pairs(self.observations, self.actions, observation_space, action_space, whose):
            beyond = check_fit(name, array, space, whose, outside)
            actions_outside = actions_outside or (beyond and name == "actions")
        return actions_outside

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_transitions(
        cls,
        observations: ObsArray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: ObsArray,
        terminations: np.ndarray,
        truncations: np.ndarray,
        **kwargs: Any,
    ) -> OfflineDataset:
        """
        Build a dataset from flat ``(s, a, r, s', terminal, truncated)`` arrays (D4RL / SB3 layout).

        Consecutive transitions belong to one episode unless the first ends it; within an episode ``s'`` of a step
        must equal ``s`` of the next one (otherwise the episode is split there and the earlier part is truncated).
        """
        actions = as_field("actions", actions)
        n = len(actions)
        if n == 0:
            raise DatasetError("actions: the dataset is empty (0 transitions); pass a dataset with at least one step.")
        terminations = as_flags("terminations", terminations, n)
        truncations = as_flags("truncations", truncations, n).copy()
        observations, next_observations = _transition_observations(observations, next_observations, n)

        def rows(data: ObsArray, index: np.ndarray) -> ObsArray:
            if isinstance(data, dict):
                return {key: np.asarray(value)[index] for key, value in data.items()}
            return np.asarray(data)[index]

        def equal_rows(a: ObsArray, b: ObsArray) -> np.ndarray:
            if isinstance(a, dict):
                assert isinstance(b, dict)
                return np.logical_and.reduce([equal_rows(a[k], b[k]) for k in a])
            return (np.asarray(a).reshape(len(a), -1) == np.asarray(b).reshape(len(b), -1)).all(axis=1)

        ends = terminations | truncations
        if n > 1:
            chained = equal_rows(rows(next_observations, np.arange(n - 1)), rows(observations, np.arange(1, n)))
            broken = ~ends[:-1] & ~chained
            if broken.any():
                warnings.warn(
                    f"next_observations: at {int(broken.sum())} step(s) (first at {int(np.flatnonzero(broken)[0])}) the "
                    "next observation is not the following step's observation, yet no episode ends there; the episode "
                    "is split there and the earlier part marked truncated. Set terminations/truncations at those steps.",
                    stacklevel=2,
                )
            truncations[:-1] |= broken
            ends = terminations | truncations
        if not ends[-1]:
            warnings.warn(
                "The last episode neither terminates nor truncates at the end of the data; it is treated as truncated.",
                stacklevel=2,
            )
            truncations[-1] = True
            ends[-1] = True
        end_index = np.flatnonzero(ends)
        # Each episode's rows: its observations, then the next_observation of its last step.
        order = np.concatenate([np.arange(n), end_index])
        source_is_next = np.concatenate([np.zeros(n, bool), np.ones(len(end_index), bool)])
        position = np.concatenate([np.arange(n), end_index + 0.5])
        sort = np.argsort(position, kind="stable")
        order, source_is_next = order[sort], source_is_next[sort]

        def interleave(obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
            obs, next_obs = np.asarray(obs), np.asarray(next_obs)
            return np.where(source_is_next.reshape(-1, *([1] * (obs.ndim - 1))), next_obs[order], obs[order])

        if isinstance(observations, dict) and isinstance(next_observations, dict):  # same structure: checked above
            merged: ObsArray = {key: interleave(observations[key], next_observations[key]) for key in observations}
        else:
            merged = interleave(observations, next_observations)  # type: ignore[arg-type]
        return cls(merged, actions, rewards, terminations, truncations, **kwargs)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, compress: bool = True) -> None:
        """
        Write the dataset to one ``.npz`` file (our own format, read back by :meth:`load`), atomically: a temporary
        file renamed when complete, so that an interrupted write never leaves a half-written dataset.

        :param path: the output file (``.npz`` is appended when missing, as NumPy does)
        :param compress: zip-deflate the arrays (smaller file); ``False`` loads several times faster and can be
            memory-mapped (``load_dataset(path, mmap=True)``) for datasets larger than memory
        """
        arrays: dict[str, np.ndarray] = {}
        if isinstance(self.observations, dict):
            for key, value in self.observations.items():
                arrays[f"observations/{key}"] = value
        else:
            arrays["observations"] = self.observations
        arrays.update(actions=self.actions, rewards=self.rewards, terminations=self.terminations, truncations=self.truncations)
        arrays.update({f"infos/{key}": value for key, value in self.infos.items()})
        arrays[HEADER_KEY] = np.frombuffer(json.dumps(self.header()).encode(), dtype=np.uint8)
        final = os.fspath(path)
        final = final if final.endswith(".npz") else final + ".npz"
        from sb3_crr.atomic import atomic_path

        with atomic_path(final) as temporary, open(temporary, "wb") as file:
            (np.savez_compressed if compress else np.savez)(file, **arrays)  # type: ignore[arg-type]

    def header(self) -> dict[str, Any]:
        """The JSON header our files carry: the format, the spaces and the metadata (NumPy values as plain ones)."""
        metadata = _json_ready(self.metadata)
        try:
            json.dumps(metadata)
        except (TypeError, ValueError) as error:
            raise DatasetError(
                f"metadata: {error}; a dataset's metadata is saved as JSON, so its values must be numbers, strings, "
                "booleans, None, lists or dicts of them (NumPy scalars and arrays are converted)."
            ) from error
        return {
            "format": "sb3_crr.OfflineDataset",
            "version": 1,
            "metadata": metadata,
            "observation_space": _space_to_json(self.observation_space),
            "action_space": _space_to_json(self.action_space),
        }

    @classmethod
    def load(cls, path: str | os.PathLike, mmap: bool = False) -> OfflineDataset:
        """
        Read a ``.npz`` file in any layout ``sb3_crr.datasets.read_npz`` reads (ours, the flat ones).

        :param path: the file
        :param mmap: memory-map the arrays instead of reading them (an uncompressed file in the episode layout)
        """
        from sb3_crr.datasets.npz import read_npz

        return read_npz(path, mmap=mmap)


def _transition_observations(observations: Any, next_observations: Any, n: int) -> tuple[ObsArray, ObsArray]:
    """``observations`` and ``next_observations`` as arrays of ``n`` rows with the same structure and row shapes."""
    if isinstance(observations, dict) != isinstance(next_observations, dict):
        raise DatasetError(
            "next_observations: a dict where observations is an array (or the reverse); give both the same structure."
        )
    if isinstance(observations, dict):
        if set(observations) != set(next_observations):
            raise DatasetError(
                f"next_observations: keys {sorted(next_observations)} differ from observations' {sorted(observations)}; "
                "give both the same keys."
            )
        pairs: dict[str, Any] = {
            key: _transition_observations(observations[key], next_observations[key], n) for key in observations
        }
        return {k: pair[0] for k, pair in pairs.items()}, {k: pair[1] for k, pair in pairs.items()}
    obs = as_field("observations", observations, allow_bool=True)
    next_obs = as_field("next_observations", next_observations, allow_bool=True)
    if len(obs) != n:
        raise DatasetError(f"observations: {len(obs)} rows, but actions has {n}; every field needs one row per transition.")
    if next_obs.shape != obs.shape or next_obs.dtype.kind != obs.dtype.kind:
        raise DatasetError(
            f"next_observations: shape {next_obs.shape} ({next_obs.dtype}) differs from observations' {obs.shape} "
            f"({obs.dtype}); each row of next_observations is the observation after that step."
        )
    return obs, next_obs


def _infer_space(data: ObsArray) -> spaces.Space:
    if isinstance(data, dict):
        return spaces.Dict({key: _infer_space(value) for key, value in data.items()})
    if data.dtype == np.bool_:
        return spaces.MultiBinary(list(data.shape[1:]))
    if np.issubdtype(data.dtype, np.integer) and data.ndim == 1:
        low = min(int(data.min()), 0)
        return spaces.Discrete(int(data.max()) - low + 1, start=low)
    if np.issubdtype(data.dtype, np.integer):  # e.g. uint8 images: the dtype's own range
        info = np.iinfo(data.dtype)
        return spaces.Box(info.min, info.max, shape=data.shape[1:], dtype=data.dtype)
    return spaces.Box(-np.inf, np.inf, shape=data.shape[1:], dtype=data.dtype)


def _space_to_json(space: spaces.Space | None) -> Any:
    if space is None:
        return None
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {key: _space_to_json(value) for key, value in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "low": space.low.tolist(),
            "high": space.high.tolist(),
            "shape": list(space.shape),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    raise DatasetError(f"observation/action space {space} cannot be saved; Box, Discrete, MultiBinary and Dict are supported.")


def _json_ready(value: Any) -> Any:
    """``value`` with NumPy scalars and arrays (and tuples) as the Python numbers and lists JSON holds."""
    if isinstance(value, dict):
        return {key: _json_ready(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(item) for item in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _space_from_json(description: Any) -> spaces.Space | None:
    """The space a header describes; a damaged description is a ``DatasetError``."""
    if description is None:
        return None
    try:
        return _parse_space(description)
    except (KeyError, TypeError, ValueError, AssertionError, OverflowError) as error:
        raise DatasetError(
            f"header: the space description {str(description)[:80]!r} cannot be read ({type(error).__name__}: {error}); "
            "the file's header is damaged. Re-create the file, or rebuild the dataset from its arrays."
        ) from error


def _parse_space(description: dict[str, Any]) -> spaces.Space:
    kind = description["type"]
    if kind == "Dict":
        return spaces.Dict({key: _parse_space(value) for key, value in description["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(description["dtype"])
        shape = tuple(description["shape"])
        # integer bounds straight into their dtype: through float64, int64's extremes (2**63 - 1) would not come back
        bound_dtype = dtype if np.issubdtype(dtype, np.integer) else np.float64
        low = np.array(description["low"], dtype=bound_dtype).reshape(shape)
        high = np.array(description["high"], dtype=bound_dtype).reshape(shape)
        return spaces.Box(low.astype(dtype), high.astype(dtype), shape=shape, dtype=dtype)
    if kind == "Discrete":
        return spaces.Discrete(description["n"], start=description.get("start", 0))
    if kind == "MultiBinary":
        return spaces.MultiBinary(description["n"])
    raise ValueError(f"unknown space type {kind!r}")
