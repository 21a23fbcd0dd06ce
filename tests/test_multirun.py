"""K models trained side by side (``train_many``) end as each would alone: parameters, optimiser state, counters."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import BoxEnv, make_dataset
from stable_baselines3.common.logger import configure

from sb3_crr import CRR, OfflineDataset, precision
from sb3_crr.divergence import DivergenceError
from sb3_crr.multirun import train_many

STEPS = 12
# bmm and mm sum in different orders; Adam divides by sqrt(v), so parameter differences stay near float epsilon x lr
TOLERANCE = dict(rtol=1e-4, atol=1e-6)
VARIANTS = [
    pytest.param(dict(policy_kwargs=dict(n_atoms=1, n_components=1), filter="exp", advantage="mean"), id="scalar-gaussian"),
    pytest.param(
        dict(
            policy_kwargs=dict(n_atoms=11, v_max=10.0, n_critics=2),
            max_grad_norm=0.5,
            filter="exp",
            advantage="max",
            n_target_samples=3,
        ),
        id="categorical-mixture-ensemble-clipped-target-samples",
    ),
    pytest.param(dict(filter="bc"), id="bc-without-critic"),
    pytest.param(dict(k_step=3, policy_kwargs=dict(n_atoms=1), normalize_observations=True), id="kstep-normalized"),
]


def make(seed, dataset, **kwargs):
    kwargs = dict(kwargs)
    policy_kwargs = dict(net_arch=[32, 32], **kwargs.pop("policy_kwargs", {}))
    model = CRR(
        "MlpPolicy",
        BoxEnv(obs_dim=3, action_dim=2),
        dataset=dataset,
        batch_size=32,
        learning_rate=1e-3,
        target_update_interval=5,
        seed=seed,
        policy_kwargs=policy_kwargs,
        **kwargs,
    )
    model.set_logger(configure(None, []))
    return model


def assert_same_model(alone, side_by_side):
    assert side_by_side.num_timesteps == alone.num_timesteps and side_by_side._n_updates == alone._n_updates
    for (name, p), q in zip(alone.policy.state_dict().items(), side_by_side.policy.state_dict().values()):
        th.testing.assert_close(q, p, **TOLERANCE, msg=lambda m, name=name: f"{name}: {m}")
    for owner in ("critic", "actor"):
        expected = getattr(alone, owner).optimizer.state_dict()["state"]
        got = getattr(side_by_side, owner).optimizer.state_dict()["state"]
        assert expected.keys() == got.keys()
        for key in expected:
            for field in expected[key]:
                th.testing.assert_close(got[key][field], expected[key][field], **TOLERANCE)


@pytest.mark.filterwarnings("ignore:rewards.*outside the critic's support")
@pytest.mark.parametrize("kwargs", VARIANTS)
def test_models_trained_side_by_side_equal_models_trained_alone(kwargs):
    dataset = make_dataset(obs_dim=3, action_dim=2)
    alone = [make(seed, dataset, **kwargs).learn(STEPS) for seed in range(3)]
    side_by_side = train_many([make(seed, dataset, **kwargs) for seed in range(3)], STEPS)
    for a, b in zip(alone, side_by_side):
        assert_same_model(a, b)
    moved = (alone[0].policy.actor.means.weight - make(0, dataset, **kwargs).policy.actor.means.weight).abs().max()
    assert moved > 1e-4  # training changed the parameters: the comparison is not vacuous
    assert not th.equal(side_by_side[0].policy.actor.means.weight, side_by_side[1].policy.actor.means.weight)


class DiscreteEnv(gym.Env):
    """The spaces of a 4-action task (offline training never steps it)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(4)


def discrete_dataset(n=200, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (2 * n, 3)).astype(np.float32)  # one-step episodes: each with its final observation
    actions = rng.integers(0, 4, n)
    return OfflineDataset(obs, actions, rng.random(n).astype(np.float32), np.ones(n, bool), np.zeros(n, bool))


@pytest.mark.parametrize("filter_", ["binary", "bc"])
def test_discrete_models_trained_side_by_side_equal_models_trained_alone(filter_):
    dataset = discrete_dataset()

    def discrete(seed):
        model = CRR(
            "MlpPolicy",
            DiscreteEnv(),
            dataset=dataset,
            batch_size=32,
            filter=filter_,
            seed=seed,
            target_update_interval=5,
            policy_kwargs=dict(net_arch=[32, 32], n_atoms=11, v_max=2.0),
        )
        model.set_logger(configure(None, []))
        return model

    alone = [discrete(seed).learn(STEPS) for seed in range(2)]
    for a, b in zip(alone, train_many([discrete(seed) for seed in range(2)], STEPS)):
        assert_same_model(a, b)


