"""The paper-tables benchmark: CSV → table arithmetic, preset grouping, and a tiny grid end to end (local and Ray)."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import pathlib
import sys

import numpy as np
import pytest

from benchmarks import paper_tables, report, stats
from benchmarks.claims import BEST_CRR, DATASET_MEAN, Claim, Comparison, check_claims
from benchmarks.rows import append_rows, done_keys, read_rows
from sb3_crr.datasets import OfflineDataset, write_npz

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _row(preset: str, task: str, seed: int, step: int, mean: float, weight: float = math.nan) -> dict:
    return {
        "preset": preset,
        "task": task,
        "seed": seed,
        "step": step,
        "mean_return": mean,
        "std_return": 0.0,
        "n_episodes": 5,
        "weight_nonzero": weight,
        "mode": "cwp",
        "run": preset.removesuffix("_nocwp"),
        "env_id": "x",
        "dataset": "x",
        "dataset_mean_return": 10.0,
        "dataset_max_return": 110.0,
        "dataset_transitions": 100,
        "total_steps": 2,
        "snapshot_interval": 1,
        "batch_size": 8,
        "wall_time_s": 1.0,
        "train_time_s": 0.5,
    }


def _made_up_rows() -> list[dict]:
    rows = []
    # bc: best snapshots 20, 40 -> mean 30, std 10; crr_binary: best snapshots 60, 80, 100 -> 80 ± 16.33
    for seed, (first, second) in enumerate([(20.0, 5.0), (1.0, 40.0)]):
        rows += [_row("bc", "walker-walk", seed, 1, first), _row("bc", "walker-walk", seed, 2, second)]
    for seed, best in enumerate([60.0, 80.0, 100.0]):
        rows += [
            _row("crr_binary", "walker-walk", seed, 1, best - 50, 0.4),
            _row("crr_binary", "walker-walk", seed, 2, best, 0.5),
        ]
        rows += [_row("crr_binary", "cartpole-swingup", seed, 2, 7.0)]
        rows += [_row("bc", "cartpole-swingup", seed, 2, 7.0)]
    return rows


def test_table_arithmetic_and_bold(tmp_path: pathlib.Path) -> None:
    rows = _made_up_rows()
    summary = stats.summary(rows)
    assert summary[("walker-walk", "bc")] == (30.0, 10.0, 2)
    mean, std, n = summary[("walker-walk", "crr_binary")]
    assert (mean, n) == (80.0, 3) and std == pytest.approx(np.std([60, 80, 100]))
    table = report.markdown_table(rows)
    lines = table.splitlines()
    assert lines[0] == "| task | bc | crr_binary | dataset mean (max) |"
    cartpole, walker = lines[2], lines[3]  # the paper's task order
    assert walker.startswith("| walker-walk |")
    assert "| 30.0 ± 10.0 (2 seeds) |" in walker and "**80.0 ± 16.3**" in walker and "10.0 (110.0)" in walker
    assert cartpole.count("**7.0 ± 0.0**") == 2  # a tie is bold twice

    # the CSV round trip and the whole report (table, aggregates, findings, plots) on the made-up rows
    append_rows(tmp_path / "results.csv", rows)
    assert done_keys(tmp_path / "results.csv") == {
        (run, task, seed) for run in ("bc", "crr_binary") for task in ("walker-walk", "cartpole-swingup") for seed in (0, 1, 2)
    } - {("bc", "walker-walk", 2)}
    text = report.write_report(tmp_path)
    assert "**80.0 ± 16.3**" in text and "CRR ≫ BC" in text
    assert (tmp_path / "learning_curves.png").stat().st_size > 0 and (tmp_path / "weight_fraction.png").exists()


def test_aggregates() -> None:
    scores = np.arange(8, dtype=float).reshape(4, 2)  # 0..7: IQM is the mean of 2..5
    assert stats.iqm(scores) == pytest.approx(3.5)
    assert stats.optimality_gap(np.array([[0.5, 1.5]])) == pytest.approx(0.25)
    rows = _made_up_rows()
    normalised, tasks = report.normalised_scores(rows)
    assert tasks == ["cartpole-swingup", "walker-walk"] and normalised["bc"].shape == (2, 2)  # seeds on every task
    assert normalised["crr_binary"][:, 1] == pytest.approx([0.5, 0.7, 0.9])
    points, intervals = stats.numpy_interval_estimates(normalised, lambda x: np.array([stats.iqm(x)]), reps=50)
    assert intervals["crr_binary"][0][0] <= points["crr_binary"][0] <= intervals["crr_binary"][1][0]


def test_group_presets_trains_cwp_twins_once() -> None:
    runs = paper_tables.group_presets(["crr_binary_max", "crr_binary_max_nocwp", "bc", "crr_binary_max_kstep5", "d3rlpy_crr"])
    assert [run for run, _, _ in runs] == ["crr_binary_max", "bc", "crr_binary_max_kstep5", "d3rlpy_crr"]
    assert runs[0][1] == (("crr_binary_max", "cwp"), ("crr_binary_max_nocwp", "deterministic"))
    assert "cwp" not in runs[0][2] and runs[2][2]["k_step"] == 5
    assert paper_tables.parse_task("p=Pendulum-v1:/tmp/d.npz") == ("p", "Pendulum-v1", "/tmp/d.npz")


@pytest.fixture(scope="module")
def pendulum_dataset(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    rng = np.random.default_rng(0)
    episodes, length = 2, 50
    observations = rng.uniform(-1, 1, size=(episodes * (length + 1), 3)).astype(np.float32)
    actions = rng.uniform(-2, 2, size=(episodes * length, 1)).astype(np.float32)
    rewards = rng.uniform(-5, 0, size=episodes * length)
    truncations = np.zeros(episodes * length, dtype=bool)
    truncations[length - 1 :: length] = True
    dataset = OfflineDataset(observations, actions, rewards, np.zeros_like(truncations), truncations)
    path = tmp_path_factory.mktemp("data") / "pendulum.npz"
    write_npz(dataset, path)
    return path


def _tiny_grid(dataset: pathlib.Path, presets: list[str], tasks: list[str] | None = None) -> list[paper_tables.RunSpec]:
    protocol = paper_tables.Protocol(total_steps=4, snapshot_interval=2, n_episodes=1, batch_size=8, n_eval_envs=1)
    tasks = tasks or [f"pendulum=Pendulum-v1:{dataset}"]
    return paper_tables.make_grid(presets, [paper_tables.parse_task(t) for t in tasks], [0], protocol)


def test_local_grid_reports_a_crash_and_goes_on(pendulum_dataset: pathlib.Path, tmp_path: pathlib.Path) -> None:
    # the Pendulum dataset does not fit MountainCarContinuous (3 vs 2 observation features): that run crashes
    grid = _tiny_grid(
        pendulum_dataset,
        ["bc"],
        [f"pendulum=Pendulum-v1:{pendulum_dataset}", f"bad=MountainCarContinuous-v0:{pendulum_dataset}"],
    )
    lines: list[str] = []
    outcomes = paper_tables.run_grid(grid, tmp_path / "results.csv", backend="local", log=lines.append)
    assert [o["error"] is None for o in outcomes] == [True, False]
    assert "DatasetError" in outcomes[1]["error"] and any("failed" in line for line in lines)
    rows = report.load(tmp_path / "results.csv")
    assert [(r["task"], r["step"]) for r in rows] == [("pendulum", 2), ("pendulum", 4)]


def test_a_modes_returns_do_not_depend_on_the_modes_scored_before_it(pendulum_dataset) -> None:
    (spec,) = _tiny_grid(pendulum_dataset, ["crr_binary"])
    alone = paper_tables.run_one(dataclasses.replace(spec, outputs=(("crr_binary", "cwp"),)))
    after = paper_tables.run_one(dataclasses.replace(spec, outputs=(("a", "stochastic"), ("crr_binary", "cwp"))))
    assert alone["error"] is None and after["error"] is None
    cwp = [[row["mean_return"] for row in outcome["rows"] if row["mode"] == "cwp"] for outcome in (alone, after)]
    assert len(cwp[0]) == 2 and cwp[0] == cwp[1]  # the stochastic mode's draws before it changed nothing


def test_a_run_in_the_csv_is_not_run_again_but_a_column_it_lacks_is_named(pendulum_dataset, tmp_path) -> None:
    csv_path = tmp_path / "results.csv"
    paper_tables.run_grid(_tiny_grid(pendulum_dataset, ["crr_exp"]), csv_path, backend="local", log=lambda line: None)
    lines: list[str] = []
    # the same run with its no-CWP twin: the twin's column is not in the CSV, and the run is not redone silently
    assert (
        paper_tables.run_grid(_tiny_grid(pendulum_dataset, ["crr_exp", "crr_exp_nocwp"]), csv_path, "local", log=lines.append)
        == []
    )
    assert any("warning: crr_exp/pendulum/seed0" in line and "crr_exp_nocwp" in line for line in lines)


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for the file's Ray tests (``run_grid`` then leaves it running); its workers import benchmarks."""
    ray = pytest.importorskip("ray")
    env_vars = {"PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": env_vars}, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_two_run_grid_on_local_ray(pendulum_dataset: pathlib.Path, tmp_path: pathlib.Path, ray_session) -> None:
    csv_path = tmp_path / "results.csv"
    grid = _tiny_grid(pendulum_dataset, ["crr_binary", "crr_binary_nocwp", "bc"])
    assert len(grid) == 2  # crr_binary and its _nocwp twin are one run
    lines: list[str] = []
    outcomes = paper_tables.run_grid(grid, csv_path, backend="ray", num_cpus=2, log=lines.append)
    assert all(o["error"] is None for o in outcomes), [o["error"] for o in outcomes]
    assert any(line.startswith("[2/2]") for line in lines)
    rows = report.load(csv_path)
    assert sorted({(r["preset"], r["step"]) for r in rows}) == [
        ("bc", 2),
        ("bc", 4),
        ("crr_binary", 2),
        ("crr_binary", 4),
        ("crr_binary_nocwp", 2),
        ("crr_binary_nocwp", 4),
    ]
    crr = [r for r in rows if r["preset"].startswith("crr_binary")]
    assert all(0.0 <= r["weight_nonzero"] <= 1.0 for r in crr)
    assert all(math.isnan(r["weight_nonzero"]) for r in rows if r["preset"] == "bc")
    assert {r["mode"] for r in crr} == {"cwp", "deterministic"}
    assert all(r["dataset_transitions"] == 100 for r in rows)
    # rerunning skips what is in the CSV
    assert paper_tables.run_grid(grid, csv_path, backend="ray", num_cpus=2, log=lines.append) == []
    assert len(report.load(csv_path)) == len(rows)


