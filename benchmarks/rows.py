"""
The benchmark's per-snapshot rows: one CSV row per (preset, task, seed, snapshot), its columns declared once by
:class:`SnapshotRow`, written by ``benchmarks.paper_tables`` (and the scripts that run its grid) and read back by
``benchmarks.report``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import pathlib
import warnings
from collections.abc import Iterable, Mapping
from typing import Any


@dataclasses.dataclass(frozen=True)
class SnapshotRow:
    """
    One evaluation of one run at one snapshot (A.2: every ``snapshot_interval`` gradient steps).

    :param preset: the column (a preset of ``sb3_crr.presets``, a baseline, or a d3rlpy column)
    :param task: the task's name
    :param seed: the run's seed
    :param step: gradient steps done at this snapshot
    :param mean_return: mean return of the evaluation episodes
    :param std_return: their standard deviation
    :param n_episodes: evaluation episodes
    :param weight_nonzero: fraction of the batch the binary filter kept at this step (NaN: not logged)
    :param mode: how the policy acted (CWP, the mixture's mode, ...)
    :param run: the training run (a preset and its ``_nocwp`` twin share one)
    :param env_id: the evaluation environment
    :param dataset: where the dataset came from
    :param dataset_mean_return: the dataset's mean episode return
    :param dataset_max_return: its best episode's return
    :param dataset_transitions: its number of transitions
    :param total_steps: the run's gradient steps in all
    :param snapshot_interval: gradient steps between snapshots
    :param batch_size: transitions per gradient step
    :param wall_time_s: seconds since the run started, at this snapshot
    :param train_time_s: of which training (evaluation excluded)
    """

    preset: str
    task: str
    seed: int
    step: int
    mean_return: float
    std_return: float
    n_episodes: int
    weight_nonzero: float
    mode: str
    run: str
    env_id: str
    dataset: str
    dataset_mean_return: float
    dataset_max_return: float
    dataset_transitions: int
    total_steps: int
    snapshot_interval: int
    batch_size: int
    wall_time_s: float
    train_time_s: float

    def as_dict(self) -> dict[str, Any]:
        """The row as the CSV writer takes it."""
        return dataclasses.asdict(self)


COLUMNS = [field.name for field in dataclasses.fields(SnapshotRow)]
_TYPES = {field.name: field.type for field in dataclasses.fields(SnapshotRow)}


def parse(row: Mapping[str, str]) -> dict[str, Any]:
    """
    A CSV row with its numbers parsed by the schema's types: an empty number reads NaN (a float) or None (an
    integer); columns outside the schema pass through as text.
    """
    parsed: dict[str, Any] = dict(row)
    for key, value in row.items():
        kind = _TYPES.get(key)
        if kind == "int":
            parsed[key] = int(float(value)) if value not in (None, "") else None
        elif kind == "float":
            parsed[key] = float(value) if value not in (None, "", "nan") else math.nan
    return parsed


def read_rows(path: pathlib.Path) -> list[dict[str, str]]:
    """:return: the CSV's complete rows as text (empty when there is no file); an incomplete row is left out, with a warning"""
    if not path.exists():
        return []
    with path.open(newline="") as file:
        rows = list(csv.DictReader(file))
    complete = [row for row in rows if None not in row and all(row.get(column) is not None for column in COLUMNS)]
    if len(complete) < len(rows):
        warnings.warn(f"{path}: {len(rows) - len(complete)} incomplete rows left out (a write was cut short)")
    return complete


def load(path: pathlib.Path) -> list[dict[str, Any]]:
    """:return: every row of the CSV with its numbers parsed (see :func:`parse`)"""
    with pathlib.Path(path).open(newline="") as file:
        return [parse(row) for row in csv.DictReader(file)]


def done_keys(path: pathlib.Path) -> set[tuple[str, str, int]]:
    """:return: the (run, task, seed) of every run with rows in the CSV"""
    return set(done_runs(path))


def done_runs(path: pathlib.Path) -> dict[tuple[str, str, int], tuple[set[tuple[str, str]], set[int]]]:
    """:return: per (run, task, seed) in the CSV, the (preset, mode) columns its rows hold and its total steps"""
    runs: dict[tuple[str, str, int], tuple[set[tuple[str, str]], set[int]]] = {}
    for row in read_rows(path):
        outputs, steps = runs.setdefault((row["run"], row["task"], int(row["seed"])), (set(), set()))
        outputs.add((row["preset"], row["mode"]))
        steps.add(int(row["total_steps"]))
    return runs


def append_rows(path: pathlib.Path, rows: Iterable[SnapshotRow | Mapping[str, Any]]) -> None:
    """
    Add rows to the CSV, replacing the rows of the same runs (a run's rows are written once, all together). The CSV
    is rewritten to a temporary file that replaces it in one rename: a crash leaves the old CSV or the new one.
    """
    from sb3_crr.atomic import atomic_path

    new = [row.as_dict() if isinstance(row, SnapshotRow) else dict(row) for row in rows]
    new_keys = {(str(row["run"]), str(row["task"]), str(row["seed"])) for row in new}
    kept = [row for row in read_rows(path) if (row["run"], row["task"], row["seed"]) not in new_keys]
    with atomic_path(path) as temporary, temporary.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows([*kept, *new])
