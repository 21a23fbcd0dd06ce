"""
Return against gradient steps, sb3_crr against d3rlpy at equal budgets: the same datasets, batch (256), learning
rate (3e-4, d3rlpy's default), networks (256x256) and discount; one run per (agent, task, seed), scored at every
snapshot (5k, 10k, 20k, ... gradient steps) within that run.

- sb3_crr: CRR binary max, CRR exp and BC (``filter="bc"``), each with CRR's defaults otherwise, evaluated in every
  acting mode of ``sb3_crr.acting.ACTING_MODES`` on the same model (the default mode is marked in the table);
- d3rlpy 2.8: its CRR configured as binary max (hard targets every 100 steps) acting by its ``predict`` (CWP over 4
  samples of its Gaussian, noise on) and by its noise-off mean tanh(μ); the same CRR with its observations
  standardised (``d3rlpy_crr_standardized``: its ``StandardObservationScaler``, as our default); its BC acting by
  ``predict``.

Runs go through the paper-tables machinery (``benchmarks/paper_tables.py``: one CSV row per agent, task, seed,
snapshot and acting mode; resumable; Ray or sequential)::

    python -m benchmarks.learning_curves run --tasks cartpole-swingup walker-walk --seeds 0 1 2 --steps 20000
    python -m benchmarks.learning_curves report
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks import d3rlpy_baselines, paper_tables, report, stats
from sb3_crr.acting import ACTING_MODES, DEFAULT_ACTING_MODE, DEFAULT_BC_ACTING_MODE, needs_critic
from sb3_crr.presets import preset

HERE = pathlib.Path(__file__).resolve().parent

DEFAULT_OUT = HERE / "results" / "learning_curves"
LEARNING_RATE = 3e-4
DEFAULT_MODE: str = DEFAULT_ACTING_MODE  # "CRR with its defaults, acting included" (Box actions)

# agent -> (library, keywords of its run, acting modes evaluated on each snapshot)
AGENTS: dict[str, tuple[str, dict[str, Any], tuple[str, ...]]] = {
    "crr_binary_max": ("sb3_crr", dict(filter="binary", advantage="max"), tuple(ACTING_MODES)),
    "crr_exp": ("sb3_crr", dict(filter="exp", advantage="mean"), tuple(ACTING_MODES)),
    # BC trains no critic unless its own acting mode needs one: it is scored in the modes that act without a critic
    "bc": ("sb3_crr", dict(filter="bc"), tuple(mode for mode in ACTING_MODES if not needs_critic(mode))),
    # d3rlpy's CRR as binary max (d3rlpy_baselines.D3RLPY_CRRS: raw and standardised observations)
    **{
        name: (
            "d3rlpy",
            dict(crr_kwargs=dict(weight_type="binary", advantage_type="max")),
            (d3rlpy_baselines.PREDICT, "deterministic"),
        )
        for name in d3rlpy_baselines.D3RLPY_CRRS
    },
    "d3rlpy_bc": ("d3rlpy", {}, (d3rlpy_baselines.PREDICT,)),
}


def step_label(step: int) -> str:
    """
    :param step: gradient steps
    :return: the budget's label: ``5k`` for 5000 steps, ``0.2k`` for 200 (a snapshot of a short run)
    """
    return f"{step / 1000:g}k"


def agent_kwargs(name: str) -> dict[str, Any]:
    """:return: the run keywords of agent ``name`` at the benchmark's learning rate (CRR's: its preset's filter)."""
    library, kwargs, _ = AGENTS[name]
    if library == "sb3_crr":
        kwargs = {key: value for key, value in preset(name).items() if key != "acting_mode"}
        # one-step TD and a plain MLP critic, as the committed curves were made (CRR's defaults are 2-step TD targets
        # and a LayerNorm torso on the critic now)
        kwargs["n_step"] = 1
        kwargs["policy_kwargs"] = {"critic_layer_norm": False, **kwargs.get("policy_kwargs", {})}
    return {**kwargs, "learning_rate": LEARNING_RATE}


def agent_modes(name: str, modes: Sequence[str] | None = None) -> tuple[str, ...]:
    """
    :param name: an agent of ``AGENTS``
    :param modes: the acting modes wanted (None: all of the agent's)
    :return: the acting modes agent ``name`` is scored in: its own, or those of them in ``modes``
    """
    own = AGENTS[name][2]
    if modes is None:
        return own
    known = {mode for _, _, scored_in in AGENTS.values() for mode in scored_in}
    unknown = sorted(set(modes) - known)
    if unknown:
        raise ValueError(f"unknown acting modes {unknown}; the agents act in {sorted(known)}")
    chosen = tuple(mode for mode in own if mode in modes)
    if not chosen:
        raise ValueError(f"agent {name!r} acts in none of {list(modes)}; its modes are {list(own)}")
    return chosen