def _records_its_priority(spec, checkpoints):
    """A runner that only writes down the scheduling priority it runs at."""
    checkpoints.mkdir(parents=True, exist_ok=True)
    (checkpoints / f"{spec.run}.priority").write_text(str(os.getpriority(os.PRIO_PROCESS, 0)))
    return {"key": spec.key, "label": spec.label, "rows": [], "error": None, "seconds": 0.0}


def test_ray_runs_at_the_drivers_priority(pendulum_dataset: pathlib.Path, tmp_path: pathlib.Path, ray_session) -> None:
    # Ray starts its workers at nice 15; a run competes as the driver does (a driver started with nice keeps it)
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    grid = _tiny_grid(pendulum_dataset, ["bc"])
    paper_tables.run_grid(grid, tmp_path / "results.csv", backend="ray", log=lambda line: None, runner=_records_its_priority)
    assert (tmp_path / "checkpoints" / "bc.priority").read_text() == str(os.getpriority(os.PRIO_PROCESS, 0))


def test_our_baselines_are_columns_of_the_grid(pendulum_dataset: pathlib.Path, tmp_path: pathlib.Path) -> None:
    grid = _tiny_grid(pendulum_dataset, ["crr_binary_max", "d4pg", "abm", "bcq"])
    assert [spec.run for spec in grid] == ["crr_binary_max", "d4pg", "abm", "bcq"]
    with pytest.warns(UserWarning, match="critic's support"):  # Pendulum's returns lie below the default supports
        outcomes = paper_tables.run_grid(grid, tmp_path / "results.csv", backend="local", log=lambda line: None)
    assert all(outcome["error"] is None for outcome in outcomes)
    rows = report.load(tmp_path / "results.csv")
    assert {row["preset"] for row in rows} == {"crr_binary_max", "d4pg", "abm", "bcq"}
    found = report.findings(rows).split("CRR beats offline D4PG, ABM and BCQ")[1]
    assert all(f"vs `{name}`" in found for name in ("d4pg", "abm", "bcq"))


