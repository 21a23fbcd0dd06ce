import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY, BoxEnv

from sb3_crr import CRR, OfflineDataset
from sb3_crr.cli import main
from sb3_crr.export import describe_inputs, export_policy, load_exported

pytest.importorskip("onnxruntime", reason="ONNX export needs the export extra: pip install 'sb3-crr[export]'")


@pytest.fixture(scope="module")
def model():
    from conftest import make_dataset

    dataset = make_dataset()
    return CRR(
        "MlpPolicy", BoxEnv(), dataset=dataset, batch_size=16, seed=0, normalize_observations=True, policy_kwargs=TINY
    ).learn(30)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript", "torch.export"])
def test_exported_deterministic_policy_gives_predicts_actions(model, fmt, tmp_path):
    obs = np.random.default_rng(0).standard_normal((9, 3)).astype(np.float32) * 3  # beyond the bounds: clipped inside
    run = load_exported(export_policy(model, tmp_path / "policy", fmt, mode="deterministic"))
    expected, _ = model.predict(obs, mode="deterministic")
    np.testing.assert_allclose(run(obs), expected, atol=1e-5)
    np.testing.assert_allclose(run(obs[:1]), expected[:1], atol=1e-5)  # the batch dimension is dynamic
    np.testing.assert_allclose(run(obs.astype(np.float64)), expected, atol=1e-5)  # float64 observations, as predict takes
    np.testing.assert_allclose(run(obs[0]), expected[0], atol=1e-5)  # one observation, one action, as predict gives


@pytest.mark.parametrize("fmt", ["onnx", "torchscript", "torch.export"])
def test_an_exported_file_loads_by_its_content_whatever_its_name(model, fmt, tmp_path):
    obs = np.random.default_rng(1).standard_normal((4, 3)).astype(np.float32)
    written = export_policy(model, tmp_path / "out" / "policy.v2", fmt, mode="deterministic")
    assert written == tmp_path / "out" / "policy.v2"  # a name with a suffix is kept as given
    assert [path.name for path in (tmp_path / "out").iterdir()] == ["policy.v2"]  # one self-contained file
    renamed = written.rename(tmp_path / "policy.bin")  # moved elsewhere and renamed, it still loads
    np.testing.assert_allclose(load_exported(renamed)(obs), model.predict(obs, mode="deterministic")[0], atol=1e-5)
    with pytest.raises(FileNotFoundError, match="no such exported policy"):
        load_exported(tmp_path / "missing.onnx")


@pytest.mark.parametrize("fmt", ["onnx", "torchscript", "torch.export"])
def test_an_exported_policy_refuses_observations_of_the_wrong_shape_or_count_naming_what_it_takes(model, fmt, tmp_path):
    run = load_exported(export_policy(model, tmp_path / "policy", fmt, mode="deterministic"))
    with pytest.raises(ValueError, match=r"observation has shape \(2, 4\); policy\.\w+ takes observation \(B, 3\) float32"):
        run(np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match=r"observation has shape \(1, 2, 3\)"):
        run(np.zeros((1, 2, 3), np.float32))
    with pytest.raises(ValueError, match="got 2 observation arrays; .* one array per input"):
        run(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32))


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_cwp_is_its_greedy_limit(model, fmt, tmp_path):
    obs = np.random.default_rng(1).standard_normal((16, 3)).astype(np.float32)
    run = load_exported(export_policy(model, tmp_path / "policy", fmt, mode="cwp"))
    with th.no_grad():
        expected = model.policy.act(th.as_tensor(obs), "cwp", greedy=True).numpy()
        means = model.policy.actor(th.as_tensor(obs)).component_means().clamp(-1, 1).numpy()  # (K, B, A)
    np.testing.assert_allclose(run(obs), expected, atol=1e-5)
    assert np.isclose(run(obs)[None], means, atol=1e-5).all(axis=-1).any(axis=0).all()  # always a component's mean
    np.testing.assert_allclose(run(obs), model.predict(obs, mode="cwp_greedy")[0], atol=1e-5)  # predict acts as the file
    greedy = load_exported(export_policy(model, tmp_path / "greedy", fmt, mode="cwp_greedy"))
    np.testing.assert_allclose(greedy(obs), expected, atol=1e-5)


def test_sampling_modes_cannot_be_exported(model, tmp_path):
    for mode in ("stochastic", "cwp_stochastic", "cwp_components"):  # cwp_components samples softmax(Q/beta)
        with pytest.raises(ValueError, match="cannot be exported"):
            export_policy(model, tmp_path / "policy", "torchscript", mode=mode)


def test_a_bc_model_whose_critic_skipped_its_steps_exports_no_cwp(tmp_path):
    from conftest import make_dataset

    bc = CRR("MlpPolicy", BoxEnv(), dataset=make_dataset(), filter="bc", batch_size=16, seed=0, policy_kwargs=TINY)
    bc.learn(3)
    for mode in ("cwp", "cwp_greedy"):  # predict refuses them too: the critic holds its initial weights
        with pytest.raises(ValueError, match="skipped the critic for 3 gradient steps"):
            export_policy(bc, tmp_path / "bc", "torchscript", mode=mode)
    obs = np.zeros((2, 3), np.float32)
    run = load_exported(export_policy(bc, tmp_path / "bc", "torchscript", mode="deterministic"))  # needs no critic
    np.testing.assert_allclose(run(obs), bc.predict(obs, mode="deterministic")[0], atol=1e-5)


