"""``python -m sb3_crr datasets info PATH``: size, episodes, returns, action ranges and the critic support they imply."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

from sb3_crr.datasets.dataset import OfflineDataset
from sb3_crr.datasets.layouts import EPISODES, FLAT_D4RL, FLAT_GYMNASIUM
from sb3_crr.datasets.load import load_dataset
from sb3_crr.datasets.validation import implied_support

LAYOUT_WORDS = {
    EPISODES: "episodes (observations with one final row per episode; terminations, truncations)",
    FLAT_GYMNASIUM: "flat (s, a, r, s') with gymnasium's names: next_observations, terminations, truncations",
    FLAT_D4RL: "flat (s, a, r[, s']) with D4RL's names: terminals, timeouts",
}


def _nbytes(dataset: OfflineDataset) -> int:
    observations = dataset.observations
    obs_bytes = sum(v.nbytes for v in observations.values()) if isinstance(observations, dict) else observations.nbytes
    return obs_bytes + sum(a.nbytes for a in (dataset.actions, dataset.rewards, dataset.terminations, dataset.truncations))


def describe(dataset: OfflineDataset, gamma: float = 0.99) -> str:
    """
    A human-readable summary of the dataset.

    :param dataset: the dataset
    :param gamma: discount factor for the implied critic support
    :return: the summary, several lines
    """
    returns, lengths = dataset.episode_returns, dataset.episode_lengths
    n_terminated = int(dataset.episode_terminated.sum())
    rewards, nbytes = dataset.rewards, _nbytes(dataset)
    lines = [] if dataset.source_layout is None else [f"layout           {LAYOUT_WORDS[dataset.source_layout]}"]
    lines += [
        f"transitions      {dataset.n_transitions}",
        f"episodes         {dataset.n_episodes} ({n_terminated} terminated, {dataset.n_episodes - n_terminated} truncated)",
        f"episode length   min {lengths.min()}  mean {lengths.mean():.1f}  max {lengths.max()}",
        f"episode return   min {returns.min():.2f}  mean {returns.mean():.2f}  max {returns.max():.2f}  "
        f"std {returns.std():.2f}",
        f"reward           min {rewards.min():.4g}  mean {rewards.mean():.4g}  max {rewards.max():.4g}",
        f"memory           {nbytes / 2**20:.2f} MiB ({nbytes / dataset.n_transitions:.0f} bytes/transition)",
        f"observation      {dataset.observation_space}",
        f"action space     {dataset.action_space}",
    ]
    if np.issubdtype(dataset.actions.dtype, np.floating):
        flat = dataset.actions.reshape(dataset.n_transitions, -1)
        low, high = flat.min(axis=0), flat.max(axis=0)
        ranges = "  ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in zip(low, high, strict=True))
        lines.append(f"action ranges    {ranges}")
    successes = dataset.episode_successes
    if successes is not None:
        lines.append(f"success rate     {successes.mean():.3f} (episodes whose last step reports success)")
    v_min, v_max = implied_support(dataset, gamma)
    if dataset.episode_terminated.all():  # implied_support's finite horizon: nothing bootstraps past the data
        basis = f"r (1 - gamma^T) / (1 - gamma), T = {int(dataset.episode_lengths.max())}: every episode terminates"
    else:
        basis = "r / (1 - gamma)"
    lines.append(f"critic support   v_min <= {v_min:.4g}, v_max >= {v_max:.4g} (gamma={gamma}: {basis})")
    card = {key: value for key, value in dataset.metadata.items() if key != "package_versions"}
    if card:
        lines.append("metadata         " + json.dumps(card, default=str))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print the summary of a dataset.

    :param argv: ``[PATH, --gamma G]``
    :return: the exit status
    """
    from sb3_crr.cli import OneLineParser

    parser = OneLineParser(prog="python -m sb3_crr datasets info", description=__doc__.strip().split(":")[0])
    parser.add_argument("path", help="a .npz / .hdf5 / .pkl file, a Minari dataset directory or id, an embedded env id")
    parser.add_argument("--gamma", type=float, default=0.99, help="discount for the implied critic support")
    parser.add_argument("--mmap", action="store_true", help="memory-map the file instead of reading it (large datasets)")
    args = parser.parse_args(argv)
    dataset = load_dataset(args.path, mmap=args.mmap)
    on_disk = f" ({os.path.getsize(args.path) / 2**20:.2f} MiB on disk)" if os.path.isfile(args.path) else ""
    print(f"dataset          {args.path}{on_disk}")
    print(describe(dataset, args.gamma))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
