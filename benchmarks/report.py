"""
From the benchmark's ``results.csv`` (one row per preset, task, seed and snapshot): the markdown table laid out like
the paper's table 5, the plots (learning curves, CWP ablation, K-step ablation, binary filter's kept fraction
against return), the aggregate statistics over tasks (IQM and optimality gap with bootstrap confidence intervals),
and the paper's qualitative findings checked on the numbers.

``python -m benchmarks.report benchmarks/results/paper_tables``
"""

from __future__ import annotations

import json
import math
import pathlib
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.claims import CWP_PAIRS, check_claims
from benchmarks.plots import figure
from benchmarks.rows import load
from benchmarks.stats import iqm_and_gap, seed_scores, summary

PRESET_ORDER = [
    "bc",
    "crr_exp_nocwp",
    "crr_exp",
    "crr_exp_max_nocwp",
    "crr_exp_max",
    "crr_binary_nocwp",
    "crr_binary",
    "crr_binary_max_nocwp",
    "crr_binary_max",
    "crr_binary_max_kstep5",
    "d3rlpy_bc",
    "d3rlpy_crr",
    "d3rlpy_bcq",
    "d4pg",
    "abm",
    "bcq",
]
TASK_ORDER = ["cartpole-swingup", "walker-walk", "cheetah-run"]
CRR_PRESETS = [name for name in PRESET_ORDER if name.startswith("crr_") and "kstep" not in name]


# ---------------------------------------------------------------------------------------------------- scores
HAND_WRITTEN = "## Reading"  # a generated report keeps its hand-written section from this heading on


def write_generated(path: pathlib.Path, text: str) -> None:
    """
    Write a generated report to ``path``, keeping the hand-written part of the file already there: everything from
    its first line that starts with ``HAND_WRITTEN`` on follows the new text.

    :param path: the report's file
    :param text: the generated part
    """
    kept = ""
    if path.exists():
        old = path.read_text()
        at = old.find("\n" + HAND_WRITTEN)
        kept = old[at + 1 :] if at >= 0 else (old if old.startswith(HAND_WRITTEN) else "")
    path.write_text(text.rstrip("\n") + "\n\n" + kept if kept else text)


def check_budget(record: pathlib.Path, budget: dict[str, Any], rows: pathlib.Path) -> None:
    """
    Record the budget of the rows in ``rows``, or refuse a run of another one: rows of two budgets would be read as
    one table.

    :param record: the JSON file beside the rows that holds their budget (written by the run that starts them)
    :param budget: this run's flags that set a row's budget
    :param rows: the rows' CSV (without it, any budget starts the folder; rows without a record are taken as they are)
    :raise SystemExit: the rows were made with another budget (one line, naming both and the fix)
    """
    recorded = json.loads(record.read_text()) if rows.exists() and record.exists() else None
    if recorded is not None and recorded != budget:
        changed = [key for key in sorted(set(recorded) | set(budget)) if recorded.get(key) != budget.get(key)]
        differ = ", ".join(f"{key} {recorded.get(key)} (this run: {budget.get(key)})" for key in changed)
        raise SystemExit(f"{rows}: its rows were made with {differ}; pass --out to another folder for this budget.")
    if recorded is None:
        record.write_text(json.dumps(budget, indent=1) + "\n")


def _ordered(names: Sequence[str], order: Sequence[str]) -> list[str]:
    known = [name for name in order if name in names]
    return known + sorted(set(names) - set(known))


def dataset_returns(rows: Sequence[dict[str, Any]]) -> dict[str, tuple[float, float]]:
    """:return: ``{task: (dataset mean episode return, dataset max episode return)}``"""
    return {row["task"]: (row["dataset_mean_return"], row["dataset_max_return"]) for row in rows}