# ---------------------------------------------------------------------------------------------------- faults
class Stopped(BaseException):
    """The process stops here (what a kill looks like to the code after it)."""


def _stops_after_first_snapshot(spec, checkpoints):
    """A runner whose first attempt of each run stops right after its first snapshot is checkpointed."""
    marker = checkpoints / f"{spec.run}.stopped"

    def stop(step):
        if not marker.exists():
            marker.write_text(str(step))
            raise Stopped

    checkpoints.mkdir(parents=True, exist_ok=True)
    return paper_tables.run_one(spec, checkpoints, on_snapshot=stop)


def _dies_after_first_snapshot(spec, checkpoints):
    """As above, but the worker process dies (``os._exit``), as when it is killed or runs out of memory."""
    marker = checkpoints / f"{spec.run}.died"

    def die(step):
        if not marker.exists():
            marker.write_text(str(step))
            os._exit(1)

    checkpoints.mkdir(parents=True, exist_ok=True)
    return paper_tables.run_one(spec, checkpoints, on_snapshot=die)


def _results(path: pathlib.Path) -> list[tuple]:
    keys = ("preset", "step", "mean_return", "std_return", "weight_nonzero")
    return sorted(tuple(str(row[key]) for key in keys) for row in read_rows(path))


@pytest.fixture(scope="module")
def uninterrupted(pendulum_dataset, tmp_path_factory) -> list[tuple]:
    csv_path = tmp_path_factory.mktemp("whole") / "results.csv"
    grid = _tiny_grid(pendulum_dataset, ["crr_binary", "crr_binary_nocwp"])
    assert all(o["error"] is None for o in paper_tables.run_grid(grid, csv_path, backend="local", log=lambda line: None))
    return _results(csv_path)


