"""BC (``filter="bc"``) trains only its actor, unless its acting mode ranks actions with the critic (CWP)."""

import numpy as np
import pytest
import torch as th
from conftest import TINY
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_crr import CRR


def make(env, dataset, **kwargs):
    return CRR("MlpPolicy", env, dataset=dataset, filter="bc", batch_size=32, seed=0, policy_kwargs=dict(TINY), **kwargs)


def test_bc_leaves_the_critic_untrained_and_trains_the_actor(env, dataset):
    model = make(env, dataset)
    critic_before = [p.clone() for p in model.critic.parameters()]
    actor_before = [p.clone() for p in model.actor.parameters()]
    model.learn(10)
    assert not model.trains_critic
    assert all(th.equal(p, q) for p, q in zip(model.critic.parameters(), critic_before))
    assert any(not th.equal(p, q) for p, q in zip(model.actor.parameters(), actor_before))


def test_bc_acting_by_cwp_trains_the_critic(env, dataset):
    model = make(env, dataset, acting_mode="cwp")
    critic_before = [p.clone() for p in model.critic.parameters()]
    model.learn(10)
    assert model.trains_critic
    assert any(not th.equal(p, q) for p, q in zip(model.critic.parameters(), critic_before))


def test_bc_actor_step_is_the_same_with_and_without_the_critic(env, dataset):
    without, with_critic = make(env, dataset), make(env, dataset, acting_mode="cwp")
    indices = th.arange(0, 200, 3)
    without._train_on(indices)
    with_critic._train_on(indices)
    for p, q in zip(without.actor.parameters(), with_critic.actor.parameters()):
        th.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)


def test_cwp_on_a_bc_model_that_skipped_its_critic_is_a_clear_error(env, dataset):
    model = make(env, dataset).learn(3)
    obs = np.zeros((2, 3), np.float32)
    model.predict(obs, deterministic=True)  # the deterministic mode needs no critic
    with pytest.raises(ValueError, match=r"acting mode 'cwp' ranks actions with the critic, but this BC model skipped"):
        model.predict(obs, mode="cwp")
    model.acting_mode = "cwp"
    with pytest.raises(ValueError, match="skipped the critic for 3 gradient steps"):
        model.predict(obs, deterministic=True)


def test_a_loaded_bc_model_still_refuses_cwp_with_its_untrained_critic(env, dataset, tmp_path):
    make(env, dataset).learn(3).save(tmp_path / "bc.zip")
    loaded = CRR.load(tmp_path / "bc.zip")
    with pytest.raises(ValueError, match="skipped the critic for 3 gradient steps"):
        loaded.predict(np.zeros((2, 3), np.float32), mode="cwp")


def test_bc_without_critic_logs_no_critic_statistics(env, dataset):
    logged = {}

    class Keep(KVWriter):
        def write(self, key_values, key_excluded, step=0):
            logged.update(key_values)

        def close(self):
            pass

    model = make(env, dataset)
    model.set_logger(Logger(None, [Keep()]))
    model.learn(4, log_interval=2)
    assert "train/actor_loss" in logged and "train/policy_log_std" in logged
    assert not {"train/critic_loss", "train/q_mean", "train/advantage_mean"} & set(logged)


def test_a_bc_model_trained_on_with_cwp_trains_its_critic_and_then_acts_by_it(env, dataset):
    model = make(env, dataset).learn(3)
    obs = np.zeros((2, 3), np.float32)
    model.acting_mode = "cwp"  # BC now trains the critic too
    model.learn(5, reset_num_timesteps=False)
    model.predict(obs, deterministic=True)  # the critic has trained since: CWP acts
    model.acting_mode = "deterministic"
    model.learn(2, reset_num_timesteps=False)  # the critic skips these two: it no longer values the policy
    with pytest.raises(ValueError, match="skipped the critic for 2 gradient steps, its last"):
        model.predict(obs, mode="cwp")


def test_the_dataset_metrics_refuse_a_bc_model_whose_critic_skipped_its_steps(env, dataset):
    from sb3_crr.ope import dataset_metrics

    with pytest.raises(ValueError, match="the dataset metrics value the policy with the critic, but this BC model"):
        dataset_metrics(make(env, dataset).learn(3), dataset)
    assert set(dataset_metrics(make(env, dataset, acting_mode="cwp").learn(3), dataset)) >= {"td_error"}
