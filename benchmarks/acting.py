"""
Acting rules scored on saved models: every acting mode of ``sb3_crr.acting.ACTING_MODES``, each CWP mode at several
temperatures ``cwp_beta`` (the paper uses 1, the filter's β), on the same trained models, paired by model.

The models come from a benchmark run with ``--save-models DIR`` (``benchmarks/ablations.py``,
``benchmarks/learning_curves.py``), named ``<run>-<task>-seed<seed>.zip``::

    python -m benchmarks.acting run --models /tmp/models --betas 1 0.1 0.01 --n-episodes 10
    python -m benchmarks.acting report
    python -m benchmarks.acting selectivity --models /tmp/models --betas 1 0.3 0.1 0.01

One CSV row per (model, acting rule); rerunning skips the rows already there.

``selectivity`` asks how much CWP's softmax(Q/β) prefers one of its m noise-off candidates at each temperature, on
states of the model's dataset, without running an episode: the mean probability of the likeliest candidate (1/m: a
uniform choice, 1: a greedy one), the mean entropy of the choice (log m: uniform) and the mean spread of Q over the
candidates (max − min). Written to ``selectivity.csv`` and ``selectivity.md``.
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import re
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks import paper_tables, stats
from sb3_crr.acting import ACTING_MODES, cwp_candidates
from sb3_crr.losses import cwp_probabilities

HERE = pathlib.Path(__file__).resolve().parent

DEFAULT_OUT = HERE / "results" / "acting"
COLUMNS = ["run", "task", "seed", "mode", "cwp_beta", "mean_return", "std_return", "n_episodes"]
_SELECTIVITY_MEASURES = ("max_probability", "entropy", "uniform_entropy", "q_spread", "q_mean")
SELECTIVITY_COLUMNS = ["run", "task", "seed", "cwp_beta", *_SELECTIVITY_MEASURES]
SELECTIVITY_STATES = 2000  # dataset states per task at which selectivity is measured
_NAME = re.compile(r"^(?P<head>.+)-seed(?P<seed>\d+)\.zip$")


def parse_model_name(path: pathlib.Path) -> tuple[str, str, int]:
    """
    :return: ``(run, task, seed)`` of a model saved as ``<run>-<task>-seed<seed>.zip`` (as the benchmarks'
        ``--save-models`` name them), the task one of ``paper_tables.TASKS`` (whose names may hold dashes)
    """
    match = _NAME.match(path.name)
    tasks = sorted(paper_tables.TASKS, key=len, reverse=True)  # the longest first: rodent-run-gaps-lstm before rodent-run-gaps
    task = next((task for task in tasks if match and match["head"].endswith(f"-{task}")), None) if match else None
    if match is None or task is None:
        raise ValueError(
            f"{path.name}: expected <run>-<task>-seed<seed>.zip with a task of {sorted(paper_tables.TASKS)}, as the "
            "benchmarks' --save-models name them"
        )
    return match["head"][: -len(task) - 1], task, int(match["seed"])


def rules(betas: Sequence[float], modes: Sequence[str] = tuple(ACTING_MODES)) -> list[tuple[str, float]]:
    """:return: ``(mode, cwp_beta)`` pairs: each non-CWP mode once (its beta NaN), each CWP mode at every temperature"""
    out: list[tuple[str, float]] = []
    for mode in modes:
        out += [(mode, beta) for beta in betas] if mode.startswith("cwp") else [(mode, float("nan"))]
    return out


def score_model(
    path: pathlib.Path,
    betas: Sequence[float],
    n_episodes: int,
    done: set[tuple[Any, ...]],
    modes: Sequence[str] = tuple(ACTING_MODES),
) -> list[dict]:
    """Evaluate one saved model under every rule not in ``done``; :return: the new CSV rows."""
    import torch as th

    from sb3_crr import CRR
    from sb3_crr.evaluation import evaluate, make_eval_env

    th.set_num_threads(1)
    run, task, seed = parse_model_name(path)
    env_id = paper_tables.TASKS[task][0]
    model = CRR.load(path, device="cpu")
    rows = []
    for mode, beta in rules(betas, modes):
        key = (run, task, seed, mode, "nan" if np.isnan(beta) else f"{beta:g}")
        if key in done:
            continue
        if not np.isnan(beta):
            model.policy.cwp_beta = beta
        th.manual_seed(seed)
        # the benchmarks' evaluation envs: 5 envs seeded 10,000 + seed (paper_tables._run)
        result = evaluate(model, make_eval_env(env_id, n_envs=5, seed=10_000 + seed), n_episodes, mode)
        rows.append(dict(zip(COLUMNS, [*key, result.mean, result.std, len(result.returns)])))
    return rows


def cwp_selectivity(model: Any, observations: np.ndarray, betas: Sequence[float], seed: int = 0) -> list[dict[str, float]]:
    """
    How sharply CWP (mode ``"cwp"``) chooses among its candidates at states ``observations``, per temperature.

    :param model: a trained CRR with a Gaussian-mixture policy and flat vector observations
    :param observations: ``(B, obs_dim)`` states to act at
    :param betas: CWP temperatures
    :param seed: seed of the candidates' component draws
    :return: one dict per temperature: ``cwp_beta``, the mean probability of the likeliest candidate, the mean
        entropy of the choice and the uniform choice's (log m), the mean spread (max − min) and mean of Q over the
        candidates
    """
    import torch as th

    policy = model.policy
    obs = th.as_tensor(np.asarray(observations, dtype=np.float32), device=model.device)
    th.manual_seed(seed)
    with th.no_grad():
        candidates = cwp_candidates(policy.actor(obs), "cwp", policy.clip_actions, policy.n_action_samples)  # (m, B, A)
        q = policy.critic.q_value(obs, candidates)  # (m, B)
    spread, mean = float((q.max(dim=0).values - q.min(dim=0).values).mean()), float(q.mean())
    rows = []
    for beta in betas:
        probabilities = cwp_probabilities(q, beta)  # (B, m)
        entropy = -(probabilities * probabilities.clamp_min(1e-12).log()).sum(dim=-1)
        rows.append(
            dict(
                cwp_beta=float(beta),
                max_probability=float(probabilities.max(dim=-1).values.mean()),
                entropy=float(entropy.mean()),
                uniform_entropy=float(np.log(q.shape[0])),
                q_spread=spread,
                q_mean=mean,
            )
        )
    return rows


def selectivity_of_models(
    models: Sequence[pathlib.Path], betas: Sequence[float], n_states: int = SELECTIVITY_STATES
) -> list[dict]:
    """:func:`cwp_selectivity` of saved models at ``n_states`` states of their task's dataset (the same states for
    every model of a task); :return: ``SELECTIVITY_COLUMNS`` rows."""
    from sb3_crr import CRR
    from sb3_crr.datasets import load_dataset

    rows, states = [], {}
    for path in models:
        run, task, seed = parse_model_name(path)
        if task not in states:
            observations = np.asarray(load_dataset(paper_tables.TASKS[task][1]).observations)  # flat vectors
            index = np.random.default_rng(0).choice(len(observations), size=min(n_states, len(observations)), replace=False)
            states[task] = observations[np.sort(index)]
        model = CRR.load(path, device="cpu")
        rows += [dict(run=run, task=task, seed=seed, **row) for row in cwp_selectivity(model, states[task], betas)]
    return rows


def format_selectivity(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: per task and temperature, each measure's mean ± SE over the models."""
    lines = [
        "# How much CWP's softmax(Q/β) prefers one of its candidates",
        "",
        f"Per task: the mean over models (± SE) of each measure, at {SELECTIVITY_STATES:,} states of the task's dataset; "
        "the candidates are the m noise-off samples of mode `cwp` (m = `n_action_samples`). A probability of 1/m and an "
        f"entropy of log m mean a uniform choice. Generated by `python -m benchmarks.acting selectivity` ({len(rows)} rows).",
        "",
        "| task | models | cwp_beta | likeliest candidate's probability | entropy (uniform) | Q spread over candidates | Q |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    cell = stats.format_mean_se

    groups: dict[tuple[str, float], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["task"], float(row["cwp_beta"]))].append(row)
    for (task, beta), group in sorted(groups.items(), key=lambda item: (item[0][0], -item[0][1])):
        values = {key: [float(row[key]) for row in group] for key in _SELECTIVITY_MEASURES}
        lines.append(
            f"| {task} | {len(group)} | {beta:g} | {cell(values['max_probability'], 3)} | {cell(values['entropy'], 3)} "
            f"({float(group[0]['uniform_entropy']):.3f}) | {cell(values['q_spread'], 3)} | {cell(values['q_mean'], 1)} |"
        )
    return "\n".join(lines) + "\n"


