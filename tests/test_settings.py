"""Every setting out of its range is refused, naming it: when built, when loaded with it, and at learn after a change."""

import numpy as np
import pytest
import torch as th
from conftest import TINY

from sb3_crr import ABM, BCQ, CRR, D4PG

SMALL = dict(batch_size=16, seed=0)
ALGORITHMS = {
    CRR: dict(policy_kwargs=TINY),
    D4PG: dict(policy_kwargs=TINY),
    BCQ: dict(policy_kwargs=dict(net_arch=[32, 32], n_acting_samples=4)),
    ABM: dict(policy_kwargs=TINY),
}
#: (keyword, bad value, what the message says), for every algorithm
COMMON = [
    ("batch_size", 0, "batch_size must be a whole number >= 1, got 0"),
    ("batch_size", 2.5, "batch_size must be a whole number >= 1, got 2.5"),
    ("target_update_interval", 0, "target_update_interval must be a whole number >= 1"),
    ("tau", 0.0, r"tau must be in \(0, 1\], got 0.0"),
    ("gamma", 1.5, r"gamma must be in \[0, 1\], got 1.5"),
    ("learning_rate", -1e-3, "learning_rate must be a finite number >= 0"),
    ("max_grad_norm", -1.0, r"max_grad_norm must be a finite number > 0 \(or None for no clipping\), got -1.0"),
    ("max_grad_norm", 0.0, "max_grad_norm must be a finite number > 0"),
    ("reward_scale", float("nan"), "reward_scale must be a finite number > 0, got nan"),
]
#: ... and each algorithm's own
OWN = {
    CRR: [
        ("beta", float("nan"), "beta must be a finite number > 0, got nan"),
        ("beta", -1.0, "beta must be a finite number > 0"),
        ("cwp_beta", 0.0, "cwp_beta must be a finite number > 0"),
        ("n_action_samples", 2.5, "n_action_samples must be a whole number >= 1, got 2.5"),
        ("n_target_samples", 0, "n_target_samples must be a whole number >= 1"),
        ("k_step", 2.5, "k_step must be a whole number >= 1, got 2.5"),
        ("n_step", 1.5, "n_step must be a whole number >= 1 .*got 1.5"),
    ],
    D4PG: [("n_step", 1.5, "n_step must be a whole number >= 1, got 1.5"), ("dqda_clipping", -1.0, "dqda_clipping must be")],
    BCQ: [("lmbda", 1.5, r"lmbda must be in \[0, 1\]"), ("kl_weight", -1.0, "kl_weight must be a finite number >= 0")],
    ABM: [
        ("epsilon", 0.0, r"epsilon must be a finite number > 0 \(a KL bound\)"),
        ("n_action_samples", 0, "n_action_samples must be a whole number >= 1"),
    ],
}
CASES = [(algorithm, *case) for algorithm in ALGORITHMS for case in COMMON + OWN[algorithm]]


def build(algorithm, env, dataset, **kwargs):
    return algorithm("MlpPolicy", env, dataset=dataset, **{**SMALL, **ALGORITHMS[algorithm], **kwargs})


@pytest.mark.parametrize("algorithm,name,value,message", CASES, ids=[f"{a.__name__}-{n}-{v}" for a, n, v, _ in CASES])
def test_a_bad_setting_is_refused_when_built(env, dataset, algorithm, name, value, message):
    with pytest.raises(ValueError, match=message):
        build(algorithm, env, dataset, **{name: value})


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_a_bad_setting_given_to_load_or_set_later_is_refused_before_any_step(env, dataset, algorithm, tmp_path):
    model = build(algorithm, env, dataset)
    model.save(tmp_path / "model")
    for name, value, message in COMMON:
        with pytest.raises(ValueError, match=message):
            algorithm.load(tmp_path / "model", dataset=dataset, **{name: value})
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.max_grad_norm = -1.0  # would turn every step into gradient ascent
    with pytest.raises(ValueError, match="max_grad_norm must be a finite number > 0"):
        model.learn(5)
    assert model.num_timesteps == 0
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


def test_the_policy_module_settings_are_refused_when_built(env, dataset):
    for policy_kwargs, message in (
        (dict(TINY, n_components=0), "n_components must be a whole number >= 1"),
        (dict(TINY, n_atoms=2.5), "n_atoms must be a whole number >= 1, got 2.5"),
        (dict(TINY, n_critics=0), "n_critics must be a whole number >= 1"),
    ):
        with pytest.raises(ValueError, match=message):
            CRR("MlpPolicy", env, dataset=dataset, policy_kwargs=policy_kwargs, **SMALL)
    with pytest.raises(ValueError, match=r"sequence_length must be a whole number >= 1 \(steps of a training window\)"):
        CRR("MlpLstmPolicy", env, dataset=dataset, policy_kwargs=TINY, sequence_length=2.5, **SMALL)