# ---------------------------------------------------------------------------------------------------- table
def markdown_table(rows: Sequence[dict[str, Any]], presets: Sequence[str] | None = None) -> str:
    """
    Rows tasks, columns presets, cells ``mean ± std`` over seeds of the best-snapshot scores, the best of a row in
    bold (ties all bold), and the dataset's mean (and best) episode return.

    :param rows: the CSV rows
    :param presets: the columns (default: every preset in the rows, in the paper's order)
    :return: the markdown table
    """
    stats = summary(rows)
    tasks = _ordered({task for task, _ in stats}, TASK_ORDER)
    presets = list(presets) if presets is not None else _ordered({preset for _, preset in stats}, PRESET_ORDER)
    data = dataset_returns(rows)
    lines = [
        "| task | " + " | ".join(presets) + " | dataset mean (max) |",
        "|---|" + "---|" * len(presets) + "---|",
    ]
    for task in tasks:
        means = [stats[(task, p)][0] for p in presets if (task, p) in stats]
        best = max(means) if means else math.nan
        cells = []
        for preset in presets:
            if (task, preset) not in stats:
                cells.append("—")
                continue
            mean, std, n = stats[(task, preset)]
            cell = f"{mean:.1f} ± {std:.1f}"
            if n < 3:
                cell += f" ({n} seed{'s' if n > 1 else ''})"
            cells.append(f"**{cell}**" if mean == best else cell)
        mean_return, max_return = data[task]
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {mean_return:.1f} ({max_return:.1f}) |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------- aggregates
def normalised_scores(rows: Sequence[dict[str, Any]]) -> tuple[dict[str, np.ndarray], list[str]]:
    """
    Seed scores normalised per task by its dataset: 0 is the dataset's mean episode return, 1 its best episode.

    :param rows: the CSV rows
    :return: ``{preset: (n_seeds, n_tasks) array}`` for the presets with the same seeds on every task, and the tasks
    """
    scores = seed_scores(rows)
    data = dataset_returns(rows)
    tasks = _ordered({task for task, _ in scores}, TASK_ORDER)
    out = {}
    for preset in _ordered({preset for _, preset in scores}, PRESET_ORDER):
        if not all((task, preset) in scores for task in tasks):
            continue
        seeds = sorted(set.intersection(*(set(scores[(task, preset)]) for task in tasks)))
        if not seeds:
            continue
        matrix = np.empty((len(seeds), len(tasks)))
        for j, task in enumerate(tasks):
            low, high = data[task]
            for i, seed in enumerate(seeds):
                matrix[i, j] = (scores[(task, preset)][seed] - low) / max(high - low, 1e-8)
        out[preset] = matrix
    return out, tasks


def aggregate(rows: Sequence[dict[str, Any]], reps: int = 2000) -> tuple[dict[str, Any], str]:
    """
    IQM and optimality gap over tasks and seeds, with 95% stratified-bootstrap confidence intervals.

    Uses ``rliable`` when it imports, else the same computation in plain numpy (the backend used is returned).

    :param rows: the CSV rows
    :param reps: bootstrap replications
    :return: ``({preset: (point (2,), interval (2, 2))}, backend)``: index 0 is IQM, 1 the optimality gap
    """
    score_dict, _ = normalised_scores(rows)
    if not score_dict:
        return {}, "none"
    return iqm_and_gap(score_dict, reps)


# ---------------------------------------------------------------------------------------------------- findings
def findings(rows: Sequence[dict[str, Any]]) -> str:
    """
    The paper's qualitative findings (``benchmarks.claims.CLAIMS``) checked on these numbers, per task.

    :param rows: the CSV rows
    :return: markdown bullet lists
    """
    tasks = _ordered({task for task, _ in seed_scores(rows)}, TASK_ORDER)
    dataset_means = {task: mean for task, (mean, _) in dataset_returns(rows).items()}
    return check_claims(rows, tasks, CRR_PRESETS, dataset_means)


