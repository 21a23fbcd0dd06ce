"""benchmarks/acting.py: the names of saved models and CWP's selectivity among its candidates."""

import pathlib

import numpy as np
import pytest
from conftest import TINY

from benchmarks import acting
from sb3_crr import CRR


def test_saved_model_names_give_run_task_and_seed() -> None:
    name = pathlib.Path("crr_binary_max-walker-walk-seed3.zip")
    assert acting.parse_model_name(name) == ("crr_binary_max", "walker-walk", 3)
    with pytest.raises(ValueError, match="seed<seed>.zip"):
        acting.parse_model_name(pathlib.Path("walker-walk.zip"))
    assert acting.parse_model_name(pathlib.Path("crr_binary_max-rodent-run-gaps-seed0.zip"))[:2] == (
        "crr_binary_max",
        "rodent-run-gaps",
    )  # task names may hold more dashes


def test_a_models_folder_without_models_is_a_one_line_error(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        acting.main(["run", "--models", str(tmp_path), "--out", str(tmp_path / "out")])
    assert "no saved models (*.zip) there" in capsys.readouterr().err


def test_cwp_chooses_uniformly_at_a_high_temperature_and_greedily_at_a_low_one(env, dataset) -> None:
    model = CRR("MlpPolicy", env, dataset=dataset, batch_size=32, seed=0, policy_kwargs=dict(TINY))
    model.learn(20)
    m = model.policy.n_action_samples
    hot, cold = acting.cwp_selectivity(model, dataset.observations[:200], betas=[1e6, 1e-6])
    assert hot["cwp_beta"] == 1e6 and cold["cwp_beta"] == 1e-6
    assert hot["max_probability"] == pytest.approx(1 / m, abs=1e-4)
    assert hot["entropy"] == pytest.approx(np.log(m), abs=1e-4) and hot["uniform_entropy"] == pytest.approx(np.log(m))
    # greedy: all probability on the best candidate (shared only with candidates of the same component)
    assert cold["max_probability"] > 0.5 and cold["entropy"] < hot["entropy"] - 0.5
    assert hot["q_spread"] == cold["q_spread"] > 0


def test_the_selectivity_table_has_a_row_per_task_and_temperature() -> None:
    rows = [
        dict(run="crr", task="t-a", seed=seed, cwp_beta=beta, max_probability=0.3, entropy=1.3, uniform_entropy=1.386,
             q_spread=0.1, q_mean=30.0)
        for seed in (0, 1)
        for beta in (1.0, 0.1)
    ]  # fmt: skip
    table = acting.format_selectivity(rows)
    assert "| t-a | 2 | 1 | 0.300 ± 0.000 |" in table and "| t-a | 2 | 0.1 |" in table