def test_cwp_settings_given_to_load_or_set_on_the_model_are_what_the_policy_acts_by(env, dataset, tmp_path):
    model = build(CRR, env, dataset, cwp_beta=0.5, n_action_samples=3)
    assert (model.cwp_beta, model.n_action_samples) == (0.5, 3) == (model.policy.cwp_beta, model.policy.n_action_samples)
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model", cwp_beta=0.01, n_action_samples=16)
    assert (loaded.policy.cwp_beta, loaded.policy.n_action_samples) == (0.01, 16)
    assert (loaded.cwp_beta, loaded.n_action_samples) == (0.01, 16)
    loaded.cwp_beta = 2.0
    assert loaded.policy.cwp_beta == 2.0
    loaded.save(tmp_path / "again")
    assert CRR.load(tmp_path / "again").policy.cwp_beta == 2.0  # saved with the model
    with pytest.raises(ValueError, match="cwp_beta must be a finite number > 0"):
        loaded.cwp_beta = -1.0
    with pytest.raises(ValueError, match="n_action_samples must be a whole number >= 1, got 0"):
        CRR.load(tmp_path / "model", n_action_samples=0)
    assert loaded.policy.cwp_beta == 2.0


def test_learn_takes_a_whole_number_of_steps_and_zero_runs_none(env, dataset):
    model = build(CRR, env, dataset)
    before = [p.detach().clone() for p in model.policy.parameters()]
    assert model.learn(0) is model and model.num_timesteps == 0
    assert model.learn(0, reset_num_timesteps=False).num_timesteps == 0
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    for bad in (-5, 2.5, float("nan"), True):
        with pytest.raises(ValueError, match="total_timesteps must be a whole number >= 0 .*the gradient steps to run"):
            model.learn(bad)
    assert model.learn(np.int64(3)).num_timesteps == 3
    assert model.learn(2e0).num_timesteps == 2  # SB3's learn(1e5): a float without a fraction is a whole number
    assert model.learn(np.float32(3), log_interval=2.0).num_timesteps == 3


def test_whole_numbers_given_as_floats_are_taken_as_ints(env, dataset):
    model = build(CRR, env, dataset, batch_size=16.0, target_update_interval=5.0, n_action_samples=3.0, k_step=2.0)
    assert [type(value) for value in (model.batch_size, model.target_update_interval, model.k_step)] == [int] * 3
    assert model.n_action_samples == model.policy.n_action_samples == 3 and isinstance(model.policy.n_action_samples, int)
    model.learn(6)


def test_a_file_that_trained_with_another_n_action_samples_than_it_acted_with_goes_on_with_the_training_one(
    env, dataset, tmp_path
):
    from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

    build(CRR, env, dataset).save(tmp_path / "model")
    data, params, variables = load_from_zip_file(tmp_path / "model.zip")
    data["n_action_samples"] = 8  # as an older file: the training's own attribute, set apart from the policy's 4
    save_to_zip_file(tmp_path / "old", data=data, params=params, pytorch_variables=variables)
    with pytest.warns(UserWarning, match="this file trained with n_action_samples=8 and acted with 4; both use 8 now"):
        old = CRR.load(tmp_path / "old", env=env)
    assert old.n_action_samples == old.policy.n_action_samples == 8 and "n_action_samples" not in old.__dict__


def test_a_bad_base_setting_is_refused_before_the_dataset_is_loaded(tmp_path):
    with pytest.raises(ValueError, match="batch_size must be a whole number >= 1, got 0"):  # not "no such file"
        CRR("MlpPolicy", None, dataset=tmp_path / "missing.npz", batch_size=0)


def test_recurrent_and_compile_settings_changed_on_a_built_model_are_refused_at_learn(env, dataset):
    recurrent = CRR("MlpLstmPolicy", env, dataset=dataset, batch_size=4, sequence_length=5, policy_kwargs=TINY)
    recurrent.n_step = 3
    with pytest.raises(ValueError, match="n_step=3: the n-step TD target is built for transitions"):
        recurrent.learn(1)
    recurrent.n_step, recurrent.compile_step = 1, True
    with pytest.raises(ValueError, match="compile_step is not supported with recurrent policies"):
        recurrent.learn(1)
    model = build(CRR, env, dataset)
    model.compile_step = "fastest"
    with pytest.raises(ValueError, match="compile_step must be True, False or a torch.compile mode"):
        model.learn(1)
