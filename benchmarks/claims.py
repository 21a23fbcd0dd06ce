"""
The paper's qualitative findings as data, and the one function that checks them on a table's seed scores.

A claim compares columns task by task: "≫" (``expected="better"``) is confirmed only by a real difference (beyond
2 SE); "≥" / "no harm" (``"no worse"``) is confirmed by a real gain or a difference within noise and refuted by a
real loss; "hurts" (``"worse"``) is confirmed by a real loss only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from benchmarks.stats import NO_SE, compare, seed_scores, summary

# Stands for the CRR column with the best mean score on the task (of the candidates the caller names).
BEST_CRR = "<best CRR>"
# The paper's "easy" dm-control tasks, where binary max wins (table 5: walker walk, cartpole swingup, finger turn hard).
EASY_TASKS = ("cartpole-swingup", "walker-walk", "finger-turn_hard")
CWP_PAIRS = [(name, f"{name}_nocwp") for name in ("crr_exp", "crr_exp_max", "crr_binary", "crr_binary_max")]
OUR_BASELINES = ("d4pg", "abm", "bcq")


@dataclasses.dataclass(frozen=True)
class Comparison:
    """
    Column ``a`` against column ``b`` on each task.

    :param a: the column expected to win (or lose); ``BEST_CRR`` for the best CRR column, left out where that column
        is already an ``a`` of the same claim
    :param b: the column it is compared with
    :param note: appended to the line; ``{dataset_mean}`` is the task's dataset mean return
    """

    a: str
    b: str
    note: str = ""


@dataclasses.dataclass(frozen=True)
class Claim:
    """
    One of the paper's findings.

    :param heading: the markdown heading of its section
    :param comparisons: the columns it compares, on every task
    :param expected: ``"better"``, ``"no worse"`` or ``"worse"`` (of ``a`` against ``b``)
    :param paired: compare seed by seed (the same seeds' models, e.g. acting with and without CWP)
    :param easy_tasks_only: the paper makes the claim for ``EASY_TASKS``; other tasks' lines say so
    :param hard_tasks_only: the paper makes the claim for the other tasks; ``EASY_TASKS``' lines say so
    :param optional: the section is left out when none of its columns are in the table
    """

    heading: str
    comparisons: tuple[Comparison, ...]
    expected: str
    paired: bool = False
    easy_tasks_only: bool = False
    hard_tasks_only: bool = False
    optional: bool = False


DATASET_MEAN = " (dataset mean {dataset_mean:.1f})"
CLAIMS = (
    Claim(
        "**CRR ≫ BC on mixed-quality data** (best CRR column vs `bc`):",
        (Comparison(BEST_CRR, "bc", DATASET_MEAN),),
        "better",
    ),
    Claim(
        "**Binary max ≥ binary on the easy tasks** (same acting mode; the paper's easy tasks: cartpole, walker, finger):",
        (Comparison("crr_binary_max_nocwp", "crr_binary_nocwp"), Comparison("crr_binary_max", "crr_binary")),
        "no worse",
        easy_tasks_only=True,
    ),
    Claim(
        "**CWP helps or does no harm** (the same models, acting with and without CWP):",
        tuple(Comparison(cwp, nocwp) for cwp, nocwp in CWP_PAIRS),
        "no worse",
        paired=True,
    ),
    Claim(
        "**K-step returns hurt** (5-step vs 1-step advantage, binary max, CWP):",
        (Comparison("crr_binary_max_kstep5", "crr_binary_max"),),
        "worse",
    ),
    Claim(
        "**sb3_crr ≥ d3rlpy_crr** (the project's claim; ratio of mean scores, same data, gradient steps, batch and "
        "256x256 networks; d3rlpy's CRR is configured as binary max and acts as the rows' `mode` says: `predict` is its "
        "own CWP over 4 noisy samples, `deterministic` its tanh(μ)):",
        (
            Comparison("crr_binary_max_nocwp", "d3rlpy_crr"),
            Comparison("crr_binary_max", "d3rlpy_crr"),
            Comparison(BEST_CRR, "d3rlpy_crr", " (best sb3_crr column)"),
        ),
        "no worse",
    ),
    Claim(  # section 5: CRR outperforms its baselines
        "**CRR beats offline D4PG, ABM and BCQ** (best CRR column vs each baseline of ours):",
        tuple(Comparison(BEST_CRR, baseline, DATASET_MEAN) for baseline in OUR_BASELINES),
        "better",
        optional=True,
    ),
    Claim(  # section 5 and tables 5-6: D4PG does well on the easy tasks' data and fails on the hard ones
        "**Offline D4PG collapses on the hard tasks** (`d4pg` vs `bc`; the paper's easy tasks: cartpole, walker, finger):",
        (Comparison("d4pg", "bc", DATASET_MEAN),),
        "worse",
        hard_tasks_only=True,
        optional=True,
    ),
)


def check_claims(
    rows: Sequence[Mapping[str, Any]],
    tasks: Sequence[str],
    crr_columns: Sequence[str],
    dataset_means: Mapping[str, float],
    claims: Sequence[Claim] = CLAIMS,
) -> str:
    """
    Each claim checked on each task, from the A.2 seed scores: the two columns' mean ± std, the difference ± its SE
    and the verdict (``confirmed`` / ``not confirmed``).

    :param rows: the CSV rows
    :param tasks: the tasks, in the order to report them
    :param crr_columns: the candidates for ``BEST_CRR``
    :param dataset_means: each task's dataset mean return (for the notes)
    :param claims: the claims to check
    :return: markdown, a section of bullets per claim
    """
    checker = _Checker(seed_scores(rows), summary(rows), crr_columns)
    out = []
    for i, claim in enumerate(claims):
        lines = [line for task in tasks for line in checker.lines(claim, task, dataset_means.get(task, float("nan")))]
        if lines or not claim.optional:
            out += [("\n" if i else "") + claim.heading, *lines]
    return "\n".join(out) + "\n"


def claim_verdict(expected: str, diff: float, verdict: str) -> str:
    """``confirmed`` (maybe within noise) or ``not confirmed`` (why) for a claim ``expected`` and a comparison's verdict."""
    if verdict == NO_SE:
        return "not judged (one seed: no standard error)"
    ok = {"better": verdict == "better", "no worse": verdict != "worse", "worse": verdict == "worse"}[expected]
    if ok:
        return "confirmed" + (" (within noise)" if verdict == "within noise" else "")
    if verdict != "within noise":
        return f"not confirmed ({verdict})"
    in_direction = (diff > 0) if expected == "better" else (diff < 0)
    return "not confirmed (" + ("in the expected direction, " if in_direction else "") + "within noise)"


def _fmt(stat: tuple[float, float, int]) -> str:
    return f"{stat[0]:.1f} ± {stat[1]:.1f}"


@dataclasses.dataclass
class _Checker:
    scores: dict[tuple[str, str], dict[int, float]]
    stats: dict[tuple[str, str], tuple[float, float, int]]
    crr_columns: Sequence[str]

    def lines(self, claim: Claim, task: str, dataset_mean: float) -> list[str]:
        """The claim's lines on one task (none for the comparisons whose columns are not in the table)."""
        named = {comparison.a for comparison in claim.comparisons}
        out = []
        for comparison in claim.comparisons:
            a = comparison.a
            if a == BEST_CRR:
                crr = [(self.stats[(task, p)][0], p) for p in self.crr_columns if (task, p) in self.stats]
                if not crr or max(crr)[1] in named:
                    continue
                a = max(crr)[1]
            text = self.line(task, a, comparison.b, claim.expected, claim.paired)
            if text is None:
                continue
            note = comparison.note.format(dataset_mean=dataset_mean)
            if claim.easy_tasks_only and task not in EASY_TASKS:
                note += " (a hard task in the paper)"
            if claim.hard_tasks_only and task in EASY_TASKS:
                note += " (an easy task in the paper)"
            out.append(text + note)
        return out

    def line(self, task: str, a: str, b: str, expected: str, paired: bool) -> str | None:
        """One comparison as a bullet: both columns, the difference ± SE, and the claim's verdict."""
        if (task, a) not in self.scores or (task, b) not in self.scores:
            return None
        xa, xb = self.scores[(task, a)], self.scores[(task, b)]
        seeds = sorted(set(xa) & set(xb)) if paired else None
        if seeds is not None and not seeds:  # a paired claim with no seed in common has nothing to say
            return None
        diff, se, verdict = compare(
            [xa[s] for s in seeds] if seeds is not None else list(xa.values()),
            [xb[s] for s in seeds] if seeds is not None else list(xb.values()),
            paired,
        )
        mean_b = self.stats[(task, b)][0]
        ratio = f", ×{self.stats[(task, a)][0] / mean_b:.2f}" if mean_b > 0 else ""
        return (
            f"- {task}: `{a}` {_fmt(self.stats[(task, a)])} vs `{b}` {_fmt(self.stats[(task, b)])}: "
            f"{diff:+.1f} ± {se:.1f} (SE{', paired by seed' if paired else ''}{ratio}) — "
            f"**{claim_verdict(expected, diff, verdict)}**"
        )
