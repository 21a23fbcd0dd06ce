"""
The paper's table 7 at a CPU's scale: CRR exp, CRR binary max and BC from pixels (egocentric camera and
proprioception, the ResNet pixel encoder), each feed-forward (``MultiInputPolicy``) and recurrent
(``MultiInputLstmPolicy``, as the paper's agents are), on one locomotion task, dm-control's RodentRunGaps, from a
scripted dataset. The grid runs through ``benchmarks/paper_tables.py`` (one row schema, one
training process at a time); this script adds the scripted behaviours' returns as reference rows and writes the
table and the plot.

    PYTHONPATH=$PWD MUJOCO_GL=egl python -m sb3_crr collect --env dm_control/RodentRunGaps-v0 --behaviour rodent_gaits \\
        --episodes 40 --max-episode-steps 200 --image-size 32 --seed 0 --out benchmarks/data/rodent_run_gaps
    PYTHONPATH=$PWD MUJOCO_GL=egl python -m benchmarks.locomotion run
    PYTHONPATH=$PWD MUJOCO_GL=egl python -m benchmarks.locomotion references
    PYTHONPATH=$PWD python -m benchmarks.locomotion report

Each step is resumable: ``run`` skips the runs already in ``results.csv``, ``references`` rewrites its CSV.
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks import paper_tables, report, stats
from benchmarks.plots import figure

HERE = pathlib.Path(__file__).resolve().parent


TASK = "rodent-run-gaps"
RECURRENT_TASK = "rodent-run-gaps-lstm"  # the same data, recurrent agents (MultiInputLstmPolicy, 8-step windows)
OUT = HERE / "results" / "locomotion"
PRESETS = ("bc", "crr_exp_nocwp", "crr_binary_max_nocwp")
LABELS = {"bc": "BC", "crr_exp_nocwp": "CRR exp (no CWP)", "crr_binary_max_nocwp": "CRR binary max (no CWP)"}
# (task, preset) -> the table's label: every preset feed-forward, then recurrent
AGENTS = {(TASK, preset): LABELS[preset] for preset in PRESETS} | {
    (RECURRENT_TASK, preset): "recurrent " + LABELS[preset] for preset in PRESETS
}
# Table 7, "Rodent Gaps" (the paper's scale: RL Unplugged's replay of an online agent, 1000-step episodes; the
# paper's agents are recurrent).
PAPER = {"bc": (463, 137), "crr_exp_nocwp": (941, 17), "crr_binary_max_nocwp": (368, 36)}
EVAL_SEED = 10_000  # paper_tables evaluates seed s on envs seeded 10_000 + s


def run(args: argparse.Namespace) -> None:
    """The grid, one run at a time in this process (``paper_tables.run_grid`` with the local backend)."""
    import torch as th

    th.set_num_threads(1)
    batch_sizes = {TASK: args.batch_size, RECURRENT_TASK: args.sequence_batch_size}
    tasks = {"all": (TASK, RECURRENT_TASK), "feedforward": (TASK,), "recurrent": (RECURRENT_TASK,)}[args.agents]
    grid = []
    for task in tasks:
        batch_size = batch_sizes[task]
        protocol = paper_tables.Protocol(args.steps, args.snapshot_interval, args.n_episodes, batch_size, args.n_eval_envs)
        grid += paper_tables.make_grid(list(PRESETS), [paper_tables.parse_task(task)], args.seeds, protocol)
    outcomes = paper_tables.run_grid(grid, args.out / "results.csv", backend="local")
    failed = [outcome["label"] for outcome in outcomes if outcome["error"] is not None]
    if failed:
        raise SystemExit(f"{len(failed)} runs failed: {failed}")


def references(args: argparse.Namespace) -> None:
    """The returns of the scripted behaviours on the evaluation episodes' seeds (no camera: it does not act on them)."""
    from sb3_crr.datasets import load_dataset
    from sb3_crr.datasets.chunked import _actuator_names, rollout_episode
    from sb3_crr.datasets.scripted import RODENT_GAITS, ScriptedBehaviour, rodent_gaits, uniform_random
    from sb3_crr.envs import make_env

    dataset = load_dataset(paper_tables.TASKS[TASK][1])
    env_kwargs = dict(dataset.metadata["env_kwargs"])
    env_kwargs.pop("image_size", None)
    env = make_env(paper_tables.TASKS[TASK][0], cameras=(), **env_kwargs)
    noise = dataset.metadata["behaviour"]["noise_std"]
    behaviours = {
        "the dataset's behaviour (both gaits, switched every segment)": rodent_gaits(),
        f"fast gait alone (noise {noise})": ScriptedBehaviour([RODENT_GAITS["fast"]], noise=noise),
        f"slow gait alone (noise {noise})": ScriptedBehaviour([RODENT_GAITS["slow"]], noise=noise),
        "uniform random actions": uniform_random(),
    }
    rows = []
    for name, behaviour in behaviours.items():
        start = time.process_time()
        returns = []
        for episode in range(args.episodes):
            policy = behaviour.episode(np.random.default_rng([EVAL_SEED, episode]), _actuator_names(env))
            returns.append(float(rollout_episode(env, policy.act, seed=EVAL_SEED + episode)["rewards"].sum()))
        rows.append(
            dict(behaviour=name, mean_return=np.mean(returns), se=stats.standard_error(returns), episodes=len(returns))
        )
        print(f"{name}: {rows[-1]['mean_return']:.1f} ± {rows[-1]['se']:.1f} ({time.process_time() - start:.0f} s CPU)")
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "references.csv").open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_report(out: pathlib.Path) -> str:
    """``table.md`` and ``curves.png`` from ``results.csv`` and ``references.csv``."""
    rows = [row for row in report.load(out / "results.csv") if (row["task"], row["preset"]) in AGENTS]
    scores = stats.seed_scores(rows)
    finals = {
        agent: [
            row["mean_return"] for row in rows if (row["task"], row["preset"]) == agent and row["step"] == row["total_steps"]
        ]
        for agent in AGENTS
    }
    refs = list(csv.DictReader((out / "references.csv").open())) if (out / "references.csv").exists() else []
    lines = [
        "| agent | best snapshot (A.2), mean ± SE over seeds | last snapshot, mean ± SE | seeds | paper, table 7 |",
        "|---|---|---|---|---|",
    ]
    for (task, preset), label in AGENTS.items():
        best = list(scores.get((task, preset), {}).values())
        if not best:
            continue
        paper = PAPER[preset]
        lines.append(
            f"| {label} | {stats.format_mean_se(best)} | {stats.format_mean_se(finals[task, preset])} | {len(best)} "
            f"| {paper[0]} ± {paper[1]} (std) |"
        )
    dataset_mean = rows[0]["dataset_mean_return"]
    lines += ["", "| reference (not trained) | return, mean ± SE over episodes | episodes |", "|---|---|---|"]
    lines.append(f"| the dataset's episodes | {dataset_mean:.1f} | {rows[0]['dataset_transitions']} transitions |")
    lines += [
        f"| {ref['behaviour']} | {float(ref['mean_return']):.1f} ± {float(ref['se']):.1f} | {ref['episodes']} |"
        for ref in refs
    ]
    lines += ["", "Comparisons of the best-snapshot scores (difference ± SE; beyond 2 SE a verdict):", ""]
    pairs = [((task, preset), (task, "bc")) for task in (TASK, RECURRENT_TASK) for preset in PRESETS[1:]]
    pairs += [((RECURRENT_TASK, preset), (TASK, preset)) for preset in PRESETS]  # what memory adds
    for first, second in pairs:
        a, b = list(scores.get(first, {}).values()), list(scores.get(second, {}).values())
        if not a or not b:
            continue
        if min(len(a), len(b)) == 1:  # no standard error from one seed: no verdict
            lines.append(f"- {AGENTS[first]} − {AGENTS[second]}: {np.mean(a) - np.mean(b):+.1f} (one seed: no verdict)")
        else:
            diff, se, verdict = stats.compare(a, b)
            lines.append(f"- {AGENTS[first]} − {AGENTS[second]}: {diff:+.1f} ± {se:.1f} ({verdict})")
    _plot(rows, refs, out / "curves.png")
    return "\n".join(lines) + "\n"


