"""
Does bf16 training return what fp32 training returns? The same runs (seed, data, recipe) in each precision
(``--precisions``: fp32 first, then bf16 by default, or bf16-matmul).

3 seeds x 2 tasks (the embedded cartpole-swingup dataset, benchmarks/data/walker_walk.npz), 10,000 gradient steps,
batch 256, learning rate 3e-4, 256x256 networks, the ``crr_binary_max`` preset (CWP acting), 10 evaluation
episodes per run. The loss curves (``train/critic_loss``, ``train/actor_loss``, means over 100-step windows) of the
two precisions are compared seed by seed, against the seed-to-seed spread of fp32 as the noise reference.

    python -m benchmarks.precision            # runs what is missing, then writes results/precision.md

Each finished run is appended to results/precision_runs.jsonl (an interrupted study resumes there); one training
process at a time, one torch thread.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import KVWriter, Logger

from benchmarks.paper_tables import TASKS
from benchmarks.report import write_generated
from benchmarks.speed import machine
from benchmarks.stats import format_mean_se
from sb3_crr import precision as precision_support

HERE = pathlib.Path(__file__).resolve().parent


RESULTS = HERE / "results" / "precision.md"
RUNS = HERE / "results" / "precision_runs.jsonl"
PRESET = "crr_binary_max"
# n_step=1 and a plain MLP critic: one-step TD without the LayerNorm torso, as the committed results were made
RECIPE = dict(batch_size=256, learning_rate=3e-4, n_step=1, policy_kwargs=dict(net_arch=[256, 256], critic_layer_norm=False))
LOSSES = ("critic_loss", "actor_loss")


class _Curves(KVWriter):
    """An SB3 ``KVWriter`` that keeps the loss values of every dump."""

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {name: [] for name in LOSSES}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        for name in LOSSES:
            if f"train/{name}" in key_values:
                self.values[name].append(float(key_values[f"train/{name}"]))

    def close(self) -> None:
        pass


def run(task: str, precision: str, seed: int, steps: int, episodes: int, window: int) -> dict[str, Any]:
    """Train one run, evaluate it; the result as one JSON-able dict."""
    from sb3_crr import CRR
    from sb3_crr.evaluation import evaluate, make_eval_env
    from sb3_crr.presets import preset

    env_id, source = TASKS[task]
    model = CRR("MlpPolicy", env_id, dataset=source, seed=seed, device="cpu", precision=precision, **preset(PRESET), **RECIPE)
    curves = _Curves()
    model.set_logger(Logger(None, [curves]))
    start = time.perf_counter()
    model.learn(steps, log_interval=window)
    train_seconds = time.perf_counter() - start
    result = evaluate(model, make_eval_env(env_id, seed=10_000 + seed), n_episodes=episodes)
    return dict(
        task=task,
        precision=precision,
        seed=seed,
        steps=steps,
        mean_return=result.mean,
        returns=result.returns.tolist(),
        train_seconds=train_seconds,
        curves=curves.values,
    )


def _load(path: pathlib.Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _mean_se(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.1f}" if values else "-"
    return format_mean_se(values)


def _relative_gap(a: list[float], b: list[float]) -> float:
    """Mean over the curve of |a - b| / (|a| + |b|) * 2: 0 for equal curves, scale-free."""
    x, y = np.asarray(a), np.asarray(b)
    n = min(len(x), len(y))
    return float(np.mean(2 * np.abs(x[:n] - y[:n]) / (np.abs(x[:n]) + np.abs(y[:n]) + 1e-12)))


def report(
    runs: list[dict[str, Any]], seeds: list[int], command: str, episodes: int, window: int, precisions: list[str]
) -> str:
    """The returns and loss-curve tables of each of ``precisions[1:]`` against ``precisions[0]`` (fp32)."""
    reference, others = precisions[0], precisions[1:]
    lines = [
        f"# {', '.join(others)} against {reference}: returns and loss curves",
        "",
        f"Written by `{command}` (see `benchmarks/precision.py`): preset `{PRESET}`, batch 256, learning rate 3e-4,",
        f"256x256 networks, the same seeds and data in every precision; returns are the mean of {episodes} evaluation",
        "episodes per run; mean ± standard error over seeds (the paired difference: over the seeds' differences).",
        f"Machine: {machine()}, torch {th.__version__}, Python {platform.python_version()}, one torch thread.",
        "",
        f"| task | precision | steps | {reference} return | return | - {reference} (paired) | {reference} train s | train s |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    by = {(r["task"], r["precision"], r["seed"]): r for r in runs}
    gaps = []
    for task in TASKS:
        for other in others:
            pairs = [(by.get((task, reference, s)), by.get((task, other, s))) for s in seeds]
            pairs = [(a, b) for a, b in pairs if a and b]
            if not pairs:
                continue
            base = [a["mean_return"] for a, _ in pairs]
            tried = [b["mean_return"] for _, b in pairs]
            diff = [b - a for a, b in zip(base, tried)]
            seconds = [statistics.mean(r["train_seconds"] for r in side) for side in zip(*pairs)]
            lines.append(
                f"| {task} | {other} | {pairs[0][0]['steps']} | {_mean_se(base)} | {_mean_se(tried)} | {_mean_se(diff)} "
                f"| {seconds[0]:.0f} | {seconds[1]:.0f} |"
            )
            for name in LOSSES:
                same_seed = [_relative_gap(a["curves"][name], b["curves"][name]) for a, b in pairs]
                across = [_relative_gap(a["curves"][name], c["curves"][name]) for (a, _), (c, _) in zip(pairs, pairs[1:])]
                final = [(np.mean(a["curves"][name][-10:]), np.mean(b["curves"][name][-10:])) for a, b in pairs]
                gaps.append((task, other, name, same_seed, across, final))
    lines += [
        "",
        f"Loss curves: the relative gap mean |a - b| / ((|a| + |b|) / 2) over the {window}-step windows of a run,",
        f"between a precision and {reference} of the same seed, and between {reference} runs of two different seeds (the",
        f"noise reference); the last {10 * window} steps' mean loss of each precision (mean over seeds).",
        "",
        f"| task | precision | loss | gap vs {reference}, same seed | gap {reference} vs {reference}, other seed "
        f"| final {reference} | final |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for task, other, name, same_seed, across, final in gaps:
        lines.append(
            f"| {task} | {other} | {name} | {statistics.mean(same_seed):.3f} | "
            f"{statistics.mean(across) if across else float('nan'):.3f} | "
            f"{np.mean([f[0] for f in final]):.4g} | {np.mean([f[1] for f in final]):.4g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["cartpole-swingup", "walker-walk"], choices=list(TASKS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--window", type=int, default=100, help="gradient steps per point of the loss curves")
    parser.add_argument(
        "--precisions", nargs="+", default=["fp32", "bf16"], help="the reference (fp32) first, then those compared with it"
    )
    parser.add_argument("--runs", type=pathlib.Path, default=RUNS)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
    args = parser.parse_args(argv)
    for precision in args.precisions:
        reason = precision_support.unsupported_reason(precision_support.check_precision(precision), th.device("cpu"))
        if reason is not None:  # the model would warn and train in fp32: the comparison would be fp32 with itself
            raise SystemExit(f"--precisions {precision}: {reason}; run this study where the hardware has the units.")
    th.set_num_threads(1)
    done = {(r["task"], r["precision"], r["seed"], r["steps"]) for r in _load(args.runs)}
    for task in args.tasks:
        for seed in args.seeds:
            for precision in args.precisions:
                if (task, precision, seed, args.steps) in done:
                    continue
                result = run(task, precision, seed, args.steps, args.episodes, args.window)
                print(
                    f"{task} seed {seed} {precision}: return {result['mean_return']:.1f} ({result['train_seconds']:.0f} s)",
                    flush=True,
                )
                with args.runs.open("a") as file:
                    file.write(json.dumps(result) + "\n")
    runs = [r for r in _load(args.runs) if r["steps"] == args.steps and r["task"] in args.tasks]
    command = " ".join(["python", "-m", "benchmarks.precision", *(argv if argv is not None else sys.argv[1:])])
    write_generated(args.out, report(runs, args.seeds, command, args.episodes, args.window, args.precisions))
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
