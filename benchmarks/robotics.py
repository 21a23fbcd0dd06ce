"""
CRR (binary max, exp) and BC on our gymnasium-robotics datasets, 3 seeds: success rate and return.

Each dataset is the whole replay of an online SAC agent (RL Unplugged style, ``python -m sb3_crr collect``); the env
is the one the dataset names (``CRR(env=None)``). Runs are appended to a JSON-lines file as they finish, so an
interrupted benchmark resumes where it stopped; the table is written from that file.

``python -m benchmarks.robotics --dataset benchmarks/data/pointmaze_umaze_dense.npz --steps 5000 --seeds 0 1 2``
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from typing import Any

import torch as th

from benchmarks import report
from benchmarks.stats import format_mean_se
from sb3_crr import CRR
from sb3_crr.datasets import load_dataset
from sb3_crr.envs import env_for_dataset
from sb3_crr.evaluation import evaluate, make_eval_env
from sb3_crr.presets import preset

RESULTS = pathlib.Path(__file__).parent / "results"
ROWS = ("crr_binary_max", "crr_exp", "bc")

MAIN = preset("main")  # the main command's recipe: its batch and learning rate


def run(dataset_path: str, name: str, steps: int, seed: int, episodes: int) -> dict[str, Any]:
    """Train one preset for ``steps`` gradient steps and evaluate the final policy in the dataset's eval env."""
    dataset = load_dataset(dataset_path)
    kwargs = preset(name)
    model = CRR(
        "MlpPolicy",
        dataset=dataset,
        batch_size=MAIN["batch_size"],
        learning_rate=MAIN["learning_rate"],
        seed=seed,
        policy_kwargs=dict(net_arch=[256, 256], critic_layer_norm=False),  # as the committed results were made
        # raw observations and one-step TD, as the committed runs were made
        **{"normalize_observations": False, "n_step": 1, **kwargs},
    )
    start = time.time()
    model.learn(steps)
    env = make_eval_env(lambda: env_for_dataset(dataset, eval_env=True), seed=seed + 1000)
    result = evaluate(model, env, n_episodes=episodes)  # in the preset's acting mode (CRR: CWP; BC: its mean)
    return {
        "dataset": dataset_path,
        "preset": name,
        "seed": seed,
        "steps": steps,
        "episodes": episodes,
        "return": result.mean,
        "success_rate": result.success_rate,
        "seconds": round(time.time() - start, 1),
    }


def mean_se(values: list[float | None]) -> str:
    """Mean ± standard error over seeds (sample std / sqrt(n)); "—" where the env reports no such value."""
    if any(value is None for value in values):
        return "—"
    return format_mean_se([value for value in values if value is not None], digits=2)


def _rate(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def table(runs: list[dict[str, Any]], dataset_path: str, command: str) -> list[str]:
    """The markdown section of one dataset: a row per preset, the behaviour data's row last."""
    dataset = load_dataset(dataset_path)
    card = dataset.metadata
    hyperparams = card["behaviour_hyperparams"]
    net_arch = hyperparams["policy_kwargs"]["net_arch"]
    successes, returns = dataset.episode_successes, dataset.episode_returns
    mine = [run_ for run_ in runs if run_["dataset"] == dataset_path]
    first = mine[0]
    lines = [
        f"## {card['env_id']}",
        "",
        f"Dataset `{dataset_path}`: {card['generation']}; {card['behaviour_algo']} for {card['steps']} env steps "
        f"(seed {card['seed']}, hidden layers {net_arch}, learning starts {hyperparams['learning_starts']}), "
        f"{dataset.n_episodes} episodes, {card['collection_seconds']:.0f} s to collect on one thread of a shared CPU. "
        f"Made by `OMP_NUM_THREADS=1 python -m sb3_crr collect --env {card['env_id']} --steps {card['steps']} "
        f"--net-arch {' '.join(map(str, net_arch))} --learning-starts {hyperparams['learning_starts']} "
        f"--seed {card['seed']} --out {dataset_path}`.",
        "",
        f"Command: `{command}`. Budget: {first['steps']} gradient steps per run, batch {MAIN['batch_size']}, "
        f"learning rate {MAIN['learning_rate']}, 256x256 networks, 21 atoms on [0, 100]; the final policy "
        f"evaluated for {first['episodes']} episodes (CRR rows act with CWP, BC with its mixture's mean) in the env the "
        "dataset names, seeded 1000 + the run's seed. A success is the env's `info[\"success\"]` at an episode's "
        "last step; the behaviour row counts the dataset's episodes the same way.",
        "",
        "| agent | success rate | return | seeds | per seed (success / return) |",
        "|---|---|---|---|---|",
    ]
    for name in ROWS:
        rows = sorted((run_ for run_ in mine if run_["preset"] == name), key=lambda run_: run_["seed"])
        if not rows:
            continue
        rates = [run_["success_rate"] for run_ in rows]
        per_seed = ", ".join(f"{_rate(run_['success_rate'])} / {run_['return']:.1f}" for run_ in rows)
        lines.append(
            f"| {name} | {mean_se(rates)} | {mean_se([run_['return'] for run_ in rows])} | {len(rows)} | {per_seed} |"
        )
    behaviour = f"{successes.mean():.2f}" if successes is not None else "—"
    lines.append(f"| dataset (behaviour) | {behaviour} | {returns.mean():.2f} (max {returns.max():.2f}) | — | — |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--dataset", nargs="+", required=True, help="dataset paths (or Minari ids)")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--runs", default=str(RESULTS / "robotics_runs.jsonl"), help="the JSON-lines file of runs")
    parser.add_argument("--out", default=str(RESULTS / "robotics.md"))
    args = parser.parse_args()
    th.set_num_threads(1)
    runs_path = pathlib.Path(args.runs)
    runs = [json.loads(line) for line in runs_path.read_text().splitlines()] if runs_path.exists() else []
    done = {(run_["dataset"], run_["preset"], run_["seed"], run_["steps"]) for run_ in runs}
    for dataset_path in args.dataset:
        for seed in args.seeds:
            for name in ROWS:
                if (dataset_path, name, seed, args.steps) in done:
                    continue
                record = run(dataset_path, name, args.steps, seed, args.episodes)
                runs.append(record)
                with runs_path.open("a") as file:
                    file.write(json.dumps(record) + "\n")
                print(json.dumps(record), flush=True)
    command = (
        f"python -m benchmarks.robotics --dataset {' '.join(args.dataset)} --steps {args.steps} "
        f"--seeds {' '.join(map(str, args.seeds))} --episodes {args.episodes}"
    )
    runs = [run_ for run_ in runs if run_["steps"] == args.steps and run_["seed"] in args.seeds]
    lines = ["# CRR and BC on gymnasium-robotics tasks: success rate and return", ""]
    lines += ["Mean ± standard error over seeds (one torch thread per run).", ""]
    for dataset_path in args.dataset:
        lines += [*table(runs, dataset_path, command), ""]
    report.write_generated(pathlib.Path(args.out), "\n".join(lines))  # the hand-written reading is kept
    print("\n".join(lines))


if __name__ == "__main__":
    main()