def test_different_presets_and_datasets_are_trained_in_groups_each_as_alone():
    datasets = [make_dataset(obs_dim=3, action_dim=2, seed=s) for s in range(2)]
    configs = [
        dict(filter="exp", advantage="mean"),
        dict(filter="binary", advantage="max"),
        dict(filter="exp", advantage="mean"),
    ]
    specs = [(seed, datasets[seed % 2], config) for seed, config in enumerate(configs)]
    alone = [make(seed, data, policy_kwargs=dict(n_atoms=1), **config).learn(STEPS) for seed, data, config in specs]
    side_by_side = train_many(
        [make(seed, data, policy_kwargs=dict(n_atoms=1), **config) for seed, data, config in specs], STEPS
    )
    for a, b in zip(alone, side_by_side):
        assert_same_model(a, b)


def test_training_continues_from_each_models_optimiser_state():
    dataset = make_dataset(obs_dim=3, action_dim=2)
    alone = [make(seed, dataset).learn(STEPS) for seed in range(2)]
    for model in alone:
        model.learn(STEPS, reset_num_timesteps=False)
    side_by_side = [make(seed, dataset).learn(STEPS) for seed in range(2)]
    train_many(side_by_side, STEPS, reset_num_timesteps=False)
    for a, b in zip(alone, side_by_side):
        assert_same_model(a, b)


def test_models_trained_side_by_side_save_load_and_act_alone(tmp_path):
    dataset = make_dataset(obs_dim=3, action_dim=2)
    models = train_many([make(seed, dataset) for seed in range(2)], STEPS)
    obs = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    for index, model in enumerate(models):
        model.save(tmp_path / f"model{index}.zip")
        loaded = CRR.load(tmp_path / f"model{index}.zip")
        np.testing.assert_allclose(loaded.predict(obs, mode="deterministic")[0], model.predict(obs, mode="deterministic")[0])
        assert loaded.num_timesteps == STEPS


def test_a_models_random_stream_is_its_own():
    """Minibatches and policy draws come from the model's seed alone, whatever else uses torch's global RNG."""
    dataset = make_dataset(obs_dim=3, action_dim=2)
    first = make(0, dataset)
    second = make(0, dataset)
    first.learn(5)
    th.manual_seed(1234)
    th.rand(7)
    second.learn(5)
    for p, q in zip(first.policy.parameters(), second.policy.parameters()):
        assert th.equal(p, q)


def test_a_model_that_diverges_side_by_side_raises_its_divergence_error():
    dataset = make_dataset(obs_dim=3, action_dim=2)
    scalar = dict(policy_kwargs=dict(n_atoms=1))  # a NaN reward breaks a categorical projection's indices outright
    healthy, diverging = make(0, dataset, **scalar), make(1, dataset, **scalar)
    diverging.replay_buffer.rewards[:] = float("nan")
    with pytest.raises(DivergenceError, match="gradient step 1: non-finite.*critic_loss=nan"):
        train_many([healthy, diverging], 6, log_interval=3)
    with pytest.raises(ValueError, match="on_nonfinite='skip' skips a minibatch per model"):
        train_many([make(0, dataset, on_nonfinite="skip")], 1)


def test_train_many_refuses_fp16_and_models_without_data():
    dataset = make_dataset(obs_dim=3, action_dim=2)
    with pytest.warns(UserWarning, match="fp16 is for CUDA"):
        half = make(0, dataset, precision="fp16")
    with pytest.raises(ValueError, match="fp16's gradient scaler would skip a step for all models"):
        train_many([half], 1)
    model = make(0, dataset)
    model.replay_buffer = None
    with pytest.raises(ValueError, match="has no dataset to learn from"):
        train_many([model], 1)
    # a setting changed since the model was built is checked as learn checks it; and the step count is a count
    model = make(0, dataset)
    model.max_grad_norm = -1.0
    with pytest.raises(ValueError, match="max_grad_norm must be a finite number > 0"):
        train_many([make(1, dataset), model], 1)
    with pytest.raises(ValueError, match="total_timesteps must be a whole number >= 0"):
        train_many([make(1, dataset)], 2.5)
    assert train_many([make(1, dataset)], 0)[0].num_timesteps == 0


@pytest.mark.skipif(not precision.cpu_has_bf16_units(), reason="this CPU has no bfloat16 matrix units")
def test_bf16_models_side_by_side_run_their_layers_in_bfloat16_as_alone():
    """Stacked layers are one fused product whose output has the dtype of a single model's layer under autocast."""
    dataset = make_dataset(obs_dim=3, action_dim=2)
    models = [make(seed, dataset, precision="bf16") for seed in range(2)]
    dtypes = []
    hook = models[0].policy.actor.body.net[0].register_forward_hook(lambda module, args, out: dtypes.append(out.dtype))
    train_many(models, 2)
    hook.remove()
    assert dtypes == [th.bfloat16, th.bfloat16]
    assert type(models[0].policy.actor.body.net[0]).forward is th.nn.Linear.forward  # the layers are plain again
    assert "forward" not in vars(models[0].policy.actor.body.net[0])


def test_recurrent_models_are_a_clear_error_naming_learn():
    from tests.test_recurrent import tiny as recurrent

    with pytest.raises(ValueError, match=r"train_many: a recurrent CRR trains on windows .* use learn\(\)"):
        train_many([recurrent(), recurrent()], 2)