def make_runs(
    agents: Sequence[str],
    tasks: Sequence[tuple[str, str, str]],
    seeds: Sequence[int],
    protocol: paper_tables.Protocol,
    modes: Sequence[str] | None = None,
) -> list[paper_tables.RunSpec]:
    """
    One run per (agent, task, seed), tasks then seeds first, so that every agent of a task fills in together.

    :param agents: names in ``AGENTS``
    :param tasks: ``(name, env id, dataset)`` triples (``paper_tables.parse_task``)
    :param seeds: seeds
    :param protocol: budgets
    :param modes: score each agent only in those of its acting modes (None: all; evaluation is most of a run's time
        when the episodes are many)
    """
    unknown = set(agents) - set(AGENTS)
    if unknown:
        raise KeyError(f"unknown agents {sorted(unknown)}; agents: {list(AGENTS)}")
    scored = {name: agent_modes(name, modes) for name in agents}
    runs = []
    for task, env_id, dataset in tasks:
        for seed in seeds:
            for name in agents:
                outputs = tuple((name, mode) for mode in scored[name])
                kwargs = tuple(sorted(agent_kwargs(name).items()))
                runs.append(paper_tables.RunSpec(name, task, env_id, dataset, seed, outputs, kwargs, protocol))
    return runs


# ---------------------------------------------------------------------------------------------------- the report
Curves = dict[tuple[str, str, str], dict[int, dict[int, float]]]  # (task, agent, mode) -> step -> seed -> return


def curves(rows: Sequence[dict[str, Any]]) -> Curves:
    """:return: ``{(task, agent, mode): {step: {seed: mean return}}}``"""
    table: Curves = defaultdict(lambda: defaultdict(dict))
    for row in rows:
        cell = table[(row["task"], row["preset"], row["mode"])][row["step"]]
        if row["seed"] in cell and cell[row["seed"]] != row["mean_return"]:
            raise ValueError(
                f"two different returns for {row['preset']} `{row['mode']}` on {row['task']}, seed {row['seed']}, "
                f"step {row['step']}: {cell[row['seed']]} and {row['mean_return']}; keep one run per seed in results.csv"
            )
        cell[row["seed"]] = row["mean_return"]
    return table


def _mean_se(values: dict[int, float]) -> tuple[float, float]:
    """:return: mean and standard error over the seeds (NaN for one seed)"""
    return stats.mean_se(values.values())


def _is_default(agent: str, mode: str) -> bool:
    if agent not in AGENTS or AGENTS[agent][0] != "sb3_crr":
        return False
    return mode == (DEFAULT_BC_ACTING_MODE if AGENTS[agent][1].get("filter") == "bc" else DEFAULT_MODE)


def _cell(values: dict[int, float] | None) -> str:
    if not values:
        return "—"
    return stats.format_mean_se(values.values(), digits=0)


def task_table(table: Curves, task: str, steps: Sequence[int]) -> list[str]:
    """Markdown lines: return (mean ± SE over seeds) of every agent and acting mode at every budget of ``task``."""
    lines = [
        f"### {task}",
        "",
        "| agent | acting | seeds | " + " | ".join(step_label(step) for step in steps) + " |",
        "|---|---|---|" + "---|" * len(steps),
    ]
    for agent in report._ordered({a for t, a, _ in table if t == task}, list(AGENTS)):
        for mode in [m for m in (*ACTING_MODES, d3rlpy_baselines.PREDICT) if (task, agent, m) in table]:
            by_step = table[(task, agent, mode)]
            counts = [len(by_step[s]) for s in steps if s in by_step]
            n_seeds = str(counts[0]) if len(set(counts)) == 1 else " / ".join(map(str, counts))  # per budget if unequal
            mark = " (default)" if _is_default(agent, mode) else ""
            lines.append(
                f"| {agent} | `{mode}`{mark} | {n_seeds} | " + " | ".join(_cell(by_step.get(s)) for s in steps) + " |"
            )
    return lines


def ratio_table(
    table: Curves,
    tasks: Sequence[str],
    steps: Sequence[int],
    ours: tuple[str, str],
    theirs: tuple[str, str] = ("d3rlpy_crr", d3rlpy_baselines.PREDICT),
) -> list[str]:
    """Markdown lines: our agent's mean return over ``theirs`` (d3rlpy CRR's ``predict``) per task and budget, and
    their mean."""
    lines = [
        "| task | " + " | ".join(step_label(step) for step in steps) + " |",
        "|---|" + "---|" * len(steps),
    ]
    ratios: dict[int, list[float]] = defaultdict(list)
    for task in tasks:
        cells = []
        for step in steps:
            a, b = table.get((task, *ours), {}).get(step), table.get((task, *theirs), {}).get(step)
            if not a or not b:
                cells.append("—")
                continue
            mean_a, mean_b = _mean_se(a)[0], _mean_se(b)[0]
            if not mean_b > 0:  # a ratio over a return of 0 or below reads nothing (or backwards)
                cells.append(f"{mean_a:.0f} / {mean_b:.0f}")
                continue
            ratio = mean_a / mean_b
            ratios[step].append(ratio)
            cells.append(f"{mean_a:.0f} / {mean_b:.0f} = **{ratio:.2f}x**")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [
        f"{np.mean(ratios[s]):.2f}x over {len(ratios[s])} task{'s' * (len(ratios[s]) > 1)}" if ratios[s] else "—"
        for s in steps
    ]
    lines.append("| mean ratio | " + " | ".join(means) + " |")
    return lines


