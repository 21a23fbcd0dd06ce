"""
Controlled ablations of CRR's design choices: from one base configuration (binary max, batch 256, learning rate
3e-4, 256x256 networks, 5 mixture components, 21 atoms on [0, 100], hard targets every 100 steps, 4 advantage
samples), one factor is changed at a time; every trained model is scored in every acting mode of
``sb3_crr.acting.ACTING_MODES`` (or those of ``--modes``; acting changes no training, so the modes are paired by
seed), at each snapshot. Factors compose: ``normalize_observations+soft_targets`` is soft targets on top of
normalised observations, and its effect is measured against ``normalize_observations`` (CRR's default
configuration differs from the base by its observation normalisation).

Runs go through the paper-tables machinery (``benchmarks/paper_tables.py``: one CSV row per factor, task, seed,
snapshot and acting mode; resumable; Ray or sequential)::

    python -m benchmarks.ablations run --tasks cartpole-swingup walker-walk --factors base one_gaussian \\
        normalize_observations --seeds 0 1 2 --steps 10000 --snapshot-interval 5000 --n-episodes 10
    python -m benchmarks.ablations report

The report (``table.md``) gives, per task and budget, each factor's return in each acting mode and its effect
against the base model of the same seed (mean of the per-seed differences ± their standard error), and the effect
of each acting mode against the noise-free most likely component on the same models.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from benchmarks import paper_tables, report, stats
from sb3_crr.acting import ACTING_MODES, check_acting_mode

HERE = pathlib.Path(__file__).resolve().parent

DEFAULT_OUT = HERE / "results" / "ablations"

# The base of every ablation: the main command's budget settings with binary max (``sb3_crr.cli.TRAIN_DEFAULTS``).
# Every setting an ablation changes is spelled out, so that a change of CRR's defaults does not move the base.
BASE: dict[str, Any] = dict(
    filter="binary",
    advantage="max",
    learning_rate=3e-4,
    n_action_samples=4,
    n_step=1,
    target_update_interval=100,
    tau=1.0,
    normalize_observations=False,
    policy_kwargs=dict(
        net_arch=[256, 256],
        n_components=5,
        init_std=0.5,
        min_std=1e-4,
        tanh_means=False,
        n_atoms=21,
        v_min=0.0,
        v_max=100.0,
        critic_layer_norm=False,
    ),
)

# factor -> what it changes in BASE (``policy_kwargs`` entries are merged into the base's)
FACTORS: dict[str, dict[str, Any]] = {
    "base": {},
    "one_gaussian": dict(policy_kwargs=dict(n_components=1)),
    "normalize_observations": dict(normalize_observations=True),
    "scalar_critic": dict(policy_kwargs=dict(n_atoms=1)),
    "one_gaussian_scalar_critic": dict(policy_kwargs=dict(n_components=1, n_atoms=1)),
    "soft_targets": dict(tau=0.005, target_update_interval=1),
    # hard target copies twice as often: 200 rounds of policy evaluation in 10,000 steps instead of 100
    "target_interval_50": dict(target_update_interval=50),
    "learning_rate_1e-4": dict(learning_rate=1e-4),
    "advantage_samples_16": dict(n_action_samples=16),
    # the TD target's mean over 4 samples of π_target at s' (their distributions mixed) instead of one sample
    "target_samples_4": dict(n_target_samples=4),
    # the binary filter against the mean of the samples' values instead of their max: it keeps about half of each
    # minibatch for the actor (the max keeps 5-10%), the paper's "binary" rows
    "advantage_mean": dict(advantage="mean"),
    "init_std_1": dict(policy_kwargs=dict(init_std=1.0)),
    "min_std_0.05": dict(policy_kwargs=dict(min_std=0.05)),
    "tanh_means": dict(policy_kwargs=dict(tanh_means=True)),
    "scalar_critic_tanh_means": dict(policy_kwargs=dict(n_atoms=1, tanh_means=True)),
    "scalar_critic_normalize_observations": dict(normalize_observations=True, policy_kwargs=dict(n_atoms=1)),
    # the base's [0, 100] narrowed to what small rewards imply (cheetah-run's data: r_max 0.37, r_max / (1 - γ) = 37;
    # its largest discounted return-to-go is 26.6), 21 atoms either way: 2.5 times the resolution
    "support_0_40": dict(policy_kwargs=dict(v_max=40.0)),
    # [0, 100] narrowed to r_max / (1 - γ) of the benchmark's cheetah-run data (r_max 0.3704) and of the fish-swim
    # data `collect` made on the AMD EPYC of ablations/reward_sized_support/ (r_max 0.4797)
    "support_0_37": dict(policy_kwargs=dict(v_max=37.03723549842831)),
    "support_0_48": dict(policy_kwargs=dict(v_max=47.97025918960567)),
    # Acme's LayerNormMLP torso on the critic (LayerNorm and tanh after its first layer)
    "critic_layer_norm": dict(policy_kwargs=dict(critic_layer_norm=True)),
    # two critics, the TD target from their minimum
    "two_critics": dict(policy_kwargs=dict(n_critics=2)),
    # 51 atoms on the same support (C51's and Acme's D4PG's count) instead of the paper's 21: 2.5 times the resolution
    "atoms_51": dict(policy_kwargs=dict(n_atoms=51)),
    # the critic's TD target over 3 logged steps (the n-step return of D4PG) instead of 1: each target copy carries
    # the value 3 steps further back, at the price of the logged actions' returns inside those steps
    "n_step_3": dict(n_step=3),
    # the same over 2 logged steps: half of n_step_3's reach per copy, fewer logged actions inside the target
    "n_step_2": dict(n_step=2),
}


def factor_parts(name: str) -> list[str]:
    """
    :param name: a factor of ``FACTORS``, or several joined by ``+`` (``"normalize_observations+soft_targets"``:
        the changes of each, in order)
    :return: the factors ``name`` is made of; raises ``KeyError`` naming an unknown one
    """
    parts = name.split("+")
    unknown = [part for part in parts if part not in FACTORS]
    if unknown:
        raise KeyError(f"unknown factor {unknown[0]!r} in {name!r}; factors: {list(FACTORS)} (several joined by '+')")
    return parts


def reference_factor(name: str) -> str:
    """:return: what factor ``name``'s effect is measured against: ``a+b`` against ``a``, a single factor against base"""
    parts = factor_parts(name)
    return "+".join(parts[:-1]) if len(parts) > 1 else "base"