def _read(path: pathlib.Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


def write_report(out: pathlib.Path) -> str:
    """Write ``table.md`` from ``results.csv``: per task and run, each rule's return and its paired effect."""
    rows = _read(out / "results.csv")
    values: dict[tuple[str, str, str, str], dict[int, float]] = defaultdict(dict)
    for row in rows:
        values[(row["task"], row["run"], row["mode"], row["cwp_beta"])][int(row["seed"])] = float(row["mean_return"])
    lines = [
        "# Acting rules on the same trained models",
        "",
        "Each model is scored under every rule with the same evaluation envs (5 envs seeded 10,000 + seed); the "
        "effect is the mean over models of (rule − `deterministic`) ± its standard error, paired by model. "
        f"Generated by `python -m benchmarks.acting report` from `results.csv` ({len(rows)} rows).",
        "",
    ]
    groups = sorted({(task, run) for task, run, _, _ in values})
    for task, run in groups:
        base = values.get((task, run, "deterministic", "nan"), {})
        lines += [
            f"### {task}, `{run}` ({len(base)} models)",
            "",
            "| rule | return (mean ± SE) | − deterministic |",
            "|---|---|---|",
        ]
        for (t, r, mode, beta), by_seed in values.items():
            if (t, r) != (task, run):
                continue
            seeds = sorted(set(by_seed) & set(base))
            array = np.array(list(by_seed.values()))
            se = array.std(ddof=1) / np.sqrt(len(array)) if len(array) > 1 else 0.0
            diff, diff_se, verdict = stats.compare([by_seed[s] for s in seeds], [base[s] for s in seeds], paired=True)
            rule = f"`{mode}`" + ("" if beta == "nan" else f", cwp_beta {beta}")
            effect = "—" if mode == "deterministic" else f"{diff:+.0f} ± {diff_se:.0f} ({verdict})"
            lines.append(f"| {rule} | {array.mean():.0f} ± {se:.0f} | {effect} |")
        lines.append("")
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="score the saved models under every rule not yet in the CSV, then report")
    run.add_argument("--models", type=pathlib.Path, required=True, help="folder of <run>-<task>-seed<seed>.zip models")
    run.add_argument("--betas", nargs="+", type=float, default=[1.0, 0.1, 0.01])
    run.add_argument("--n-episodes", type=int, default=10)
    run.add_argument("--modes", nargs="+", choices=list(ACTING_MODES), default=list(ACTING_MODES))
    run.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    rep = sub.add_parser("report", help="write table.md from results.csv")
    rep.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    sel = sub.add_parser("selectivity", help="how sharply CWP chooses among its candidates, at dataset states")
    sel.add_argument("--models", type=pathlib.Path, required=True, help="folder of <run>-<task>-seed<seed>.zip models")
    sel.add_argument("--betas", nargs="+", type=float, default=[1.0, 0.3, 0.1, 0.01])
    sel.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    if args.command in ("run", "selectivity") and not any(args.models.glob("*.zip")):
        parser.error(f"--models {args.models}: no saved models (*.zip) there; --save-models of a grid script writes them")
    if args.command == "selectivity":
        rows = selectivity_of_models(sorted(args.models.glob("*.zip")), args.betas)
        args.out.mkdir(parents=True, exist_ok=True)
        with (args.out / "selectivity.csv").open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=SELECTIVITY_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
        text = format_selectivity(rows)
        (args.out / "selectivity.md").write_text(text)
        print(text)
        return 0
    if args.command == "run":
        csv_path = args.out / "results.csv"
        args.out.mkdir(parents=True, exist_ok=True)
        done = {tuple(row[c] for c in COLUMNS[:5]) for row in _read(csv_path)}
        done = {(r, t, int(s), m, b) for r, t, s, m, b in done}
        for path in sorted(args.models.glob("*.zip")):
            new = score_model(path, args.betas, args.n_episodes, done, args.modes)
            with csv_path.open("a", newline="") as file:
                writer = csv.DictWriter(file, fieldnames=COLUMNS)
                if file.tell() == 0:
                    writer.writeheader()
                writer.writerows(new)
            print(f"{path.name}: {len(new)} rules scored", flush=True)
    print(write_report(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
