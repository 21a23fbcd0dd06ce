import os
import warnings

import numpy as np
import pytest
import torch as th
from conftest import TINY, BoxEnv, make_dataset
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure

from sb3_crr import CRR
from sb3_crr.datasets import DatasetError


def tiny(env, dataset, **kwargs):
    policy_kwargs = {**TINY, **kwargs.pop("policy_kwargs", {})}
    return CRR("MlpPolicy", env, dataset=dataset, batch_size=32, seed=0, policy_kwargs=policy_kwargs, **kwargs)


def test_learn_never_steps_the_env_and_counts_gradient_steps(env, dataset):
    model = tiny(env, dataset).learn(50)
    assert env.n_steps == 0
    assert model.num_timesteps == 50 and model._n_updates == 50


@pytest.mark.parametrize("filter_", ["exp", "binary", "bc"])
@pytest.mark.parametrize("advantage", ["mean", "max"])
@pytest.mark.parametrize("critic", [dict(n_atoms=21, v_min=0.0, v_max=100.0), dict(n_atoms=1), dict(n_atoms=11, n_critics=2)])
def test_every_variant_trains_without_nan(env, dataset, filter_, advantage, critic):
    model = tiny(env, dataset, filter=filter_, advantage=advantage, policy_kwargs=critic).learn(30)
    for param in model.policy.parameters():
        assert th.isfinite(param).all()
    assert np.isfinite(model.predict(env.observation_space.sample())[0]).all()


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(k_step=5),
        dict(acting_mode="cwp"),
        dict(max_grad_norm=40.0, tau=0.5),
        dict(normalize_observations=True, reward_scale=0.1),
        dict(policy_kwargs=dict(n_components=1)),
    ],
)
def test_options_train_without_nan(env, dataset, kwargs):
    model = tiny(env, dataset, **kwargs).learn(30)
    for param in model.policy.parameters():
        assert th.isfinite(param).all()


def test_flat_observations_are_normalised_by_default_and_raw_on_request(env, dataset, tmp_path):
    model = tiny(env, dataset)
    assert model.normalize_observations is True and model.policy.observation_statistics_set()
    mean = dataset.observations.mean(axis=0)
    actor_normalizer = model.policy.actor.normalizer
    assert np.allclose(actor_normalizer.mean.cpu().numpy(), mean, atol=1e-5)
    raw = tiny(env, dataset, normalize_observations=False)
    assert raw.normalize_observations is False and not raw.policy.observation_statistics_set()
    raw.save(tmp_path / "raw")
    assert CRR.load(tmp_path / "raw").normalize_observations is False  # a saved setting is kept on load
    assert tiny(env, dataset, filter="bc").normalize_observations is False  # BC keeps raw observations by default
    assert tiny(env, dataset, filter="bc", normalize_observations=True).policy.observation_statistics_set()


def test_critic_loss_falls(env):
    dataset = make_dataset(n_episodes=2, length=64)
    model = tiny(env, dataset, learning_rate=3e-3, policy_kwargs=dict(n_atoms=1))
    indices = th.arange(64)
    before = model._train_on(indices)[0].item()
    for _ in range(200):
        model._train_on(indices)
    assert model._train_on(indices)[0].item() < 0.3 * before


def test_logger_records_train_metrics(env, dataset, tmp_path):
    model = tiny(env, dataset)
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    model.learn(20, log_interval=10)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for name in ("train/critic_loss", "train/actor_loss", "train/q_mean", "train/weight_mean", "train/weight_nonzero"):
        assert name in header
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(tmp_path))


def test_eval_and_checkpoint_callbacks_run_inside_learn(env, dataset, tmp_path):
    model = tiny(env, dataset)
    eval_callback = EvalCallback(
        BoxEnv(), eval_freq=10, n_eval_episodes=2, log_path=str(tmp_path), best_model_save_path=str(tmp_path)
    )
    checkpoint = CheckpointCallback(save_freq=15, save_path=str(tmp_path / "ckpt"), name_prefix="crr")
    model.learn(30, callback=[eval_callback, checkpoint], progress_bar=True)
    results = np.load(tmp_path / "evaluations.npz")
    assert list(results["timesteps"]) == [10, 20, 30]
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["crr_15_steps.zip", "crr_30_steps.zip"]