def factor_changes(name: str) -> dict[str, Any]:
    """:return: what factor ``name`` (one, or several joined by ``+``) changes in ``BASE``"""
    changes: dict[str, Any] = {}
    for part in factor_parts(name):
        change = FACTORS[part]
        policy_kwargs = {**changes.get("policy_kwargs", {}), **change.get("policy_kwargs", {})}
        changes.update({key: value for key, value in change.items() if key != "policy_kwargs"})
        if policy_kwargs:
            changes["policy_kwargs"] = policy_kwargs
    return changes


def factor_kwargs(name: str) -> dict[str, Any]:
    """:return: the CRR keywords of factor ``name`` (one, or several joined by ``+``): ``BASE`` with its changes."""
    change = factor_changes(name)
    kwargs = {**BASE, **{key: value for key, value in change.items() if key != "policy_kwargs"}}
    kwargs["policy_kwargs"] = {**BASE["policy_kwargs"], **change.get("policy_kwargs", {})}
    return kwargs


def make_runs(
    factors: Sequence[str],
    tasks: Sequence[tuple[str, str, str]],
    seeds: Sequence[int],
    protocol: paper_tables.Protocol,
    modes: Sequence[str] | None = None,
) -> list[paper_tables.RunSpec]:
    """
    One run per (factor, task, seed), tasks first; each is evaluated in every acting mode (or in ``modes``).

    :param factors: names in ``FACTORS``, or several of them joined by ``+``
    :param tasks: ``(name, env id, dataset)`` triples (``paper_tables.parse_task``)
    :param seeds: seeds
    :param protocol: budgets
    :param modes: the acting modes each model is scored in (None: all of ``ACTING_MODES``)
    """
    for mode in modes or ():
        check_acting_mode(mode)
    scored = [mode for mode in ACTING_MODES if modes is None or mode in modes]
    outputs = {name: tuple((name, mode) for mode in scored) for name in factors}
    kwargs = {name: tuple(sorted(factor_kwargs(name).items())) for name in factors}
    return [
        paper_tables.RunSpec(name, task, env_id, dataset, seed, outputs[name], kwargs[name], protocol)
        for task, env_id, dataset in tasks
        for seed in seeds
        for name in factors
    ]


# ---------------------------------------------------------------------------------------------------- the report
def _by_seed(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, int, str, str], dict[int, float]]:
    """:return: ``{(task, step, factor, mode): {seed: mean return}}``"""
    table: dict[tuple[str, int, str, str], dict[int, float]] = defaultdict(dict)
    for row in rows:
        table[(row["task"], row["step"], row["preset"], row["mode"])][row["seed"]] = row["mean_return"]
    return table


def _paired(a: dict[int, float], b: dict[int, float]) -> str:
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return "—"
    diff, se, _ = stats.compare([a[s] for s in seeds], [b[s] for s in seeds], paired=True)
    return f"{diff:+.0f} ± {se:.0f}" if len(seeds) > 1 else f"{diff:+.0f}"


def _mean_se(values: dict[int, float]) -> str:
    return stats.format_mean_se(values.values(), digits=0)