# ---------------------------------------------------------------------------------------------------- plots
def _curves(rows: Sequence[dict[str, Any]], task: str, preset: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    by_step: dict[int, list[float]] = defaultdict(list)
    for row in rows:
        if row["task"] == task and row["preset"] == preset:
            by_step[row["step"]].append(row["mean_return"])
    steps = np.array(sorted(by_step))
    values = [np.asarray(by_step[s]) for s in steps]
    return steps, np.array([v.mean() for v in values]), np.array([v.std() for v in values])


def _plot_curves(ax: Any, rows: Sequence[dict[str, Any]], task: str, presets: Sequence[str]) -> None:
    for preset in presets:
        steps, mean, std = _curves(rows, task, preset)
        if len(steps) == 0:
            continue
        (line,) = ax.plot(steps, mean, marker="o", label=preset)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.axhline(dataset_returns(rows)[task][0], color="grey", linestyle="--", linewidth=1, label="dataset mean")
    ax.set_title(task)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("return")


def write_plots(rows: Sequence[dict[str, Any]], out: pathlib.Path, agg: dict[str, Any]) -> list[str]:
    """
    Write the PNG plots into ``out``: learning curves, and where the table has their columns the CWP ablation, the
    K-step ablation, the binary filter's kept fraction against return, and the aggregates.

    :param rows: the CSV rows
    :param out: the folder
    :param agg: the output of ``aggregate``
    :return: the file names written
    """
    tasks = _ordered({row["task"] for row in rows}, TASK_ORDER)
    plots = (_learning_curves_plot, _cwp_plot, _kstep_plot, _weight_fraction_plot)
    written = [plot(rows, tasks, out) for plot in plots]
    written.append(_aggregate_plot(agg, out))
    return [name for name in written if name is not None]


def _learning_curves_plot(rows: Sequence[dict[str, Any]], tasks: list[str], out: pathlib.Path) -> str | None:
    presets = _ordered({row["preset"] for row in rows}, PRESET_ORDER)
    name = "learning_curves.png"
    with figure(out / name, len(tasks), (5.5 * len(tasks), 4.2), "Learning curves (mean over seeds, band ± std)") as axes:
        for ax, task in zip(axes, tasks):
            _plot_curves(ax, rows, task, presets)
        axes[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return name


def _cwp_plot(rows: Sequence[dict[str, Any]], tasks: list[str], out: pathlib.Path) -> str | None:
    """Figure 7's ablation: each CWP preset's best-snapshot score acting with and without CWP (the same models)."""
    stats = summary(rows)
    pairs = [(cwp, nocwp) for cwp, nocwp in CWP_PAIRS if any((t, cwp) in stats and (t, nocwp) in stats for t in tasks)]
    if not pairs:
        return None
    name, title = "cwp_ablation.png", "CWP ablation (like figure 7): the same models acting with and without CWP"
    with figure(out / name, len(tasks), (5 * len(tasks), 4), title) as axes:
        for ax, task in zip(axes, tasks):
            x = np.arange(len(pairs))
            for offset, index, label in ((-0.2, 1, "without CWP"), (0.2, 0, "with CWP")):
                values = [stats.get((task, pair[index]), (np.nan, np.nan, 0)) for pair in pairs]
                ax.bar(x + offset, [v[0] for v in values], 0.4, yerr=[v[1] for v in values], capsize=3, label=label)
            ax.set_xticks(x, [cwp for cwp, _ in pairs], rotation=20, fontsize=8)
            ax.set_title(task)
            ax.set_ylabel("best-snapshot return")
        axes[0].legend(fontsize=8)
    return name


def _kstep_plot(rows: Sequence[dict[str, Any]], tasks: list[str], out: pathlib.Path) -> str | None:
    """Figure 5's ablation: 1-step against 5-step advantage estimates."""
    if not any(row["preset"] == "crr_binary_max_kstep5" for row in rows):
        return None
    name, title = "kstep_ablation.png", "K-step ablation (like figure 5): 1-step vs 5-step advantage, binary max, CWP"
    with figure(out / name, len(tasks), (5 * len(tasks), 4), title) as axes:
        for ax, task in zip(axes, tasks):
            _plot_curves(ax, rows, task, ["crr_binary_max", "crr_binary_max_kstep5"])
        axes[0].legend(fontsize=8)
    return name


def _weight_fraction_plot(rows: Sequence[dict[str, Any]], tasks: list[str], out: pathlib.Path) -> str | None:
    """Figure 6: the binary filter's kept fraction against the return, one point per snapshot."""
    binary = [row for row in rows if not math.isnan(row["weight_nonzero"])]
    if not binary:
        return None
    name, title = "weight_fraction.png", "Binary filter's kept fraction vs return, one point per snapshot (like figure 6)"
    with figure(out / name, len(tasks), (5 * len(tasks), 4), title) as axes:
        for ax, task in zip(axes, tasks):
            for preset in _ordered({row["preset"] for row in binary}, PRESET_ORDER):
                points = [
                    (row["weight_nonzero"], row["mean_return"])
                    for row in binary
                    if row["task"] == task and row["preset"] == preset
                ]
                if points:
                    ax.scatter(*zip(*points), label=preset, s=18, alpha=0.8)
            ax.set_title(task)
            ax.set_xlabel("fraction of dataset actions kept by the binary filter")
            ax.set_ylabel("snapshot return")
        axes[-1].legend(fontsize=7)
    return name


def _aggregate_plot(agg: dict[str, Any], out: pathlib.Path) -> str | None:
    """IQM and optimality gap of each column with their intervals."""
    if not agg:
        return None
    names = _ordered(list(agg), PRESET_ORDER)
    name = "aggregate.png"
    title = "Aggregate over tasks and seeds, 95% bootstrap CIs (score 0: dataset mean, 1: its best episode)"
    with figure(out / name, 2, (10, 0.45 * len(names) + 1.5), title) as axes:
        for k, (ax, heading) in enumerate(zip(axes, ("IQM (higher is better)", "Optimality gap (lower is better)"))):
            for i, column in enumerate(names):
                point, interval = agg[column]
                ax.plot([interval[0][k], interval[1][k]], [i, i], linewidth=6, alpha=0.5, color=f"C{i % 10}")
                ax.plot([point[k]], [i], "k|", markersize=12)
            ax.set_yticks(range(len(names)), names if k == 0 else [""] * len(names))
            ax.set_title(heading)
            ax.set_xlabel("normalised score")
    return name


# ---------------------------------------------------------------------------------------------------- all of it
def budgets(rows: Sequence[dict[str, Any]]) -> str:
    """:return: a line per task and distinct budget (gradient steps, snapshot interval, episodes, batch)"""
    seen: dict[tuple[int, int, int, int], set[str]] = defaultdict(set)
    for row in rows:
        seen[(row["total_steps"], row["snapshot_interval"], row["n_episodes"], row["batch_size"])].add(row["task"])
    return "\n".join(
        f"- {', '.join(_ordered(seen[key], TASK_ORDER))}: {key[0]} gradient steps per run, a snapshot every {key[1]} "
        f"steps ({key[0] // key[1]} snapshot{'s' * (key[0] // key[1] != 1)}), {key[2]} evaluation episodes per snapshot, "
        f"batch {key[3]}"
        for key in sorted(seen)
    )


def write_report(out: pathlib.Path, csv_name: str = "results.csv") -> str:
    """
    Write ``table.md`` (table, budgets, aggregate statistics, findings) and the plots next to the CSV.

    :param out: the results folder, holding ``results.csv``
    :param csv_name: the CSV's name in ``out``
    :return: the text of ``table.md``
    """
    out = pathlib.Path(out)
    rows = load(out / csv_name)
    if not rows:
        raise ValueError(f"{out / csv_name} holds no rows")
    agg, backend = aggregate(rows)
    plots = write_plots(rows, out, agg)
    lines = [
        "# CRR on our data: the paper's table 5 layout",
        "",
        "Best-snapshot return (appendix A.2: a seed's score is its best snapshot's mean return), mean ± std over seeds "
        "(population std). Best of each row in **bold**. A preset and its `_nocwp` twin are **one trained model**, "
        "evaluated at every snapshot both with CWP (the preset) and without (`_nocwp`).",
        "",
        markdown_table(rows),
        "Budgets:",
        "",
        budgets(rows),
        "",
        *_aggregate_section(agg, backend),
        "",
        "## The paper's findings on these numbers",
        "",
        findings(rows),
        *_times_section(rows),
        "",
        "Plots: " + ", ".join(f"[{name}]({name})" for name in plots),
        "",
    ]
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


def _aggregate_section(agg: dict[str, Any], backend: str) -> list[str]:
    lines = [
        "## Aggregate over tasks",
        "",
        f"Scores normalised per task by its dataset: 0 = the dataset's mean episode return, 1 = its best episode. "
        f"IQM and optimality gap (γ = 1) with 95% stratified-bootstrap intervals; backend: {backend}.",
        "",
        "| preset | IQM | 95% CI | optimality gap | 95% CI |",
        "|---|---|---|---|---|",
    ]
    for name in _ordered(list(agg), PRESET_ORDER):
        point, interval = agg[name]
        lines.append(
            f"| {name} | {point[0]:.3f} | [{interval[0][0]:.3f}, {interval[1][0]:.3f}] | {point[1]:.3f} | "
            f"[{interval[0][1]:.3f}, {interval[1][1]:.3f}] |"
        )
    return lines


def _times_section(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Training and wall time of each run, from its last snapshot's row."""
    times: dict[tuple[str, str], dict[int, tuple[float, float, int]]] = defaultdict(dict)
    for row in rows:
        if row["step"] == row["total_steps"]:  # one entry per run, whatever the number of presets it evaluates
            times[(row["run"], row["task"])][row["seed"]] = (row["train_time_s"], row["wall_time_s"], row["total_steps"])
    lines = [
        "## Time per run",
        "",
        "Wall time on a 2-core machine shared with other jobs (1 torch thread per run); training time excludes the "
        "evaluations.",
        "",
        "| run | task | runs | training s (mean) | wall s incl. evaluation (mean) | gradient steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for task in _ordered({task for _, task in times}, TASK_ORDER):
        for run in _ordered([run for run, t in times if t == task], PRESET_ORDER):
            train, wall, steps = (np.array(v, dtype=float) for v in zip(*times[(run, task)].values()))
            lines.append(
                f"| {run} | {task} | {len(train)} | {train.mean():.0f} | {wall.mean():.0f} | {(steps / train).mean():.0f} |"
            )
    return lines


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(
        description="Rewrite a paper-tables folder's table.md and plots from its results.csv (the hand-written "
        "reading is kept)."
    )
    parser.add_argument("out", nargs="?", type=pathlib.Path, default=pathlib.Path("benchmarks/results/paper_tables"))
    folder = parser.parse_args().out
    if not (folder / "results.csv").is_file():
        parser.error(f"{folder}: no results.csv there (the rows of a paper_tables run)")
    print(write_report(folder))