def test_save_load_gives_identical_predictions(env, dataset, tmp_path):
    model = tiny(env, dataset, normalize_observations=True).learn(20)
    obs = np.stack([env.observation_space.sample() for _ in range(8)])
    action, _ = model.predict(obs, mode="deterministic")  # a fixed action (the default cwp draws)
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model", env=None)
    assert loaded.replay_buffer is None  # loading for prediction allocates no dataset
    assert np.array_equal(loaded.predict(obs, mode="deterministic")[0], action)
    assert loaded.filter == model.filter and loaded.policy.critic.n_atoms == 21
    with pytest.raises(ValueError, match="dataset"):
        loaded.learn(1)
    loaded.set_env(BoxEnv())
    loaded.set_dataset(dataset)
    loaded.learn(5)
    again = CRR.load(tmp_path / "model", env=BoxEnv(), dataset=dataset)
    again.learn(5, reset_num_timesteps=False)
    assert again.num_timesteps == 25


def test_critic_layer_norm_is_in_the_critic_only_and_survives_save_load(env, dataset, tmp_path):
    model = tiny(env, dataset, policy_kwargs=dict(critic_layer_norm=True)).learn(20)
    critic_norms = [m for m in model.policy.critic.modules() if isinstance(m, th.nn.LayerNorm)]
    assert len(critic_norms) == 1 and not any(isinstance(m, th.nn.LayerNorm) for m in model.policy.actor.modules())
    for param in model.policy.parameters():
        assert th.isfinite(param).all()
    model.save(tmp_path / "model")
    loaded = CRR.load(tmp_path / "model")
    assert any(isinstance(m, th.nn.LayerNorm) for m in loaded.policy.critic_target.modules())
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    assert np.array_equal(loaded.predict(obs, mode="deterministic")[0], model.predict(obs, mode="deterministic")[0])
    with pytest.raises(ValueError, match="critic_layer_norm"):
        tiny(env, dataset, policy_kwargs=dict(net_arch="paper", critic_layer_norm=True))


def critic_has_layer_norm(model):
    return any(isinstance(m, th.nn.LayerNorm) for m in model.policy.critic.modules())


def test_the_critic_has_a_layer_norm_torso_by_default_for_box_actions_with_a_feed_forward_mlp_critic(env, dataset):
    from test_discrete import DiscreteBandit, mostly_wrong_dataset

    model = tiny(env, dataset)
    assert model.policy_kwargs["critic_layer_norm"] is True and critic_has_layer_norm(model)
    assert critic_has_layer_norm(tiny(None, dataset))  # the action space from the dataset alone
    assert not critic_has_layer_norm(tiny(env, dataset, policy_kwargs=dict(critic_layer_norm=False)))
    for paper in ("paper", dict(pi=[8], qf="paper")):  # the paper's critic network has its own LayerNorm
        assert "critic_layer_norm" not in tiny(env, dataset, policy_kwargs=dict(net_arch=paper)).policy_kwargs
    recurrent = CRR("MlpLstmPolicy", env, dataset=dataset, policy_kwargs=dict(net_arch=[8], lstm_hidden_size=8))
    assert "critic_layer_norm" not in recurrent.policy_kwargs
    discrete = CRR("MlpPolicy", DiscreteBandit(), dataset=mostly_wrong_dataset(64))
    assert "critic_layer_norm" not in discrete.policy_kwargs
    with pytest.raises(ValueError, match="Discrete actions.*drop critic_layer_norm"):
        CRR("MlpPolicy", DiscreteBandit(), dataset=mostly_wrong_dataset(64), policy_kwargs=dict(critic_layer_norm=False))
    caller_kwargs = dict(TINY)
    CRR("MlpPolicy", env, dataset=dataset, policy_kwargs=caller_kwargs)
    assert caller_kwargs == TINY  # the caller's dict stays as given