def _plot(rows: list[dict[str, Any]], refs: list[dict[str, str]], path: pathlib.Path) -> None:
    with figure(path, 1, (6.5, 4), None, dpi=120) as axes:
        ax = axes[0]
        for (task, preset), label in AGENTS.items():
            steps, mean, _ = report._curves(rows, task, preset)
            if not len(steps):
                continue
            agent_rows = [row for row in rows if (row["task"], row["preset"]) == (task, preset)]
            by_step = [[row["mean_return"] for row in agent_rows if row["step"] == s] for s in steps]
            se = np.array([stats.standard_error(values) if len(values) > 1 else 0.0 for values in by_step])
            style = "--" if task == RECURRENT_TASK else "-"
            (line,) = ax.plot(steps, mean, marker="o", linestyle=style, label=label)
            ax.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.2)
        ax.axhline(rows[0]["dataset_mean_return"], color="grey", linestyle="--", linewidth=1, label="dataset mean")
        for ref, style in zip(refs[1:3], (":", "-.")):
            ax.axhline(float(ref["mean_return"]), color="black", linestyle=style, linewidth=1, label=ref["behaviour"])
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("return (200-step episodes)")
        ax.set_title("RodentRunGaps from pixels (32x32 camera + proprioception); mean ± SE over seeds", fontsize=9)
        ax.legend(fontsize=7)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    grid = sub.add_parser("run", help="train and evaluate the grid (resumable)")
    grid.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    grid.add_argument("--steps", type=int, default=1000, help="gradient steps per run")
    grid.add_argument("--snapshot-interval", type=int, default=500)
    grid.add_argument("--n-episodes", type=int, default=5, help="episodes per snapshot")
    grid.add_argument("--batch-size", type=int, default=64, help="transitions per minibatch (feed-forward agents)")
    grid.add_argument(
        "--sequence-batch-size", type=int, default=8, help="8-step windows per minibatch (recurrent agents; 8 = 64 frames)"
    )
    grid.add_argument("--agents", choices=("all", "feedforward", "recurrent"), default="all")
    grid.add_argument("--n-eval-envs", type=int, default=5)
    refs = sub.add_parser("references", help="the scripted behaviours' returns")
    refs.add_argument("--episodes", type=int, default=10)
    sub.add_parser("report", help="write table.md and curves.png")
    for command in sub.choices.values():
        command.add_argument("--out", type=pathlib.Path, default=OUT)
    args = parser.parse_args(argv)
    if args.command == "run":
        run(args)
    elif args.command == "references":
        references(args)
    else:
        text = write_report(args.out)
        (args.out / "table.md").write_text("# RodentRunGaps from pixels: results\n\n" + text)
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
