"""The ablation and learning-curve benchmarks: their grids, their reports' arithmetic, d3rlpy's acting modes."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from benchmarks import ablations, learning_curves, paper_tables
from benchmarks.rows import COLUMNS, append_rows, read_rows
from sb3_crr.acting import ACTING_MODES, DEFAULT_BC_ACTING_MODE, needs_critic
from sb3_crr.datasets import OfflineDataset, write_npz


def _row(preset: str, task: str, seed: int, step: int, mode: str, mean: float) -> dict:
    row = dict.fromkeys(COLUMNS, 0)
    row.update(preset=preset, run=preset, task=task, seed=seed, step=step, mode=mode, mean_return=mean)
    row.update(dataset_mean_return=10.0, dataset_max_return=100.0, total_steps=step, snapshot_interval=step)
    return row


def test_a_factor_changes_only_its_own_settings():
    base, one = ablations.factor_kwargs("base"), ablations.factor_kwargs("one_gaussian")
    assert one["policy_kwargs"] == {**base["policy_kwargs"], "n_components": 1}
    assert {k: v for k, v in one.items() if k != "policy_kwargs"} == {k: v for k, v in base.items() if k != "policy_kwargs"}
    protocol = paper_tables.Protocol(10, 5, 1)
    runs = ablations.make_runs(["base", "one_gaussian"], [("t", "Pendulum-v1", "d.npz")], [0, 1], protocol)
    assert [(r.run, r.seed) for r in runs] == [("base", 0), ("one_gaussian", 0), ("base", 1), ("one_gaussian", 1)]
    assert [mode for _, mode in runs[0].outputs] == list(ACTING_MODES)
    with pytest.raises(KeyError, match="unknown factor"):
        ablations.factor_kwargs("bigger")
    # factors compose in order, and a composed factor is measured against the factors before its last
    both = ablations.factor_kwargs("normalize_observations+one_gaussian")
    assert both["normalize_observations"] is True and both["policy_kwargs"] == one["policy_kwargs"]
    assert ablations.reference_factor("normalize_observations+one_gaussian") == "normalize_observations"
    assert ablations.reference_factor("one_gaussian") == "base"
    with pytest.raises(KeyError, match="unknown factor 'bigger' in 'one_gaussian\\+bigger'"):
        ablations.factor_kwargs("one_gaussian+bigger")
    scored = ablations.make_runs(["base"], [("t", "Pendulum-v1", "d.npz")], [0], protocol, modes=["cwp", "deterministic"])
    assert [mode for _, mode in scored[0].outputs] == ["deterministic", "cwp"]  # in ACTING_MODES' order
    with pytest.raises(ValueError, match="acting mode must be one of"):
        ablations.make_runs(["base"], [("t", "Pendulum-v1", "d.npz")], [0], protocol, modes=["cwpp"])


def test_ablation_effects_are_paired_by_seed(tmp_path):
    # seeds differ a lot, the factor adds exactly 10 to every seed: the paired effect is +10 ± 0
    rows = []
    for seed, level in enumerate([100.0, 300.0, 500.0]):
        for mode in ACTING_MODES:
            rows.append(_row("base", "cartpole-swingup", seed, 10, mode, level))
            rows.append(_row("one_gaussian", "cartpole-swingup", seed, 10, mode, level + 10 + (mode == "stochastic")))
    append_rows(tmp_path / "results.csv", rows)
    text = ablations.write_report(tmp_path)
    assert "| one_gaussian | 3 | 310 ± 115 (+10 ± 0) |" in text
    assert "| one_gaussian | +0 ± 0 | +1 ± 0 |" in text  # densest, stochastic minus deterministic on the same models
    # a composed factor's effect is against the factor it builds on, not against base
    append_rows(
        tmp_path / "results.csv",
        [_row("one_gaussian+soft_targets", "cartpole-swingup", seed, 10, "cwp", 115.0 + 200 * seed) for seed in range(3)],
    )
    text = ablations.write_report(tmp_path)
    assert "| one_gaussian+soft_targets | 3 | — | — | — | 315 ± 115 (+5 ± 0) |" in text


def test_learning_curve_ratios_and_pairs(tmp_path):
    rows = []
    for seed in range(3):
        for step in (5000, 10000):
            rows.append(_row("crr_binary_max", "cartpole-swingup", seed, step, learning_curves.DEFAULT_MODE, 240.0))
            rows.append(_row("d3rlpy_crr", "cartpole-swingup", seed, step, "predict", 200.0))
            rows.append(_row("bc", "cartpole-swingup", seed, step, DEFAULT_BC_ACTING_MODE, 100.0 + 10 * seed))
    append_rows(tmp_path / "results.csv", rows)
    text = learning_curves.write_report(tmp_path)
    assert "| cartpole-swingup | 240 / 200 = **1.20x** | 240 / 200 = **1.20x** |" in text
    assert "| mean ratio | 1.20x over 1 task | 1.20x over 1 task |" in text
    assert "+130 ± 6 (better)" in text  # CRR − BC: two agents' models, so the SE is unpaired: sqrt(100 / 3)
    assert "## Differences at 5k steps (± SE, paired by seed between one agent's acting modes, unpaired between agents" in text
    assert (tmp_path / "learning_curves.png").stat().st_size > 0
    # a longer budget run on fewer seeds: the seed count is given per budget
    longer = _row("d3rlpy_crr", "cartpole-swingup", 0, 20000, "predict", 300.0)
    append_rows(tmp_path / "results.csv", [{**longer, "run": "d3rlpy_crr_20k"}])
    # one seed at 50k: no standard error
    assert "| d3rlpy_crr | `predict` | 3 / 3 / 1 | 200 ± 0 | 200 ± 0 | 300 ± nan |" in learning_curves.write_report(tmp_path)
    # two runs of one seed that disagree are an error, not silently one of them
    append_rows(tmp_path / "results.csv", [{**longer, "run": "d3rlpy_crr_rerun", "mean_return": 301.0}])
    with pytest.raises(ValueError, match="two different returns for d3rlpy_crr `predict` on cartpole-swingup, seed 0"):
        learning_curves.write_report(tmp_path)
    # BC trains no critic for CWP: it is scored only in the modes that act without one
    bc_modes = [
        mode
        for _, mode in learning_curves.make_runs(
            ["bc"], [("t", "Pendulum-v1", "d.npz")], [0], paper_tables.Protocol(10, 5, 1)
        )[0].outputs
    ]
    assert DEFAULT_BC_ACTING_MODE in bc_modes and not any(needs_critic(mode) for mode in bc_modes)
    # --modes narrows what each agent is scored in; a mode no agent has, or an agent left with none, is an error
    assert learning_curves.agent_modes("d3rlpy_crr", ["cwp", "predict"]) == ("predict",)
    assert learning_curves.agent_modes("crr_binary_max", ["cwp", "predict"]) == ("cwp",)
    with pytest.raises(ValueError, match="unknown acting modes \\['cwpp'\\]"):
        learning_curves.agent_modes("crr_binary_max", ["cwpp"])
    with pytest.raises(ValueError, match="agent 'bc' acts in none of \\['cwp'\\]"):
        learning_curves.agent_modes("bc", ["cwp"])


@pytest.fixture(scope="module")
def pendulum_dataset(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    rng = np.random.default_rng(0)
    episodes, length = 2, 50
    observations = rng.uniform(-1, 1, size=(episodes * (length + 1), 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(episodes * length, 1)).astype(np.float32)
    truncations = np.zeros(episodes * length, dtype=bool)
    truncations[length - 1 :: length] = True
    dataset = OfflineDataset(
        observations, actions, rng.uniform(-5, 0, episodes * length), np.zeros_like(truncations), truncations
    )
    path = tmp_path_factory.mktemp("data") / "pendulum.npz"
    write_npz(dataset, path)
    return path


def test_learning_curves_score_both_libraries_in_their_modes_at_the_chosen_steps(pendulum_dataset, tmp_path):
    pytest.importorskip("d3rlpy")
    protocol = paper_tables.Protocol(6, 2, 1, batch_size=8, n_eval_envs=1, snapshot_steps=(2, 6))
    tasks = [paper_tables.parse_task(f"pendulum=Pendulum-v1:{pendulum_dataset}")]
    runs = learning_curves.make_runs(["crr_binary_max", "d3rlpy_crr"], tasks, [0], protocol)
    assert dict(runs[0].kwargs)["learning_rate"] == dict(runs[1].kwargs)["learning_rate"] == learning_curves.LEARNING_RATE
    assert dict(runs[1].kwargs)["crr_kwargs"] == dict(weight_type="binary", advantage_type="max")
    outcomes = paper_tables.run_grid(runs, tmp_path / "results.csv", backend="local", log=lambda _: None)
    assert all(o["error"] is None for o in outcomes), [o["error"] for o in outcomes]
    rows = read_rows(tmp_path / "results.csv")
    assert sorted({int(r["step"]) for r in rows}) == [2, 6]  # step 4 is a snapshot but is not scored
    assert {r["mode"] for r in rows if r["preset"] == "d3rlpy_crr"} == {"predict", "deterministic"}
    assert {r["mode"] for r in rows if r["preset"] == "crr_binary_max"} == set(ACTING_MODES)


def test_ablations_score_only_the_chosen_snapshots(pendulum_dataset, tmp_path):
    task = f"pendulum=Pendulum-v1:{pendulum_dataset}"
    common = ["run", "--tasks", task, "--factors", "base", "--seeds", "0", "--steps", "6", "--snapshot-interval", "2"]
    with pytest.raises(SystemExit, match=r"--scored-at \[3\]: each must be a snapshot"):
        ablations.main([*common, "--scored-at", "2", "3", "--out", str(tmp_path)])
    args = ["--modes", "deterministic", "cwp_greedy", "--n-episodes", "1", "--n-eval-envs", "1", "--backend", "local"]
    assert ablations.main([*common, *args, "--scored-at", "2", "6", "--out", str(tmp_path)]) == 0
    rows = read_rows(tmp_path / "results.csv")
    assert sorted({int(r["step"]) for r in rows}) == [2, 6]  # step 4 is a snapshot but is not scored
    assert {r["mode"] for r in rows} == {"deterministic", "cwp_greedy"}


def test_d3rlpy_noise_off_mode_is_the_squashed_mean(pendulum_dataset):
    pytest.importorskip("d3rlpy")
    import torch as th

    from benchmarks import d3rlpy_baselines
    from sb3_crr.datasets import load_dataset

    algo = d3rlpy_baselines.make_algo("d3rlpy_crr", batch_size=8, net_arch=(8,))
    algo.build_with_dataset(d3rlpy_baselines.to_mdp_dataset(load_dataset(pendulum_dataset)))
    agent = d3rlpy_baselines.D3rlpyAgent(algo)
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 3)).astype(np.float32)
    mean, _ = agent.predict(obs, mode="deterministic")
    with th.no_grad():
        expected = th.tanh(algo.impl.policy(th.as_tensor(obs)).mu).numpy()
    assert np.allclose(mean, expected) and np.array_equal(mean, agent.predict(obs, mode="deterministic")[0])
    sampled, _ = agent.predict(obs, mode="stochastic")
    assert sampled.shape == (16, 1) and not np.allclose(sampled, mean)
    assert agent.predict(obs)[0].shape == (16, 1)  # its own predict (CWP)
    with pytest.raises(ValueError, match="acts in one of the modes"):
        agent.predict(obs, mode="cwp")


def test_d3rlpy_standardized_crr_scales_observations_by_the_dataset(pendulum_dataset):
    pytest.importorskip("d3rlpy")

    from benchmarks import d3rlpy_baselines
    from sb3_crr.datasets import load_dataset

    dataset = load_dataset(pendulum_dataset)
    algo = d3rlpy_baselines.make_algo("d3rlpy_crr_standardized", batch_size=8, net_arch=(8,))
    assert d3rlpy_baselines.make_algo("d3rlpy_crr", batch_size=8, net_arch=(8,)).observation_scaler is None
    import d3rlpy

    algo.fit(
        d3rlpy_baselines.to_mdp_dataset(dataset),
        n_steps=2,
        n_steps_per_epoch=2,
        show_progress=False,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),  # no d3rlpy_logs/ folder in the working directory
    )
    scaler = algo.observation_scaler  # fitted on the dataset's observations (d3rlpy's own selection of them)
    assert np.allclose(scaler.mean, dataset.observations.mean(axis=0), atol=0.02)
    assert np.allclose(scaler.std, dataset.observations.std(axis=0), atol=0.02)


def test_a_budget_that_would_score_nothing_is_refused_in_one_line(tmp_path):
    argv = ["run", "--tasks", "cartpole-swingup", "--agents", "crr_binary_max", "--steps", "200", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"--scored-at \[5000, 10000, 20000, 50000\]: none is reached in --steps 200"):
        learning_curves.main([*argv, "--snapshot-interval", "100"])
    with pytest.raises(SystemExit, match="--scored-at \\[150\\]: each must be a snapshot, a multiple of 100"):
        learning_curves.main([*argv, "--snapshot-interval", "100", "--scored-at", "150"])
    with pytest.raises(SystemExit, match="--snapshot-interval 0: must be >= 1"):
        learning_curves.main([*argv, "--snapshot-interval", "0"])
    assert learning_curves.main(["report", "--out", str(tmp_path)]) == 1  # no rows yet: said, not a traceback