def test_a_model_saved_without_critic_layer_norm_loads_a_plain_critic_and_the_default_survives_save_load(
    env, dataset, tmp_path
):
    from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

    plain = tiny(env, dataset, policy_kwargs=dict(critic_layer_norm=False)).learn(5)
    plain.save(tmp_path / "model")
    data, params, variables = load_from_zip_file(tmp_path / "model.zip")
    del data["policy_kwargs"]["critic_layer_norm"]  # as a model saved before the LayerNorm torso was the default
    save_to_zip_file(tmp_path / "old", data=data, params=params, pytorch_variables=variables)
    old = CRR.load(tmp_path / "old", env=env, dataset=dataset)
    assert not critic_has_layer_norm(old)
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    assert np.array_equal(old.predict(obs, mode="deterministic")[0], plain.predict(obs, mode="deterministic")[0])
    tiny(env, dataset).learn(5).save(tmp_path / "default")
    assert critic_has_layer_norm(CRR.load(tmp_path / "default", env=env, dataset=dataset))


def test_same_seed_gives_identical_parameters(env, dataset):
    first = tiny(env, dataset).learn(40)
    second = tiny(BoxEnv(), dataset).learn(40)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values()):
        assert th.equal(a, b)
    third = CRR("MlpPolicy", BoxEnv(), dataset=dataset, batch_size=32, seed=1, policy_kwargs=TINY).learn(40)
    assert not th.equal(first.policy.actor.means.weight, third.policy.actor.means.weight)


def test_stochastic_predict_samples_within_bounds(env, dataset):
    model = tiny(env, dataset)
    obs = np.stack([env.observation_space.sample() for _ in range(256)])
    actions, _ = model.predict(obs, deterministic=False)
    assert actions.min() >= -1 and actions.max() <= 1 and len(np.unique(actions)) > 100


def test_dataset_that_does_not_fit_the_env_is_rejected(dataset):
    with pytest.raises(DatasetError, match="observations"):
        CRR("MlpPolicy", BoxEnv(obs_dim=4), dataset=dataset)


def test_missing_dataset_error_says_how_to_pass_one():
    with pytest.raises(ValueError, match="dataset="):
        CRR("MlpPolicy", BoxEnv())


def test_without_an_env_crr_builds_the_one_the_dataset_names():
    from sb3_crr.datasets import load_embedded

    model = CRR("MlpPolicy", dataset=load_embedded("dm_control/cartpole-swingup-v0"), batch_size=8, policy_kwargs=TINY)
    assert model.env.get_attr("spec")[0].id == "dm_control/cartpole-swingup-v0"
    assert model.observation_space.shape == (5,)


def test_bad_keywords_are_rejected(env, dataset):
    for kwargs in (dict(filter="softmax"), dict(advantage="median"), dict(tau=0.0), dict(k_step=0)):
        with pytest.raises(ValueError):
            CRR("MlpPolicy", env, dataset=dataset, **kwargs)
    with pytest.raises(ValueError, match=r"max_weight must be a number > 0 \(the exp filter's clip of exp\(A/beta\)\)"):
        CRR("MlpPolicy", env, dataset=dataset, filter="exp", max_weight=0.0)
    model = tiny(env, dataset)
    for bad in (0, -5, 2.5):
        with pytest.raises(ValueError, match="log_interval must be a number of gradient steps >= 1, or None"):
            model.learn(2, log_interval=bad)
    model.learn(2, log_interval=None)


def test_acting_settings_in_policy_kwargs_are_an_error_naming_crrs_keyword_and_the_callers_dict_is_kept(env, dataset):
    with pytest.raises(ValueError, match=r"\['cwp_beta'\] are CRR's own keywords .* CRR\(\.\.\., cwp_beta=\.\.\.\)"):
        CRR("MlpPolicy", env, dataset=dataset, policy_kwargs=dict(TINY, cwp_beta=0.1))
    shared = dict(TINY)
    first = CRR("MlpPolicy", env, dataset=dataset, batch_size=16, policy_kwargs=shared, cwp_beta=0.5)
    second = CRR("MlpPolicy", env, dataset=dataset, batch_size=16, policy_kwargs=shared)  # the same dict builds another
    assert shared == TINY and first.policy.cwp_beta == 0.5 and second.policy.cwp_beta == 1.0


