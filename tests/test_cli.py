"""The command line: one line and status 2 for every user mistake, the env from the dataset, exact --resume."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch as th
from conftest import make_dataset
from test_discrete import cartpole_dataset

from sb3_crr import ABM, BCQ, CRR, D4PG, OfflineDataset, load_model
from sb3_crr.cli import build_parser, main
from sb3_crr.headless import choose_headless_gl

FAST = ["--steps", "20", "--batch-size", "16", "--eval-episodes", "1"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    base = make_dataset(n_episodes=2, length=30)
    pendulum = OfflineDataset(
        np.clip(base.observations, -1, 1), base.actions, base.rewards, base.terminations, base.truncations,
        metadata={"env_id": "Pendulum-v1"},
    )  # fmt: skip
    pendulum.save(root / "pendulum.npz")
    base.save(root / "no_env.npz")
    cartpole_dataset(n_episodes=1).save(root / "cartpole.npz")
    (root / "damaged.npz").write_bytes((root / "pendulum.npz").read_bytes()[:300])
    (root / "damaged.zip").write_bytes(b"PK\x03\x04 not a model")
    D4PG("MlpPolicy", None, dataset=pendulum, batch_size=8, policy_kwargs=dict(net_arch=[8])).save(root / "d4pg.zip")
    return root


def run(argv, capsys):
    status = main([str(arg) for arg in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["train", "--dataset", "{root}/missing.npz"], "missing.npz: no such dataset file"),
        (["train", "--dataset", "{root}/damaged.npz"], "damaged.npz: not a readable .npz file"),
        (["train", "--dataset", "{root}/pendulum.npz", "--env", "MountainCarContinuous-v0"], "observations: shape (3,)"),
        (["train", "--env", "NoSuchEnv-v9"], "NoSuchEnv"),
        (["train", "--filter", "softmax"], "invalid choice: 'softmax'"),
        (["train", "--policy", "LstmPolicy"], "invalid choice: 'LstmPolicy'"),
        (["train", "--resume", "{root}/missing.zip"], "no such model file"),
        (["train", "--dataset", "{root}/cartpole.npz", "--plain-critic"], "Discrete actions the critic has no LayerNorm"),
        (["evaluate", "{root}/damaged.zip", "--env", "Pendulum-v1"], "truncated or corrupt"),
        (["datasets"], "required: TOOL"),
        (["datasets", "frobnicate"], "invalid choice: 'frobnicate'"),
        (["datasets", "info", "{root}/damaged.npz"], "damaged.npz"),
        (["datasets", "info", "{root}/pendulum.npz", "--mmap"], "compressed"),
        (["bogus"], "invalid choice: 'bogus'"),
        (["train", "--steps", "0"], "argument --steps: must be >= 1, got 0"),
        (["train", "--batch-size", "two"], "argument --batch-size: expected a whole number, got 'two'"),
        (["evaluate", "{root}/d4pg.zip", "--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
        (["evaluate", "{root}/d4pg.zip", "--n-envs", "0"], "argument --n-envs: must be >= 1, got 0"),
        (["evaluate", "{root}/d4pg.zip", "--threads", "-1"], "argument --threads: must be >= 0, got -1"),
        (["evaluate", "{root}/d4pg.zip", "--mode", "cwp"], "acting mode must be one of ['deterministic'] for D4PGPolicy"),
        (["export", "{root}/d4pg.zip", "--mode", "cwp"], "acting mode must be one of ['deterministic'] for D4PGPolicy"),
    ],
)
def test_every_user_mistake_is_one_line_and_status_2(files, capsys, argv, words):
    status, _, err = run([arg.format(root=files) for arg in argv], capsys)
    assert status == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert words in err


def test_debug_shows_the_traceback_instead(files):
    with pytest.raises(FileNotFoundError):
        main(["train", "--dataset", str(files / "missing.npz"), "--debug"])


def test_datasets_help_and_info_name_the_layout(files, capsys):
    assert main(["datasets", "--help"]) == 0 and "info" in capsys.readouterr().out
    assert main(["datasets", "info", str(files / "pendulum.npz")]) == 0
    assert "layout           episodes" in capsys.readouterr().out


def test_train_takes_the_env_from_the_datasets_metadata(files, capsys, tmp_path):
    status, out, _ = run(["train", "--dataset", files / "pendulum.npz", *FAST, "--save", tmp_path / "m"], capsys)
    assert status == 0 and "evaluation return" in out
    assert CRR.load(tmp_path / "m.zip").env_id == "Pendulum-v1"
    assert CRR.load(tmp_path / "m.zip").normalize_observations is True  # CRR's default for vector observations
    status, out, _ = run(["evaluate", tmp_path / "m.zip", "--episodes", "1"], capsys)  # the env recorded in the model
    assert status == 0 and out.startswith("Pendulum-v1: return")
    argv = ["train", "--dataset", files / "pendulum.npz", *FAST, "--raw-observations", "--save", tmp_path / "raw"]
    assert run(argv, capsys)[0] == 0 and CRR.load(tmp_path / "raw.zip").normalize_observations is False
    assert CRR.load(tmp_path / "m.zip").n_step == 2  # CRR's default for Box actions
    argv = ["train", "--dataset", files / "pendulum.npz", *FAST, "--n-step", "1", "--save", tmp_path / "one_step"]
    assert run(argv, capsys)[0] == 0 and CRR.load(tmp_path / "one_step.zip").n_step == 1
    assert CRR.load(tmp_path / "m.zip").policy_kwargs["critic_layer_norm"] is True  # CRR's default for Box actions
    argv = ["train", "--dataset", files / "pendulum.npz", *FAST, "--plain-critic", "--save", tmp_path / "plain"]
    assert run(argv, capsys)[0] == 0 and CRR.load(tmp_path / "plain.zip").policy_kwargs["critic_layer_norm"] is False


def test_evaluate_reads_a_baselines_file_as_its_own_class(files, capsys):
    from sb3_crr.evaluation import evaluate

    status, out, _ = run(["evaluate", files / "d4pg.zip", "--episodes", "2"], capsys)  # the env the dataset named
    assert status == 0 and out.startswith("Pendulum-v1: return") and "(D4PG, deterministic)" in out
    assert type(load_model(files / "d4pg.zip")) is D4PG
    expected = evaluate(D4PG.load(files / "d4pg.zip"), "Pendulum-v1", n_episodes=2, seed=0).returns
    assert f"episode returns: {np.round(expected, 1).tolist()}" in out
    status, out, _ = run(["evaluate", files / "d4pg.zip", "--ope", files / "pendulum.npz", "--fqe-steps", "5"], capsys)
    assert status == 0 and "FQE (5 gradient steps" in out  # judged on the dataset without an env


def test_export_refuses_bcq_in_one_line(files, capsys, tmp_path):
    pendulum = OfflineDataset.load(files / "pendulum.npz")
    BCQ("MlpPolicy", None, dataset=pendulum, batch_size=8, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "bcq.zip")
    status, _, err = run(["export", tmp_path / "bcq.zip"], capsys)  # ONNX: its exporter would wrap the error
    assert status == 2 and len(err.strip().splitlines()) == 1 and "no action without randomness to export" in err


def test_a_recurrent_abm_file_evaluates_and_its_export_is_refused_in_one_line(files, capsys, tmp_path):
    pendulum = OfflineDataset.load(files / "pendulum.npz")
    ABM("MlpLstmPolicy", None, dataset=pendulum, batch_size=8, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "rabm")
    status, out, _ = run(["evaluate", tmp_path / "rabm.zip", "--episodes", "1"], capsys)
    assert status == 0 and out.startswith("Pendulum-v1: return") and "(ABM, deterministic)" in out
    status, _, err = run(["export", tmp_path / "rabm.zip"], capsys)
    assert status == 2 and len(err.strip().splitlines()) == 1 and "a recurrent policy cannot be exported" in err


def test_export_writes_a_baselines_policy(files, capsys, tmp_path):
    from sb3_crr.export import load_exported

    status, out, _ = run(["export", files / "d4pg.zip", "--format", "torchscript", "--out", tmp_path / "d4pg"], capsys)
    assert status == 0 and "(torchscript, D4PG, acting mode deterministic; inputs: observation (B, 3) float32)" in out
    obs = OfflineDataset.load(files / "pendulum.npz").observations[:4]
    expected, _ = D4PG.load(files / "d4pg.zip").predict(obs, deterministic=True)
    np.testing.assert_allclose(load_exported(tmp_path / "d4pg.pt")(obs), expected, atol=1e-5)


def test_train_with_a_recurrent_policy_saves_a_recurrent_model_that_evaluates(files, capsys, tmp_path):
    argv = ["train", "--dataset", files / "pendulum.npz", "--policy", "MlpLstmPolicy", *FAST, "--save", tmp_path / "m"]
    status, out, _ = run(argv, capsys)
    assert status == 0 and "evaluation return" in out
    assert CRR.load(tmp_path / "m.zip").recurrent


def test_train_on_a_dataset_that_names_no_env_trains_and_says_why_it_does_not_evaluate(files, capsys):
    status, out, _ = run(["train", "--dataset", files / "no_env.npz", *FAST], capsys)
    assert status == 0 and "evaluation         skipped: the dataset names no env; pass --env ID" in out


def test_train_resume_from_a_checkpoint_equals_the_uninterrupted_run(files, capsys, tmp_path):
    data = ["--dataset", files / "no_env.npz", "--batch-size", "16", "--eval-episodes", "0"]
    assert run(["train", *data, "--steps", "40", "--save", tmp_path / "whole"], capsys)[0] == 0
    # a run killed after its checkpoint at step 20, then resumed to 40 steps in all
    checkpoints = tmp_path / "checkpoints"
    args = ["--steps", "20", "--checkpoint-every", "20", "--checkpoint-dir", checkpoints]
    assert run(["train", *data, *args], capsys)[0] == 0
    resume = ["--resume", checkpoints / "crr_20_steps.zip", "--steps", "40", "--save", tmp_path / "resumed"]
    status, out, _ = run(["train", "--eval-episodes", "0", *resume], capsys)  # the dataset is found in the checkpoint
    assert status == 0 and "resuming at step 20" in out
    whole, resumed = CRR.load(tmp_path / "whole.zip"), CRR.load(tmp_path / "resumed.zip")
    assert resumed.num_timesteps == 40
    for a, b in zip(whole.policy.state_dict().values(), resumed.policy.state_dict().values()):
        assert th.equal(a, b)
    status, _, err = run(["train", "--resume", tmp_path / "resumed.zip", "--steps", "30"], capsys)
    assert status == 2 and "already at step 40" in err
    # a flag that builds a new model would be lost on --resume: it is refused, naming it
    status, _, err = run(["train", "--resume", tmp_path / "resumed.zip", "--steps", "60", "--filter", "exp"], capsys)
    assert status == 2 and "own settings (--filter binary), and --filter would change them" in err
    argv = ["train", "--resume", tmp_path / "resumed.zip", "--steps", "60", "--n-step", "1", "--plain-critic"]
    status, _, err = run(argv, capsys)
    assert status == 2 and "--n-step, --plain-critic would change them: drop them" in err
    # the checkpoint's own settings given again change nothing: they are taken; the saved name is the file written
    argv = ["train", "--resume", tmp_path / "resumed.zip", "--steps", "45", "--batch-size", "16", "--filter", "binary"]
    status, out, err = run([*argv, "--eval-episodes", "0", "--save", tmp_path / "model.v1"], capsys)
    assert status == 0, err
    assert f"saved to {tmp_path / 'model.v1'}\n" in out and CRR.load(tmp_path / "model.v1").num_timesteps == 45


def test_evaluate_uses_one_torch_thread_by_default():
    assert build_parser().parse_args(["evaluate", "m.zip"]).threads == 1
    assert build_parser().parse_args(["train"]).threads == 1


def test_a_headless_gl_backend_is_chosen_without_a_display(monkeypatch):
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delitem(sys.modules, "dm_control", raising=False)
    assert choose_headless_gl() in ("egl", "osmesa", "disabled") and os.environ["MUJOCO_GL"]
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert choose_headless_gl() is None and os.environ["MUJOCO_GL"] == "glfw"  # an explicit choice is kept


def test_making_a_dm_control_env_without_a_display_prints_no_glfw_warning():
    env = {key: value for key, value in os.environ.items() if key not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    code = "from sb3_crr.envs import make_env; make_env('dm_control/cartpole-swingup-v0').reset(seed=0)"
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "GLFW" not in result.stderr and "DISPLAY" not in result.stderr
