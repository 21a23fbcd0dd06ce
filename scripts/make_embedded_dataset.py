"""
Regenerate the dataset that ships inside the package: ``sb3_crr/datasets/data/cartpole_swingup.npz``.

The whole replay of a SAC agent trained online for 45 episodes (45k steps) on ``dm_control/cartpole-swingup-v0``:
5 episodes of random warm-up, then a policy that goes from poor to good, so the data mixes every quality.

``python scripts/make_embedded_dataset.py`` (about 10 minutes on one CPU core)
"""

from __future__ import annotations

import argparse
import pathlib
import time

import torch

from sb3_crr.datasets.collect import collect_replay
from sb3_crr.datasets.embedded import EMBEDDED

ENV_ID = "dm_control/cartpole-swingup-v0"
HYPERPARAMS = dict(learning_starts=5_000, policy_kwargs=dict(net_arch=[256, 256]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=45_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=EMBEDDED[ENV_ID])
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    dataset, _ = collect_replay(ENV_ID, args.steps, "SAC", seed=args.seed, hyperparams=HYPERPARAMS, progress_bar=True)
    dataset.metadata["made_by"] = "scripts/make_embedded_dataset.py"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    dataset.save(args.out)
    returns = dataset.episode_returns
    print(f"wrote {args.out}: {args.out.stat().st_size / 2**20:.2f} MiB in {time.perf_counter() - start:.0f} s")
    print(f"{dataset.n_transitions} transitions, {dataset.n_episodes} episodes")
    print(f"episode returns min/mean/max: {returns.min():.1f} / {returns.mean():.1f} / {returns.max():.1f}")
    print("returns in order:", " ".join(f"{r:.0f}" for r in returns))


if __name__ == "__main__":
    main()