def test_a_stopped_local_grid_resumes_its_run_from_the_last_snapshot_exactly(pendulum_dataset, tmp_path, uninterrupted):
    csv_path = tmp_path / "results.csv"
    grid = _tiny_grid(pendulum_dataset, ["crr_binary", "crr_binary_nocwp"])
    with pytest.raises(Stopped):
        paper_tables.run_grid(grid, csv_path, backend="local", log=lambda line: None, runner=_stops_after_first_snapshot)
    folder = tmp_path / "checkpoints" / "crr_binary__pendulum__seed0"
    assert not csv_path.exists() and [path.name for path in folder.glob("model*.zip")] == ["model_2.zip"]
    # killed after a later snapshot's model was written but before its progress was: the pair before it is kept
    (folder / "model_4.zip").write_bytes((folder / "model_2.zip").read_bytes())
    outcomes = paper_tables.run_grid(grid, csv_path, "local", log=lambda line: None, runner=_stops_after_first_snapshot)
    assert [o["error"] for o in outcomes] == [None]
    assert _results(csv_path) == uninterrupted  # the resumed run's rows are the uninterrupted run's, to the digit
    assert not (tmp_path / "checkpoints" / "crr_binary__pendulum__seed0").exists()


def test_a_ray_worker_that_dies_is_retried_and_the_csv_holds_each_row_once(
    pendulum_dataset, tmp_path, uninterrupted, ray_session
):
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    csv_path = tmp_path / "results.csv"
    grid = _tiny_grid(pendulum_dataset, ["crr_binary", "crr_binary_nocwp"])
    lines: list[str] = []
    outcomes = paper_tables.run_grid(grid, csv_path, "ray", num_cpus=1, log=lines.append, runner=_dies_after_first_snapshot)
    assert (tmp_path / "checkpoints" / "crr_binary.died").read_text() == "2", "the worker did not die"
    assert [o["error"] for o in outcomes] == [None], lines
    assert _results(csv_path) == uninterrupted


