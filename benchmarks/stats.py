"""
The benchmarks' statistics, in one place: mean ± standard error over seeds, differences of two columns with their
standard error and a verdict, the best-snapshot score of each seed (A.2), and aggregates over tasks (IQM and
optimality gap with stratified-bootstrap intervals, through rliable, the pinned extra).

Every standard error here is the sample standard deviation over seeds (ddof = 1) over √n; with one seed there is
none (NaN), and no verdict rests on it.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from sb3_crr.evaluation import aggregate_seeds, seed_score

# A difference counts as real beyond this many standard errors.
N_STANDARD_ERRORS = 2.0


def standard_error(values: Iterable[float]) -> float:
    """The standard error of the mean of ``values`` (sample std / √n); NaN with fewer than two values."""
    array = np.asarray(list(values), dtype=np.float64)
    return float(array.std(ddof=1) / np.sqrt(len(array))) if len(array) > 1 else float("nan")


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    """:return: ``(mean, standard error)`` of ``values``"""
    array = np.asarray(list(values), dtype=np.float64)
    return float(array.mean()), standard_error(array)


def format_mean_se(values: Iterable[float], digits: int = 1) -> str:
    """``"mean ± SE"`` with ``digits`` decimals (the SE reads ``nan`` with one value)."""
    mean, se = mean_se(values)
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def compare(a: Sequence[float], b: Sequence[float], paired: bool = False) -> tuple[float, float, str]:
    """
    The difference of the mean seed scores ``a - b`` and its standard error; ``paired`` for the same seeds' models
    (the CWP twins), where the SE is that of the per-seed differences.

    :param a: seed scores of the first column (in seed order when paired)
    :param b: seed scores of the second column
    :param paired: compare seed by seed
    :return: ``(difference, standard error, verdict)``, the verdict ``"better"`` / ``"worse"`` beyond 2 SE,
        ``NO_SE`` without a standard error (a side of one seed), else ``"within noise"``
    """
    a_arr, b_arr = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    diff = float(a_arr.mean() - b_arr.mean())
    if paired and len(a_arr) == len(b_arr):
        se = standard_error(a_arr - b_arr)  # NaN for one pair
    else:  # a side of one seed has no variance to add: no standard error, no verdict
        se = float(np.sqrt(standard_error(a_arr) ** 2 + standard_error(b_arr) ** 2))
    return diff, se, verdict(diff, se)


#: The verdict of a comparison without a standard error (a side of one seed): nothing can be said of it.
NO_SE = "no SE: one seed"


def verdict(diff: float, se: float) -> str:
    """``"better"`` / ``"worse"`` when ``diff`` is beyond 2 SE of zero, ``NO_SE`` for a NaN SE, else ``"within noise"``."""
    if np.isnan(se):
        return NO_SE
    if diff > N_STANDARD_ERRORS * se:
        return "better"
    return "worse" if diff < -N_STANDARD_ERRORS * se else "within noise"


def seed_scores(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], dict[int, float]]:
    """
    A.2: each seed's score is its best snapshot's mean return.

    :param rows: per-snapshot rows with ``task``, ``preset``, ``seed`` and ``mean_return``
    :return: ``{(task, preset): {seed: score}}``
    """
    snapshots: dict[tuple[str, str, int], list[float]] = defaultdict(list)
    for row in rows:
        snapshots[(row["task"], row["preset"], row["seed"])].append(row["mean_return"])
    scores: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    for (task, preset, seed), means in snapshots.items():
        scores[(task, preset)][seed] = seed_score(means)
    return dict(scores)


def summary(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """:return: ``{(task, preset): (mean over seeds, std over seeds, number of seeds)}`` of the A.2 seed scores"""
    out = {}
    for key, by_seed in seed_scores(rows).items():
        mean, std = aggregate_seeds(list(by_seed.values()))
        out[key] = (mean, std, len(by_seed))
    return out


# ---------------------------------------------------------------------------------------------------- aggregates
def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all the scores (the middle 50%, as rliable's ``aggregate_iqm``)."""
    values = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    n = len(values)
    # scipy.stats.trim_mean(values, 0.25): drop int(0.25 n) from each end
    cut = int(0.25 * n)
    return float(values[cut : n - cut].mean())


def optimality_gap(scores: np.ndarray, gamma: float = 1.0) -> float:
    """How far the scores fall short of ``gamma`` on average (rliable's ``aggregate_optimality_gap``)."""
    return float(gamma - np.minimum(np.asarray(scores, dtype=np.float64), gamma).mean())


def numpy_interval_estimates(
    score_dict: dict[str, np.ndarray], func: Callable[[np.ndarray], np.ndarray], reps: int, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Stratified bootstrap (resample seeds within each task) with percentile 95% intervals, like rliable's."""
    rng = np.random.default_rng(seed)
    points, intervals = {}, {}
    for name, scores in score_dict.items():
        n_runs, n_tasks = scores.shape
        samples = []
        for _ in range(reps):
            idx = rng.integers(0, n_runs, size=(n_runs, n_tasks))
            samples.append(func(np.take_along_axis(scores, idx, axis=0)))
        samples_array = np.asarray(samples)
        points[name] = func(scores)
        intervals[name] = np.percentile(samples_array, [2.5, 97.5], axis=0)
    return points, intervals


def iqm_and_gap(score_dict: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> tuple[dict[str, Any], str]:
    """
    IQM and optimality gap of each column's (n_seeds, n_tasks) scores, with 95% stratified-bootstrap intervals.

    Uses ``rliable`` when it imports, else the same computation in plain numpy (the backend used is returned).

    :param score_dict: ``{column: (n_seeds, n_tasks) normalised scores}``
    :param reps: bootstrap replications
    :param seed: the bootstrap's seed (the same seed, the same intervals)
    :return: ``({column: (point (2,), interval (2, 2))}, backend)``: index 0 is IQM, 1 the optimality gap
    """
    try:
        from rliable import library as rly
        from rliable import metrics

        def rly_func(x: np.ndarray) -> np.ndarray:
            return np.array([metrics.aggregate_iqm(x), metrics.aggregate_optimality_gap(x)])

        # rliable 1.2 draws its resampled seeds from numpy's global generator: seed it, and restore it after
        state = np.random.get_state()
        np.random.seed(seed)
        try:
            points, intervals = rly.get_interval_estimates(score_dict, rly_func, reps=reps)
        finally:
            np.random.set_state(state)
        backend = "rliable"
    except Exception:  # noqa: BLE001 - rliable 1.2 fails to import with pandas 3 (through arch): numpy fallback

        def func(x: np.ndarray) -> np.ndarray:
            return np.array([iqm(x), optimality_gap(x)])

        points, intervals = numpy_interval_estimates(score_dict, func, reps, seed)
        backend = "numpy stratified bootstrap (rliable did not import)"
    return {name: (np.asarray(points[name]), np.asarray(intervals[name])) for name in score_dict}, backend
