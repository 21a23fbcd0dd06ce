"""
CRR with Discrete actions on the whole replay of a DQN agent on CartPole-v1: CRR and BC, 3 seeds.

The dataset (``benchmarks/data/cartpole_dqn.npz``) is the 50,000-step replay of SB3's DQN with rl-zoo's CartPole-v1
hyperparameters, from its random warm-up to its late good policy:

    python -m sb3_crr collect --env CartPole-v1 --algo DQN --steps 50000 --out benchmarks/data/cartpole_dqn \\
        --net-arch 256 256 --learning-starts 1000 --hyperparams learning_rate=0.0023 batch_size=64 \\
        target_update_interval=10 train_freq=256 gradient_steps=128 exploration_fraction=0.16 \\
        exploration_final_eps=0.04 --no-progress-bar

Each run is a preset of ``sb3_crr.presets`` trained for ``--steps`` gradient steps; a snapshot every ``--steps / 5``
steps is evaluated on ``--episodes`` episodes, and a seed scores its best snapshot (appendix A.2). ``crr_binary_max``
is one model per seed, evaluated with CWP (its column) and without (``crr_binary_max_nocwp``).
Rows are appended to ``results/discrete.csv`` as they finish (a rerun skips them); the table goes to
``results/discrete.md``. ``--out DIR`` writes elsewhere; a budget other than the rows' is refused rather than mixed in.

    python -m benchmarks.discrete --threads 1
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
import time
from pathlib import Path

import torch as th

from benchmarks.report import check_budget
from benchmarks.stats import compare, format_mean_se
from sb3_crr import CRR
from sb3_crr.cli import count_type
from sb3_crr.datasets import load_dataset
from sb3_crr.evaluation import SnapshotEvaluation, make_eval_env, seed_score
from sb3_crr.presets import preset

HERE = Path(__file__).parent
DATASET = HERE / "data" / "cartpole_dqn.npz"
RESULTS = HERE / "results"
# run -> (preset, the acting modes its model is evaluated with: one column each)
RUNS: dict[str, tuple[str, tuple[str, ...]]] = {
    "bc": ("bc", ("deterministic",)),
    "crr_binary_max": ("crr_binary_max", ("cwp", "deterministic")),
    "crr_exp": ("crr_exp", ("cwp",)),
}
FIELDS = ("column", "seed", "score", "final", "seconds")
# CartPole pays 1 per step: with gamma 0.99 the values lie in [0, 100]
POLICY_KWARGS = dict(net_arch=[256, 256], n_atoms=21, v_min=0.0, v_max=100.0)


def column_name(run: str, mode: str) -> str:
    """:return: the table's column of ``run`` acting by ``mode`` (``_nocwp`` when a CWP run acts without it)."""
    return f"{run}_nocwp" if mode == "deterministic" and "cwp" in RUNS[run][1] else run


COLUMNS = tuple(column_name(run, mode) for run, (_, modes) in RUNS.items() for mode in modes)


