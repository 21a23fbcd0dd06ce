"""
Offline evaluation against the env on the embedded cartpole-swingup dataset: CRR (binary max) and BC are trained on
the training episodes of a split; FQE and the dataset metrics judge them on the held-out episodes alone; rollouts in
the env give each policy's true discounted return (γ = 0.99, the quantity FQE estimates) and its undiscounted one.

``python -m benchmarks.ope_check --steps 5000 --fqe-steps 10000 --seeds 0 1 2`` (writes benchmarks/results/ope_check.md;
one CSV row per run in ope_check.csv, read back on a rerun so that finished runs are skipped; ``--out DIR`` writes
elsewhere, and a budget other than the rows' is refused rather than mixed in)
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import time

import numpy as np
import torch as th

from benchmarks.report import check_budget, write_generated
from benchmarks.stats import format_mean_se
from sb3_crr import CRR
from sb3_crr.cli import CARTPOLE
from sb3_crr.datasets import load_dataset
from sb3_crr.evaluation import make_eval_env
from sb3_crr.ope import FQE, METRICS, dataset_metrics, split_dataset
from sb3_crr.presets import preset

RESULTS = pathlib.Path(__file__).parent / "results"
AGENTS = {"crr_binary_max": dict(filter="binary", advantage="max"), "bc": dict(filter="bc")}
COLUMNS = ["agent", "seed", "fqe", "true_discounted", "true_return", *METRICS, "seconds"]

MAIN = preset("main")  # the main command's recipe: its batch and learning rate
#: The flags that set a row's budget, recorded beside the rows: a rerun with others would mix budgets in one table.
BUDGET = ("steps", "fqe_steps", "episodes", "validation_fraction")
BUDGET_FILE = "ope_check_budget.json"


def discounted_returns(model: CRR, seed: int, episodes: int, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """:return: ``(episodes,)`` discounted and undiscounted returns of ``predict(deterministic=True)`` in the env."""
    env = make_eval_env(CARTPOLE, seed=seed)
    discounted, undiscounted = [], []
    for _ in range(episodes):
        obs, done, t, total, total_discounted = env.reset(), False, 0, 0.0, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, dones, _ = env.step(action)
            total += float(reward[0])
            total_discounted += gamma**t * float(reward[0])
            done, t = bool(dones[0]), t + 1
        discounted.append(total_discounted)
        undiscounted.append(total)
    return np.array(discounted), np.array(undiscounted)


def run(agent: str, seed: int, args: argparse.Namespace) -> dict[str, float]:
    start = time.time()
    train, validation = split_dataset(load_dataset(CARTPOLE), args.validation_fraction, seed=seed)
    model = CRR(
        "MlpPolicy",
        CARTPOLE,
        dataset=train,
        batch_size=MAIN["batch_size"],
        learning_rate=MAIN["learning_rate"],
        seed=seed,
        policy_kwargs=dict(net_arch=[256, 256], critic_layer_norm=False),  # as the committed results were made
        # as the committed results were made: raw observations, one-step TD, and a critic trained beside BC's policy
        # (BC trains one only for an acting mode that uses it: CWP's while training); π is noise-off acting
        normalize_observations=False,
        n_step=1,
        acting_mode="cwp",
        **AGENTS[agent],
    )
    model.learn(args.steps)
    model.acting_mode = "deterministic"  # π: predict(deterministic=True), for the metrics, FQE and the rollouts
    metrics = dataset_metrics(model, validation)
    fqe = FQE(model, validation, seed=seed).fit(args.fqe_steps).initial_state_value()
    discounted, undiscounted = discounted_returns(model, seed + 1000, args.episodes, model.gamma)
    row = {"agent": agent, "seed": seed, "fqe": fqe, "true_discounted": discounted.mean(), "true_return": undiscounted.mean()}
    return {**row, **metrics, "seconds": round(time.time() - start)}


def report(rows: list[dict[str, str]], args: argparse.Namespace) -> str:
    lines = [
        "# Offline evaluation against the env: FQE and the dataset metrics on held-out episodes",
        "",
        f"Command: `python -m benchmarks.ope_check --steps {args.steps} --fqe-steps {args.fqe_steps} --seeds "
        f"{' '.join(map(str, sorted({int(row['seed']) for row in rows})))} --episodes {args.episodes} "
        f"--validation-fraction {args.validation_fraction}`",
        f"Each seed splits the embedded cartpole-swingup dataset (45 episodes) by episode ({args.validation_fraction} held "
        f"out), trains each agent {args.steps} gradient steps on the rest (batch 256, learning rate 3e-4, 256x256), fits "
        f"FQE ({args.fqe_steps} steps, scalar critic, defaults) on the held-out episodes only, and rolls the policy out "
        f"{args.episodes} episodes in the env. Values are discounted with γ = 0.99 unless named `return`. Mean ± SE "
        "over seeds.",
        "",
        "| agent | FQE (held-out data) | true discounted (env) | critic's initial-state value | return (env) | "
        "TD error | action difference |",
        "|---|---|---|---|---|---|---|",
    ]
    for agent in AGENTS:
        mine = [row for row in rows if row["agent"] == agent]
        if not mine:
            continue
        cells = [
            format_mean_se([float(row[key]) for row in mine], digits=2)
            for key in ("fqe", "true_discounted", "initial_state_value")
        ]
        cells += [
            format_mean_se([float(row[key]) for row in mine], digits=2)
            for key in ("true_return", "td_error", "action_difference")
        ]
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    lines += ["", "Per seed: whether FQE orders the two agents as the env does.", ""]
    for seed in sorted({int(row["seed"]) for row in rows}):
        pair = {row["agent"]: row for row in rows if int(row["seed"]) == seed}
        if len(pair) == len(AGENTS):
            a, b = (pair[name] for name in AGENTS)
            agree = (float(a["fqe"]) > float(b["fqe"])) == (float(a["true_discounted"]) > float(b["true_discounted"]))
            lines.append(f"- seed {seed}: {'agrees' if agree else 'disagrees'}")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--fqe-steps", type=int, default=10_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--validation-fraction", type=float, default=0.2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS, help="folder of ope_check.csv and .md")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "ope_check.csv"
    rows = list(csv.DictReader(path.open())) if path.exists() else []
    check_budget(args.out / BUDGET_FILE, {key: getattr(args, key) for key in BUDGET}, path)
    for seed in args.seeds:
        for agent in AGENTS:
            if any(row["agent"] == agent and int(row["seed"]) == seed for row in rows):
                continue
            row = run(agent, seed, args)
            rows.append({key: str(value) for key, value in row.items()})
            with path.open("w", newline="") as file:
                writer = csv.DictWriter(file, fieldnames=COLUMNS)
                writer.writeheader()
                writer.writerows(rows)
            print({key: row[key] for key in ("agent", "seed", "fqe", "true_discounted", "true_return", "seconds")}, flush=True)
    write_generated(args.out / "ope_check.md", report(rows, args))  # the hand-written reading is kept


if __name__ == "__main__":
    main()