def test_rewards_beyond_the_critic_support_warn_with_a_support_that_fits(env, dataset):
    with pytest.warns(UserWarning, match="v_max="):
        tiny(env, dataset, policy_kwargs=dict(v_min=0.0, v_max=10.0))  # rewards up to 1 with gamma 0.99 need v_max >= 100
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tiny(env, dataset, reward_scale=0.1, policy_kwargs=dict(v_min=0.0, v_max=10.0))
        tiny(env, dataset, policy_kwargs=dict(n_atoms=1))


def test_the_critic_support_is_the_papers_where_it_holds_the_rewards_values_and_sized_to_them_elsewhere(env, tmp_path):
    dataset = make_dataset(terminal_every=10)  # truncated episodes: the horizon factor is 1 / (1 - gamma)
    assert 0.0 <= dataset.rewards.min() and dataset.rewards.max() <= 1.0
    assert tiny(env, dataset).policy.critic.support[[0, -1]].tolist() == [0.0, 100.0]  # the paper's holds them
    dataset.rewards[:] = dataset.rewards * 0.4 - 0.1  # in [-0.1, 0.3]: values below the paper's 0
    r_min, r_max = float(dataset.rewards.min()), float(dataset.rewards.max())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a support sized to the rewards needs no warning about them
        model = tiny(env, dataset, gamma=0.9, reward_scale=2.0)
    support = model.policy.critic.support.cpu().numpy()
    assert model.policy_kwargs["v_min"] == pytest.approx(2.0 * r_min / 0.1)
    assert model.policy_kwargs["v_max"] == pytest.approx(2.0 * r_max / 0.1)
    assert support[0] == pytest.approx(2.0 * r_min / 0.1) and support[-1] == pytest.approx(2.0 * r_max / 0.1)
    assert np.array_equal(model.policy.critic_target.support.cpu().numpy(), support)
    model.save(tmp_path / "sized")
    loaded = CRR.load(tmp_path / "sized")  # no dataset: the saved support, not the paper's
    assert (loaded.policy_kwargs["v_min"], loaded.policy_kwargs["v_max"]) == (
        model.policy_kwargs["v_min"],
        model.policy_kwargs["v_max"],
    )
    assert np.array_equal(loaded.policy.critic.support.cpu().numpy(), support)
    given = tiny(env, dataset, gamma=0.9, policy_kwargs=dict(v_max=50.0))  # what is given stays; the rest is sized
    assert given.policy.critic.support[-1].item() == 50.0
    assert given.policy.critic.support[0].item() == pytest.approx(r_min / 0.1)
    dataset.rewards[:] = dataset.rewards + 1.1  # in [1, 1.4]: values above the paper's 100 at gamma 0.99
    above = tiny(env, dataset).policy.critic.support
    assert above[[0, -1]].tolist() == [0.0, pytest.approx(100 * float(dataset.rewards.max()))]


@pytest.mark.parametrize("critic", [dict(n_atoms=21, v_min=0.0, v_max=100.0), dict(n_atoms=1)])
def test_td_target_over_several_policy_samples_is_the_mean_of_the_one_sample_targets(env, dataset, critic):
    from sb3_crr.distributions import MixtureDraws
    from sb3_crr.steps import td_target, transition_inputs

    model = tiny(env, dataset, n_target_samples=3, policy_kwargs=critic).learn(20)
    data = model.replay_buffer.get(th.arange(16), n_step=1)
    step = transition_inputs(model.policy, data, model.reward_scale)
    draws = MixtureDraws.draw(3, 16, 1, model.device, th.Generator().manual_seed(0))
    each = [td_target(model.policy, step, MixtureDraws(draws.uniform[i : i + 1], draws.normal[i : i + 1])) for i in range(3)]
    # the categorical projection is linear in the probabilities: projecting the mixture = mixing the projections
    th.testing.assert_close(td_target(model.policy, step, draws, n_samples=3), th.stack(each).mean(dim=0))
    assert not th.allclose(each[0], each[1])  # the samples differ: the mean is not one of them