def run(name: str, seed: int, steps: int, episodes: int) -> list[dict[str, float | int | str]]:
    """Train one run with one seed, evaluate its snapshots in each of its modes; :return: a CSV row per column."""
    start = time.time()
    preset_name, modes = RUNS[name]
    model = CRR(
        "MlpPolicy",
        "CartPole-v1",
        dataset=DATASET,
        batch_size=256,
        learning_rate=3e-4,
        seed=seed,
        policy_kwargs=POLICY_KWARGS,
        **{"normalize_observations": False, **preset(preset_name)},  # raw observations, as discrete.csv was made
    )
    evaluations = [
        SnapshotEvaluation(make_eval_env("CartPole-v1", seed=seed + 1000), steps // 5, episodes, mode) for mode in modes
    ]
    model.learn(steps, callback=evaluations)
    rows = []
    for mode, evaluation in zip(modes, evaluations):
        means = [result.mean for _, result in evaluation.snapshots]
        rows.append(
            dict(
                column=column_name(name, mode),
                seed=seed,
                score=seed_score(means),
                final=means[-1],
                seconds=round(time.time() - start),
            )
        )
    return rows


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as file:
        return list(csv.DictReader(file))


def table(rows: list[dict[str, str]]) -> str:
    """:return: the markdown table of mean ± standard error over seeds of the best-snapshot and final returns."""
    lines = ["| column | seeds | best snapshot (A.2) | final snapshot |", "|---|---:|---:|---:|"]
    for column in COLUMNS:
        picked = [row for row in rows if row["column"] == column]
        if not picked:
            continue
        cells = [format_mean_se(float(row[field]) for row in picked) for field in ("score", "final")]
        lines.append(f"| {column} | {len(picked)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def findings(rows: list[dict[str, str]]) -> str:
    """:return: the comparisons that matter here, each a difference of mean scores ± its SE and a verdict."""
    scores = {column: {int(row["seed"]): float(row["score"]) for row in rows if row["column"] == column} for column in COLUMNS}
    lines = []
    for a, b, paired, claim in (
        ("crr_binary_max_nocwp", "bc", False, "CRR (binary max, acting by its policy) beats BC"),
        ("crr_binary_max", "crr_binary_max_nocwp", True, "CWP over all actions helps (the same models)"),
        ("crr_exp", "bc", False, "CRR (exp, acting by CWP) beats BC"),
    ):
        if len(scores[a]) < 2 or len(scores[b]) < 2:
            continue
        seeds = sorted(set(scores[a]) & set(scores[b])) if paired else None
        xa = [scores[a][seed] for seed in seeds] if seeds else list(scores[a].values())
        xb = [scores[b][seed] for seed in seeds] if seeds else list(scores[b].values())
        diff, se, verdict = compare(xa, xb, paired)
        lines.append(
            f"- {claim}: `{a}` − `{b}` = {diff:+.1f} ± {se:.1f} (SE{', paired by seed' if paired else ''}): {verdict}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=count_type(5), default=3000, help="gradient steps per run (5 snapshots)")
    parser.add_argument("--episodes", type=count_type(1), default=5, help="evaluation episodes per snapshot")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", type=count_type(1), default=1)
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of discrete.csv and discrete.md")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "discrete.csv"
    budget = dict(steps=args.steps, episodes=args.episodes)
    check_budget(args.out / "discrete_budget.json", budget, csv_path)
    rows = read_rows(csv_path)
    done = {(row["column"], int(row["seed"])) for row in rows}
    for seed in args.seeds:
        for name in RUNS:
            if (column_name(name, RUNS[name][1][0]), seed) in done:
                continue
            new_rows = run(name, seed, args.steps, args.episodes)
            print(new_rows, flush=True)
            new_file = not csv_path.exists()
            with csv_path.open("a", newline="") as file:
                writer = csv.DictWriter(file, FIELDS)
                if new_file:
                    writer.writeheader()
                writer.writerows(new_rows)
            rows += [{key: str(value) for key, value in row.items()} for row in new_rows]
    write_report(rows, args)


def write_report(rows: list[dict[str, str]], args: argparse.Namespace) -> None:
    dataset = load_dataset(DATASET)
    returns = dataset.episode_returns
    command = " ".join(["python", "-m", "benchmarks.discrete", *map(shlex.quote, sys.argv[1:])])
    text = f"""# Discrete actions: CRR and BC on a DQN replay of CartPole-v1

Written by `{command}` (see `benchmarks/discrete.py` for the dataset's command and the protocol).

- dataset: {dataset.n_transitions} transitions, {dataset.n_episodes} episodes, episode return min / mean / max
  {returns.min():.0f} / {returns.mean():.1f} / {returns.max():.0f} (CartPole-v1's maximum is 500)
- every column: {args.steps} gradient steps, batch 256, Adam 3e-4, networks 256-256, a categorical critic of 21
  atoms on [0, 100]; a snapshot every {args.steps // 5} steps evaluated on {args.episodes} episodes
- mean ± standard error over seeds {sorted({int(row["seed"]) for row in rows})} of each seed's best-snapshot return
  (A.2) and of its final one

{table(rows)}

Comparisons (a difference beyond 2 SE is "better" / "worse", else "within noise"; "no SE" without a standard error):

{findings(rows)}

CWP is defined over all actions here, softmax(Q(s, ·)/β) whatever π's probabilities, with the tables' β = 1. A likely
cause of its loss, not measured here: with a reward of 1 per step and γ = 0.99 the two actions' values at a state
differ by much less than β, so the softmax is close to a coin flip; `cwp_beta` would have to be scaled to the gaps.

Columns are presets of `sb3_crr.presets`: `bc` (constant filter, acting by π's mode), `crr_binary_max` (binary
filter, advantage against the best other action, acting by CWP: softmax(Q/β) over all actions, β = 1),
`crr_binary_max_nocwp` (the same models, acting by π's mode) and `crr_exp` (exp filter, β = 1, advantage against
the exact expectation Σ π(a'|s) Q(s, a'), acting by CWP).
"""
    (args.out / "discrete.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
