"""
The learning check of the core issue: on the embedded cartpole-swingup dataset, CRR (binary max) against BC
(``filter="bc"``) with the same budget, seed and networks; prints both evaluation returns and the dataset's.

``python -m benchmarks.learning_check --steps 5000 --seeds 0 1 2`` (writes benchmarks/results/learning_check.md)
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np
import torch as th

from sb3_crr import CRR
from sb3_crr.cli import CARTPOLE
from sb3_crr.evaluation import evaluate, make_eval_env
from sb3_crr.presets import MAIN_STEPS, preset

RESULTS = pathlib.Path(__file__).parent / "results" / "learning_check.md"

MAIN = preset("main")  # the main command's recipe: its batch and learning rate


def run(filter_: str, advantage: str, steps: int, seed: int, episodes: int) -> tuple[float, float]:
    model = CRR(
        "MlpPolicy",
        CARTPOLE,
        filter=filter_,
        advantage=advantage,
        batch_size=MAIN["batch_size"],
        learning_rate=MAIN["learning_rate"],
        seed=seed,
        n_step=1,  # one-step TD, as the committed results were made
        policy_kwargs=dict(net_arch=[256, 256], critic_layer_norm=False),  # a plain MLP critic, likewise
    )
    start = time.time()
    model.learn(steps)
    result = evaluate(model, make_eval_env(CARTPOLE, seed=seed + 1000), n_episodes=episodes)
    return result.mean, time.time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=MAIN_STEPS)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    rows = {"crr_binary_max": ("binary", "max"), "bc": ("bc", "mean")}
    scores: dict[str, list[float]] = {name: [] for name in rows}
    for seed in args.seeds:
        for name, (filter_, advantage) in rows.items():
            score, seconds = run(filter_, advantage, args.steps, seed, args.episodes)
            scores[name].append(score)
            print(f"seed {seed} {name:15s} return {score:7.1f}  ({seconds:.0f} s)", flush=True)
    from sb3_crr.datasets import load_dataset

    dataset_returns = load_dataset(CARTPOLE).episode_returns
    lines = [
        "# Learning check: CRR (binary max) against BC on the embedded cartpole-swingup dataset",
        "",
        f"Command: `python -m benchmarks.learning_check --steps {args.steps} --seeds {' '.join(map(str, args.seeds))} "
        f"--episodes {args.episodes} --threads {args.threads}`",
        f"Budget: {args.steps} gradient steps, batch {MAIN['batch_size']}, learning rate "
        f"{MAIN['learning_rate']}, 256x256 networks, 5 mixture components, 21 atoms on [0, 100]; "
        f"{args.episodes} evaluation episodes per seed, each agent acting by its default mode (CRR: cwp, BC: deterministic) "
        "and with its default observations (CRR: standardised by the dataset's statistics, BC: raw).",
        "",
        "| agent | " + " | ".join(f"seed {s}" for s in args.seeds) + " | mean ± std |",
        "|---|" + "---|" * (len(args.seeds) + 1),
    ]
    for name, values in scores.items():
        cells = " | ".join(f"{v:.1f}" for v in values)
        lines.append(f"| {name} | {cells} | {np.mean(values):.1f} ± {np.std(values):.1f} |")
    lines += [
        "",
        f"Dataset: {len(dataset_returns)} episodes, return mean {dataset_returns.mean():.1f}, "
        f"max {dataset_returns.max():.1f}.",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
