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


@pytest.mark.parametrize("precision_name", ["fp32", "bf16"])
def test_the_products_alone_are_those_of_the_step_and_run(precision_name: str, monkeypatch) -> None:
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)  # bf16 runs emulated where units lack: tiny
    dataset = speed.make_dataset(n_episodes=2, length=20)
    model = speed.make_crr(dataset, 8, th.device("cpu"), speed.LIKE_FOR_LIKE, precision=precision_name)
    products = speed.step_products(model, 8)
    # the forward products of the step (critic on the data, on the m samples, the target critic, the actor and the
    # target actor) and the backward ones: dozens
    assert len(products) >= 20
    batched_rows = {tensors[1].shape[0] for function, tensors in products if function is th.addmm}
    assert 8 in batched_rows and 8 * speed.N_SAMPLES in batched_rows  # the batch, and the m samples in one call
    dtype = th.bfloat16 if precision_name == "bf16" else th.float32  # autocast: every product in bfloat16
    assert all(tensor.dtype == dtype for _, tensors in products for tensor in tensors)
    speed.products_runner(dataset, 8, th.device("cpu"), precision_name)(2)