def test_n_target_samples_is_checked_saved_and_changes_training(env, dataset, tmp_path):
    with pytest.raises(ValueError, match="n_target_samples must be a whole number >= 1, got 0"):
        tiny(env, dataset, n_target_samples=0)
    model = tiny(env, dataset, n_target_samples=4).learn(20)
    model.save(tmp_path / "model")
    assert CRR.load(tmp_path / "model", env=env).n_target_samples == 4
    one = tiny(env, dataset).learn(20)
    vector = th.nn.utils.parameters_to_vector
    assert not th.allclose(vector(model.policy.critic.parameters()), vector(one.policy.critic.parameters()))


def test_n_step_td_target_bootstraps_from_the_state_n_steps_on_and_stops_at_episode_ends(env, tmp_path):
    from sb3_crr.steps import transition_inputs

    dataset = make_dataset(n_episodes=2, length=5)  # episode 0 is truncated, episode 1 terminates
    model = tiny(env, dataset, gamma=0.9, n_step=3, normalize_observations=False)
    data, _, _ = model._step_inputs(th.tensor([0, 3, 8]))  # 3 steps in reach; 2 left (truncated); 2 left (terminal)
    r = th.as_tensor(dataset.rewards)
    returns = [r[0] + 0.9 * r[1] + 0.81 * r[2], r[3] + 0.9 * r[4], r[8] + 0.9 * r[9]]
    assert th.allclose(data.rewards.squeeze(1), th.stack(returns))
    # observation rows: episode 0 holds 0-5, episode 1 holds 6-11; s_{t+k} with k = min(3, steps left)
    assert th.equal(data.next_observations, th.as_tensor(dataset.observations[[3, 5, 11]]))
    bootstrap = transition_inputs(model.policy, data, model.reward_scale).bootstrap
    assert th.allclose(bootstrap, th.tensor([0.9**3, 0.9**2, 0.0]))  # γ^k, and nothing past a terminal state
    one_step, _, _ = tiny(env, dataset, gamma=0.9, n_step=1, normalize_observations=False)._step_inputs(th.tensor([0, 3, 8]))
    assert th.allclose(one_step.rewards.squeeze(1), r[[0, 3, 8]])
    model.learn(5)
    model.save(tmp_path / "model")
    assert CRR.load(tmp_path / "model").n_step == 3
    with pytest.raises(ValueError, match="n_step"):
        tiny(env, dataset, n_step=0)
    with pytest.raises(ValueError, match="n_step=3: the n-step TD target is built for transitions"):
        CRR("MlpLstmPolicy", env, dataset=dataset, n_step=3)


def test_n_step_defaults_to_2_for_box_actions_with_a_feed_forward_policy_and_to_1_otherwise(env, dataset):
    from test_discrete import DiscreteBandit, mostly_wrong_dataset

    assert tiny(env, dataset).n_step == 2
    assert tiny(None, dataset).n_step == 2  # the action space from the dataset alone
    assert CRR("MlpLstmPolicy", env, dataset=dataset).n_step == 1  # one-step TD inside the windows
    assert CRR("MlpPolicy", DiscreteBandit(), dataset=mostly_wrong_dataset(64)).n_step == 1
    assert CRR("MlpPolicy", env, dataset=dataset, n_step=1).n_step == 1


def test_a_model_saved_without_n_step_loads_with_one_step_td_and_one_saved_with_it_keeps_it(env, dataset, tmp_path):
    from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

    tiny(env, dataset, n_step=1).save(tmp_path / "model")
    data, params, variables = load_from_zip_file(tmp_path / "model.zip")
    del data["n_step"]  # as a model saved before the keyword existed, when every TD target was one step
    save_to_zip_file(tmp_path / "old", data=data, params=params, pytorch_variables=variables)
    assert CRR.load(tmp_path / "old", env=env, dataset=dataset).n_step == 1
    assert CRR.load(tmp_path / "model", env=env, dataset=dataset).n_step == 1
    tiny(env, dataset).save(tmp_path / "default")  # a model saved with the default keeps its 2-step targets
    assert CRR.load(tmp_path / "default", env=env, dataset=dataset).n_step == 2