def factor_table(rows: Sequence[dict[str, Any]], task: str, step: int) -> list[str]:
    """
    Markdown lines: per factor and acting mode, the return (mean ± SE over seeds) and the effect against the factor's
    reference (``reference_factor``: ``base``, or ``a`` for ``a+b``), paired by seed.
    """
    table = _by_seed(rows)
    factors = report._ordered({row["preset"] for row in rows if row["task"] == task}, list(FACTORS))
    lines = [
        f"### {task}, {step} gradient steps: return (mean ± SE over seeds) and effect against `base` (`a+b`: against "
        "`a`), paired by seed",
        "",
        "| factor | seeds | " + " | ".join(f"`{mode}`" for mode in ACTING_MODES) + " |",
        "|---|---|" + "---|" * len(ACTING_MODES),
    ]
    for factor in factors:
        cells = []
        for mode in ACTING_MODES:
            values = table.get((task, step, factor, mode))
            if not values:
                cells.append("—")
                continue
            reference = table.get((task, step, reference_factor(factor), mode), {}) if factor != "base" else None
            cells.append(_mean_se(values) + ("" if reference is None else f" ({_paired(values, reference)})"))
        n_seeds = max(len(table.get((task, step, factor, mode), {})) for mode in ACTING_MODES)
        lines.append(f"| {factor} | {n_seeds} | " + " | ".join(cells) + " |")
    return lines


def acting_table(rows: Sequence[dict[str, Any]], task: str, step: int) -> list[str]:
    """Markdown lines: each acting mode against ``deterministic`` on the same models (paired by seed), per factor."""
    table = _by_seed(rows)
    factors = report._ordered({row["preset"] for row in rows if row["task"] == task}, list(FACTORS))
    others = [mode for mode in ACTING_MODES if mode != "deterministic"]
    lines = [
        f"### {task}, {step} gradient steps: each acting mode minus `deterministic`, same models (paired by seed)",
        "",
        "| factor | " + " | ".join(f"`{mode}`" for mode in others) + " |",
        "|---|" + "---|" * len(others),
    ]
    for factor in factors:
        base = table.get((task, step, factor, "deterministic"), {})
        cells = [_paired(table.get((task, step, factor, mode), {}), base) for mode in others]
        lines.append(f"| {factor} | " + " | ".join(cells) + " |")
    return lines


def write_report(out: pathlib.Path) -> str:
    """Write ``table.md`` from ``results.csv`` in ``out``; :return: its text."""
    rows = report.load(out / "results.csv")
    tasks = report._ordered({row["task"] for row in rows}, report.TASK_ORDER)
    lines = [
        "# Ablations: one factor at a time from the base configuration (`a+b`: factor `b` on top of `a`)",
        "",
        "Base: " + ", ".join(f"`{key}={value!r}`" for key, value in BASE.items()) + ", batch 256 (CRR's defaults "
        "otherwise). Factors:",
        "",
    ]
    lines += [
        f"- `{name}`: {factor_changes(name) or 'the base itself'}"
        for name in report._ordered({row["preset"] for row in rows}, list(FACTORS))
    ]
    lines += ["", "Acting modes: " + "; ".join(f"`{mode}`: {text}" for mode, text in ACTING_MODES.items()) + ".", ""]
    lines += [f"Generated by `python -m benchmarks.ablations report` from `results.csv` ({len(rows)} rows).", ""]
    for task in tasks:
        steps = sorted({row["step"] for row in rows if row["task"] == task})
        for step in steps:
            lines += factor_table(rows, task, step) + [""]
        lines += acting_table(rows, task, steps[-1]) + [""]
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


# ---------------------------------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the factors not yet in the CSV, then write the report")
    run.add_argument("--tasks", nargs="+", default=["cartpole-swingup", "walker-walk"])
    run.add_argument("--factors", nargs="+", default=list(FACTORS), help="names of FACTORS, or several joined by '+'")
    run.add_argument("--modes", nargs="+", default=None, help="score each model only in these acting modes (default: all)")
    run.add_argument("--scored-at", nargs="+", type=int, default=None, help="evaluate only these snapshots (default: all)")
    paper_tables.add_grid_options(run, steps=10_000, out=DEFAULT_OUT)
    rep = sub.add_parser("report", help="write table.md from results.csv")
    rep.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    failed = False
    if args.command == "run":
        scored_at = tuple(args.scored_at or ())
        protocol = paper_tables.Protocol(
            args.steps, args.snapshot_interval, args.n_episodes, 256, args.n_eval_envs, scored_at, args.save_models
        )

        def grid() -> list[paper_tables.RunSpec]:  # an unknown task or factor is one line (named_grid)
            tasks = [paper_tables.parse_task(task) for task in args.tasks]
            return make_runs(args.factors, tasks, args.seeds, protocol, args.modes)

        runs = paper_tables.named_grid(grid)
        outcomes = paper_tables.run_grid(runs, args.out / "results.csv", args.backend, num_cpus=args.num_cpus)
        failed = any(outcome["error"] for outcome in outcomes)
    status = paper_tables.report_rows(args.out, lambda: print(write_report(args.out)))
    return max(status, int(failed))


if __name__ == "__main__":
    sys.exit(main())
