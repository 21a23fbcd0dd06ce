"""CRR must beat behaviour cloning where the data mixes good and bad actions (the paper's central claim), fast; and
where the task needs memory, only the recurrent policies (RCRR, RABM) solve it."""

import pytest
from conftest import ContextualBandit, mean_reward, mixed_quality_dataset
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.memory import CueThenAct, cue_dataset
from sb3_crr import ABM, CRR
from sb3_crr.evaluation import evaluate


@pytest.mark.parametrize("filter_, advantage", [("binary", "max"), ("binary", "mean"), ("exp", "mean")])
def test_crr_beats_behaviour_cloning_on_mixed_quality_data(filter_, advantage):
    dataset = mixed_quality_dataset()
    common = dict(
        dataset=dataset,
        batch_size=128,
        learning_rate=1e-3,
        seed=0,
        target_update_interval=10,
        policy_kwargs=dict(net_arch=[64, 64], n_components=1, n_atoms=21, v_min=-1.0, v_max=1.0),
    )
    bc = CRR("MlpPolicy", ContextualBandit(), filter="bc", **common).learn(1500)
    crr = CRR("MlpPolicy", ContextualBandit(), filter=filter_, advantage=advantage, **common).learn(1500)
    behaviour = float(dataset.rewards.mean())
    bc_score, crr_score = mean_reward(bc), mean_reward(crr)
    # the Gaussian BC policy averages the good and the random actions; CRR's filter keeps the good ones
    assert crr_score > bc_score + 0.05, (crr_score, bc_score)
    assert crr_score > behaviour + 0.1, (crr_score, behaviour)


@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")  # one reward per episode: values in [-1, 1]
def test_only_a_recurrent_policy_remembers_the_cue_and_rcrr_beats_recurrent_bc():
    """The cue-then-act task (benchmarks/memory.py): memory earns up to 1, no memory earns 0 whatever it does."""
    delay = 1
    dataset = cue_dataset(200, delay, seed=0)
    common = dict(dataset=dataset, batch_size=32, learning_rate=3e-3, target_update_interval=10, seed=0)
    policy_kwargs = dict(net_arch=[32], n_components=1, n_atoms=21, v_min=-1.0, v_max=1.0)
    windows = dict(
        sequence_length=delay + 1, sequence_period=delay + 1, policy_kwargs={**policy_kwargs, "lstm_hidden_size": 32}
    )
    scores = {}
    for name, policy, kwargs in [
        ("rcrr", "MlpLstmPolicy", dict(filter="binary", advantage="max", **windows)),
        ("rbc", "MlpLstmPolicy", dict(filter="bc", **windows)),
        ("crr", "MlpPolicy", dict(filter="binary", advantage="max", policy_kwargs=policy_kwargs)),
    ]:
        model = CRR(policy, CueThenAct(delay), **common, **kwargs).learn(300)
        scores[name] = evaluate(model, make_vec_env(lambda: CueThenAct(delay), n_envs=8, seed=1), n_episodes=64).mean
    assert scores["crr"] < 0.2, scores  # without memory the expected return is 0 for every action
    assert scores["rcrr"] > scores["crr"] + 0.5, scores
    assert scores["rcrr"] > scores["rbc"] + 0.25, scores  # BC averages the good and the random last actions


@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
def test_only_recurrent_abm_remembers_the_cue_and_beats_the_behaviour_data():
    """RABM on the cue-then-act task: the prior keeps the good last actions, MPO follows it, the LSTM holds the cue."""
    delay = 1
    dataset = cue_dataset(200, delay, seed=0)
    common = dict(dataset=dataset, batch_size=32, learning_rate=3e-3, target_update_interval=10, seed=0)
    policy_kwargs = dict(net_arch=[32], n_atoms=21, v_min=-1.0, v_max=1.0)
    windows = dict(
        sequence_length=delay + 1, sequence_period=delay + 1, policy_kwargs={**policy_kwargs, "lstm_hidden_size": 32}
    )
    scores = {}
    for name, policy, kwargs in [("rabm", "MlpLstmPolicy", windows), ("abm", "MlpPolicy", dict(policy_kwargs=policy_kwargs))]:
        model = ABM(policy, CueThenAct(delay), **common, **kwargs).learn(300)
        scores[name] = evaluate(model, make_vec_env(lambda: CueThenAct(delay), n_envs=8, seed=1), n_episodes=64).mean
    behaviour = float(dataset.rewards.sum()) / 200  # one reward per episode
    assert scores["abm"] < 0.2, scores  # without memory the expected return is 0 for every action
    assert scores["rabm"] > scores["abm"] + 0.5, scores
    assert scores["rabm"] > behaviour + 0.25, (scores, behaviour)