def test_a_recurrent_policy_cannot_be_exported_and_the_error_says_why(tmp_path):
    from conftest import make_dataset

    recurrent = CRR(
        "MlpLstmPolicy", BoxEnv(), dataset=make_dataset(), batch_size=4, sequence_length=3, seed=0,
        policy_kwargs=dict(net_arch=[8], lstm_hidden_size=4),
    )  # fmt: skip
    with pytest.raises(ValueError, match="a recurrent policy cannot be exported: it acts with a state"):
        export_policy(recurrent, tmp_path / "recurrent", "torchscript", mode="deterministic")


def test_an_image_policy_takes_channel_first_frames_as_its_observation_space_says(tmp_path):
    rng = np.random.default_rng(0)
    n = 6
    dataset = OfflineDataset(
        rng.integers(0, 255, (n + 1, 36, 36, 3), dtype=np.uint8), rng.uniform(-1, 1, (n, 1)).astype(np.float32),
        rng.random(n), np.zeros(n, bool), np.r_[np.zeros(n - 1, bool), True],
        observation_space=gym.spaces.Box(0, 255, (36, 36, 3), np.uint8), action_space=gym.spaces.Box(-1, 1, (1,)),
    )  # fmt: skip
    policy_kwargs = dict(net_arch=[8], features_extractor_kwargs=dict(features_dim=8))
    model = CRR("CnnPolicy", None, dataset=dataset, batch_size=4, seed=0, policy_kwargs=policy_kwargs).learn(2)
    assert describe_inputs(model.observation_space) == "observation (B, 3, 36, 36) uint8"
    frames = dataset.observations[:3]  # channel-last, as the env renders them and predict takes them
    run = load_exported(export_policy(model, tmp_path / "camera", "torchscript", mode="deterministic"))
    np.testing.assert_allclose(run(np.moveaxis(frames, -1, 1)), model.predict(frames, mode="deterministic")[0], atol=1e-5)
    with pytest.raises(ValueError, match=r"\(3, 36, 36, 3\); camera\.pt takes .*np\.moveaxis\(frames, -1, 1\)"):
        run(frames)  # channel-last frames: refused, with the fix


def test_dict_observations_export_one_input_per_key(tmp_path):
    rng = np.random.default_rng(0)
    space = gym.spaces.Dict(
        {"position": gym.spaces.Box(-1, 1, (2,), np.float32), "goal": gym.spaces.Box(-1, 1, (3,), np.float32)}
    )
    n = 40
    dataset = OfflineDataset(
        {key: rng.uniform(-1, 1, (n + 2, sub.shape[0])).astype(np.float32) for key, sub in space.spaces.items()},
        rng.uniform(-1, 1, (n, 1)).astype(np.float32),
        rng.uniform(0, 1, n).astype(np.float32),
        np.r_[np.zeros(19, bool), True, np.zeros(19, bool), True],
        np.zeros(n, bool),
        observation_space=space,
        action_space=gym.spaces.Box(-1, 1, (1,), np.float32),
    )
    model = CRR("MultiInputPolicy", None, dataset=dataset, batch_size=8, seed=0, policy_kwargs=TINY).learn(5)
    run = load_exported(export_policy(model, tmp_path / "policy", "onnx", mode="deterministic"))
    obs = {key: value[:5] for key, value in dataset.observations.items()}
    expected, _ = model.predict(obs, mode="deterministic")
    np.testing.assert_allclose(run(*(obs[key] for key in space.spaces)), expected, atol=1e-5)
    np.testing.assert_allclose(run(*(obs[key][0] for key in space.spaces)), expected[0], atol=1e-5)  # one observation
    with pytest.raises(ValueError, match="mix single observations and batches"):
        run(obs["goal"][0], obs["position"])
    with pytest.raises(ValueError, match=r"batches differ in size \(\[5, 4\]\)"):
        run(obs["goal"], obs["position"][:4])
    with pytest.raises(ValueError, match=r"goal has shape \(5, 2\); policy\.onnx takes goal \(B, 3\) float32, position"):
        run(obs["position"], obs["goal"])  # the space's key order, not the dataset's


def test_cli_export_writes_a_runnable_file(model, tmp_path, capsys):
    model.save(tmp_path / "model")
    main(["export", str(tmp_path / "model.zip"), "--format", "torchscript", "--mode", "deterministic"])
    out = capsys.readouterr().out
    assert "wrote" in out and "inputs: observation (B, 3) float32" in out  # what the file takes
    obs = np.zeros((2, 3), np.float32)
    np.testing.assert_allclose(
        load_exported(tmp_path / "model.pt")(obs), model.predict(obs, mode="deterministic")[0], atol=1e-5
    )


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_a_discrete_policy_exports_its_most_likely_action_and_cwps_best_candidate(fmt, tmp_path):
    rng = np.random.default_rng(0)
    env = gym.make("CartPole-v1")
    n = 40
    ends = np.zeros(n, bool)
    ends[[19, 39]] = True
    dataset = OfflineDataset(
        rng.normal(size=(n + 2, 4)).astype(np.float32), rng.integers(0, 2, n), rng.uniform(size=n), np.zeros(n, bool), ends
    )
    model = CRR("MlpPolicy", env, dataset=dataset, batch_size=8, policy_kwargs=TINY, seed=0).learn(5)
    obs = rng.normal(size=(16, 4)).astype(np.float32)
    deterministic = load_exported(export_policy(model, tmp_path / "det", fmt, mode="deterministic"))
    np.testing.assert_array_equal(np.asarray(deterministic(obs)), model.predict(obs, mode="deterministic")[0])
    cwp = load_exported(export_policy(model, tmp_path / "cwp", fmt, mode="cwp"))
    with th.no_grad():
        q = model.policy.critic.q_values(th.as_tensor(obs)).numpy()  # (B, n_actions): CWP's greedy limit is argmax Q
    np.testing.assert_array_equal(np.asarray(cwp(obs)), q.argmax(axis=1))
