"""benchmarks/speed.py times only the precisions the hardware has units for, and says which it left out."""

import pytest
import torch as th

from benchmarks import speed
from sb3_crr import precision


@pytest.fixture(params=[True, False], ids=["bf16 units", "no bf16 units"])
def bf16_units(request, monkeypatch) -> bool:
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: request.param)
    return request.param


def test_rows_of_a_precision_the_cpu_lacks_are_left_out_and_named(bf16_units: bool) -> None:
    dataset = speed.make_dataset(n_episodes=2, length=20)
    options = speed.SpeedOptions(runs=[1, 2], no_d3rlpy=True)
    configs = speed.make_configs(dataset, 8, th.device("cpu"), options)
    precisions = {config.precision for config in configs}
    skipped = speed.skipped_precisions(th.device("cpu"))
    if bf16_units:
        assert precisions == {"fp32", "bf16", "bf16-matmul"} and skipped == {}
    else:
        assert precisions == {"fp32"}
        assert set(skipped) == {"bf16", "bf16-matmul"} and all("no bfloat16 matrix units" in r for r in skipped.values())
    rates = {config.label: [10.0] for config in configs}
    targets = speed.format_targets({8: (configs, rates)})
    bf16_row = next(line for line in targets.splitlines() if line.startswith("| paper networks bf16 / fp32"))
    assert ("not run" in bf16_row) != bf16_units
    like_for_like = next(line for line in targets.splitlines() if line.startswith("| like-for-like sb3_crr"))
    assert "not run" in like_for_like  # d3rlpy was not run: no ratio to it