Pair = tuple[tuple[str, str], tuple[str, str]]  # ((agent, mode), (agent, mode))


def difference_table(table: Curves, tasks: Sequence[str], step: int, pairs: Sequence[Pair]) -> list[str]:
    """
    Markdown lines: the difference a − b of each pair at ``step``, paired by seed when both are one agent's (one
    model per seed, two acting modes), else as independent samples (two trainings per seed).
    """
    lines = ["| task | " + " | ".join(f"{a[0]} `{a[1]}` − {b[0]} `{b[1]}`" for a, b in pairs) + " |"]
    lines.append("|---|" + "---|" * len(pairs))
    for task in tasks:
        cells = []
        for a, b in pairs:
            va, vb = table.get((task, *a), {}).get(step, {}), table.get((task, *b), {}).get(step, {})
            seeds = sorted(set(va) & set(vb))
            if not seeds:
                cells.append("—")
                continue
            paired = a[0] == b[0]  # one model per seed, two acting modes
            diff, se, verdict = stats.compare([va[s] for s in seeds], [vb[s] for s in seeds], paired=paired)
            cells.append(f"{diff:+.0f} ± {se:.0f} ({verdict})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def acting_table(table: Curves, tasks: Sequence[str], step: int, agent: str, reference: str) -> list[str]:
    """
    Markdown lines: ``agent``'s return at ``step`` in every acting mode, and each mode minus ``reference`` on the
    same models (paired by seed), per task.
    """
    lines = ["| acting mode | " + " | ".join(f"{task} | − `{reference}`" for task in tasks) + " |"]
    lines.append("|---|" + "---|---|" * len(tasks))
    for mode in ACTING_MODES:
        cells = []
        for task in tasks:
            values = table.get((task, agent, mode), {}).get(step, {})
            base = table.get((task, agent, reference), {}).get(step, {})
            seeds = sorted(set(values) & set(base))
            cells.append(_cell(values))
            if mode == reference or not seeds:
                cells.append("—")
                continue
            diff, se, verdict = stats.compare([values[s] for s in seeds], [base[s] for s in seeds], paired=True)
            cells.append(f"{diff:+.0f} ± {se:.0f} ({verdict})")
        mark = " (default)" if _is_default(agent, mode) else ""
        lines.append(f"| `{mode}`{mark} | " + " | ".join(cells) + " |")
    return lines


def write_plot(table: Curves, tasks: Sequence[str], out: pathlib.Path, dataset_means: dict[str, float]) -> str:
    """Return against gradient steps per task, both libraries; :return: the file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [
        ("crr_binary_max", DEFAULT_MODE),
        ("crr_binary_max", "deterministic"),
        ("crr_exp", DEFAULT_MODE),
        ("bc", DEFAULT_BC_ACTING_MODE),
        ("d3rlpy_crr", d3rlpy_baselines.PREDICT),
        ("d3rlpy_crr", "deterministic"),
        ("d3rlpy_crr_standardized", d3rlpy_baselines.PREDICT),
        ("d3rlpy_bc", d3rlpy_baselines.PREDICT),
    ]
    columns = min(3, len(tasks))
    rows = -(-len(tasks) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(5 * columns, 3.8 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        for agent, mode in dict.fromkeys(lines):
            by_step = table.get((task, agent, mode))
            if not by_step:
                continue
            steps = sorted(by_step)
            stats = np.array([_mean_se(by_step[s]) for s in steps])
            style = "--" if agent.startswith("d3rlpy") else "-"
            label = f"{AGENTS[agent][0]} {agent} {mode}" + (" (default)" if _is_default(agent, mode) else "")
            (line,) = ax.plot(steps, stats[:, 0], style, marker="o", label=label)
            ax.fill_between(steps, stats[:, 0] - stats[:, 1], stats[:, 0] + stats[:, 1], color=line.get_color(), alpha=0.15)
        if task in dataset_means:
            ax.axhline(dataset_means[task], color="grey", linestyle=":", linewidth=1, label="dataset mean")
        ax.set_title(task)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("return (mean ± SE over seeds)")
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    name = "learning_curves.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def write_report(out: pathlib.Path) -> str:
    """Write ``table.md`` and the plot from ``results.csv`` in ``out``; :return: the table's text."""
    rows = report.load(out / "results.csv")
    table = curves(rows)
    tasks = report._ordered({row["task"] for row in rows}, list(dict.fromkeys([*report.TASK_ORDER, *paper_tables.TASKS])))
    steps = sorted({row["step"] for row in rows})
    ours = ("crr_binary_max", DEFAULT_MODE)
    plot = write_plot(table, tasks, out, {task: mean for task, (mean, _) in report.dataset_returns(rows).items()})
    lines = [
        "# Learning curves: sb3_crr against d3rlpy at equal budgets",
        "",
        f"Batch 256, learning rate {LEARNING_RATE}, 256x256 networks, discount 0.99, for both libraries; return = the "
        "mean over the snapshot's evaluation episodes, then mean ± SE over seeds (the same snapshot of each seed, not "
        f"the best one). sb3_crr's default acting mode is `{DEFAULT_MODE}`. Generated by "
        f"`python -m benchmarks.learning_curves report` from `results.csv` ({len(rows)} rows).",
        "",
        "Budgets:",
        "",
        report.budgets(rows),
        "",
        f"## sb3_crr CRR binary max with its defaults (`{DEFAULT_MODE}`) over d3rlpy CRR binary max (`predict`)",
        "",
        *ratio_table(table, tasks, steps, ours),
        "",
    ]
    standardized = ("d3rlpy_crr_standardized", d3rlpy_baselines.PREDICT)
    if any(key[1:] == standardized for key in table):
        lines += [
            "## The same over d3rlpy's CRR with its observations standardised (`StandardObservationScaler`, as our "
            "default), `predict`",
            "",
            *ratio_table(table, tasks, steps, ours, standardized),
            "",
        ]
    pairs: list[Pair] = [
        (ours, ("d3rlpy_crr", d3rlpy_baselines.PREDICT)),
        (ours, ("bc", DEFAULT_BC_ACTING_MODE)),
        (ours, ("d3rlpy_bc", d3rlpy_baselines.PREDICT)),
        (("crr_binary_max", "cwp"), ("crr_binary_max", "deterministic")),
        (("crr_binary_max", "cwp_stochastic"), ("crr_binary_max", "stochastic")),
        (("crr_binary_max", "stochastic"), ("crr_binary_max", "deterministic")),
    ]
    for step in steps:
        lines += [
            f"## Differences at {step_label(step)} steps (± SE, paired by seed between one agent's acting modes, "
            "unpaired between agents; 'better'/'worse' beyond 2 SE)",
            "",
            *difference_table(table, tasks, step, pairs),
            "",
        ]
    for step in steps:
        lines += [
            f"## CRR binary max in every acting mode at {step_label(step)} steps, paired by seed against `cwp` (the "
            "paper's rule)",
            "",
            *acting_table(table, tasks, step, "crr_binary_max", "cwp"),
            "",
        ]
    lines += [
        "## Every agent and acting mode",
        "",
    ]
    for task in tasks:
        lines += task_table(table, task, steps) + [""]
    lines += [f"Plot: [{plot}]({plot})", ""]
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


# ---------------------------------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the agents not yet in the CSV, then write the report")
    run.add_argument("--tasks", nargs="+", default=list(paper_tables.TASKS))
    run.add_argument("--agents", nargs="+", default=list(AGENTS))
    run.add_argument("--scored-at", nargs="+", type=int, default=[5_000, 10_000, 20_000, 50_000], help="steps evaluated")
    run.add_argument("--modes", nargs="+", default=None, help="score each agent only in those of its acting modes")
    paper_tables.add_grid_options(run, steps=20_000, out=DEFAULT_OUT)
    rep = sub.add_parser("report", help="write table.md and the plot from results.csv")
    rep.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    failed = False
    if args.command == "run":
        protocol = paper_tables.Protocol(
            args.steps, args.snapshot_interval, args.n_episodes, 256, args.n_eval_envs, tuple(args.scored_at), args.save_models
        )

        def grid() -> list[paper_tables.RunSpec]:  # an unknown task or agent is one line (named_grid)
            tasks = [paper_tables.parse_task(task) for task in args.tasks]
            return make_runs(args.agents, tasks, args.seeds, protocol, args.modes)

        runs = paper_tables.named_grid(grid)
        outcomes = paper_tables.run_grid(runs, args.out / "results.csv", args.backend, num_cpus=args.num_cpus)
        failed = any(outcome["error"] for outcome in outcomes)
    status = paper_tables.report_rows(args.out, lambda: print(write_report(args.out)))
    return max(status, int(failed))


if __name__ == "__main__":
    sys.exit(main())