def test_the_csv_is_rewritten_whole_or_not_at_all_and_never_holds_a_row_twice(tmp_path, monkeypatch):
    csv_path = tmp_path / "results.csv"
    rows = _made_up_rows()
    append_rows(csv_path, rows[:4])
    before = csv_path.read_bytes()
    original = csv.DictWriter.writerows

    def dies_half_way(self, many):
        original(self, list(many)[:1])
        raise Stopped

    monkeypatch.setattr(csv.DictWriter, "writerows", dies_half_way)
    with pytest.raises(Stopped):
        append_rows(csv_path, rows[4:])
    monkeypatch.undo()
    assert csv_path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["results.csv"]
    append_rows(csv_path, rows[:4])  # the same run's rows again replace, not add
    assert len(read_rows(csv_path)) == 4
    with csv_path.open("a") as file:
        file.write("bc,walker-walk,9,1,20.0")  # a row cut short by an older writer
    with pytest.warns(UserWarning, match="1 incomplete rows left out"):
        assert len(read_rows(csv_path)) == 4


def test_compare_pairs_seeds_and_calls_a_difference_real_beyond_two_standard_errors() -> None:
    better_each_seed, other = [10.0, 12.0, 14.0], [9.0, 11.0, 13.0]  # one point better on every seed
    assert stats.compare(better_each_seed, other, paired=True) == (1.0, 0.0, "better")
    diff, se, verdict = stats.compare(better_each_seed, other)  # unpaired: the seeds' spread is noise
    assert diff == 1.0 and se == pytest.approx(np.sqrt(2 * 4 / 3)) and verdict == "within noise"
    assert stats.compare(other, better_each_seed, paired=True)[2] == "worse"
    assert stats.verdict(2.0, 1.0) == "within noise" and stats.verdict(2.01, 1.0) == "better"
    # one seed has no spread to measure: no standard error, so no verdict, paired or not, against one or many
    for a, b, paired in (([10.0], [5.0], False), ([10.0], [5.0], True), ([10.0], [5.0, 6.0, 7.0], False)):
        diff, se, verdict = stats.compare(a, b, paired=paired)
        assert np.isnan(se) and verdict == stats.NO_SE, (a, b, paired)
    from benchmarks.claims import claim_verdict

    assert claim_verdict("no worse", -98.0, stats.NO_SE) == "not judged (one seed: no standard error)"  # not confirmed


def test_the_learning_curve_report_gives_no_ratio_over_a_return_of_zero_or_below() -> None:
    from benchmarks.learning_curves import ratio_table

    table = {
        ("t", "crr_binary_max", "cwp"): {5000: {0: 4.0, 1: 6.0}},
        ("t", "d3rlpy_crr", "predict"): {5000: {0: 0.0, 1: 0.0}},
    }
    lines = ratio_table(table, ["t"], [5000], ("crr_binary_max", "cwp"))
    assert "| t | 5 / 0 |" in lines and lines[-1] == "| mean ratio | — |"


def test_mean_se_is_the_sample_std_over_root_n_and_none_from_one_seed() -> None:
    assert stats.mean_se([1.0, 3.0]) == (2.0, 1.0)
    assert stats.format_mean_se([1.0, 3.0], digits=2) == "2.00 ± 1.00"
    assert np.isnan(stats.standard_error([5.0]))


def test_claims_are_checked_by_direction_against_two_standard_errors() -> None:
    rows = _made_up_rows()  # walker: crr_binary 80 ± 16.3 (3 seeds), bc 30 ± 10 (2 seeds): +50 ± 15.3
    claims = (
        Claim("**CRR beats BC**", (Comparison(BEST_CRR, "bc", DATASET_MEAN),), "better"),
        Claim("**BC no worse**", (Comparison("bc", "crr_binary"),), "no worse", easy_tasks_only=True),
        Claim("**CRR hurts**", (Comparison(BEST_CRR, "bc"),), "worse"),
        Claim("**absent columns**", (Comparison(BEST_CRR, "d4pg"),), "better", optional=True),
    )
    text = check_claims(rows, ["walker-walk", "cartpole-swingup"], ["crr_binary"], {"walker-walk": 10.0}, claims)
    sections = text.split("\n\n")
    assert [section.splitlines()[0] for section in sections] == ["**CRR beats BC**", "**BC no worse**", "**CRR hurts**"]
    beats, no_worse, hurts = (section.splitlines()[1:] for section in sections)
    assert beats[0].startswith("- walker-walk: `crr_binary` 80.0 ± 16.3 vs `bc` 30.0 ± 10.0: +50.0 ± 15.3")
    assert beats[0].endswith("— **confirmed** (dataset mean 10.0)")
    assert beats[1].split("— ")[1].startswith("**not confirmed (within noise)**")  # cartpole: a tie
    assert no_worse[0].endswith("**not confirmed (worse)**")  # walker is one of the paper's easy tasks: no note
    assert no_worse[1].endswith("**confirmed (within noise)**")
    assert hurts[0].endswith("**not confirmed (better)**")


def test_a_claim_about_the_hard_tasks_says_so_on_the_papers_easy_ones() -> None:
    rows = _made_up_rows()  # walker-walk is one of the paper's easy tasks
    claims = (Claim("**BC worse on the hard tasks**", (Comparison("bc", "crr_binary"),), "worse", hard_tasks_only=True),)
    lines = check_claims(rows, ["walker-walk"], ["crr_binary"], {"walker-walk": 10.0}, claims).splitlines()
    assert lines[1].endswith("**confirmed** (an easy task in the paper)")


def test_a_regenerated_report_keeps_its_hand_written_reading(tmp_path) -> None:
    from benchmarks.report import write_generated

    path = tmp_path / "report.md"
    write_generated(path, "# table\n\n| a |\n")
    assert path.read_text() == "# table\n\n| a |\n"
    path.write_text(path.read_text() + "\n## Reading (by hand)\n\nwhat the numbers mean\n")
    write_generated(path, "# table\n\n| b |\n")
    assert path.read_text() == "# table\n\n| b |\n\n## Reading (by hand)\n\nwhat the numbers mean\n"


def test_the_guard_overhead_benchmark_runs_and_writes_its_table(tmp_path, monkeypatch) -> None:
    from benchmarks import guard_overhead

    out = tmp_path / "guard.md"
    argv = ["guard_overhead", "--batch-sizes", "32", "--rounds", "1", "--work", "32", "--warmup", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    guard_overhead.main()
    text = out.read_text()
    assert "| raise (default) |" in text and "% of the step" in text


def test_a_budget_record_refuses_rows_of_another_budget_and_a_folder_without_rows_takes_any(tmp_path) -> None:
    from benchmarks.report import check_budget

    record, rows = tmp_path / "budget.json", tmp_path / "rows.csv"
    check_budget(record, dict(steps=50_000), rows)  # no rows yet (an interrupted run of a typo)
    check_budget(record, dict(steps=5000), rows)  # the corrected run starts the folder
    rows.write_text("agent,seed\n")
    check_budget(record, dict(steps=5000), rows)  # a rerun of the same budget
    with pytest.raises(SystemExit, match=r"rows.csv: its rows were made with steps 5000 \(this run: 40\)"):
        check_budget(record, dict(steps=40), rows)
    with pytest.raises(SystemExit, match=r"episodes None \(this run: 3\)"):
        check_budget(record, dict(steps=5000, episodes=3), rows)
