"""The hub commands up to the network boundary: the repo folder and its model card, written and read back locally."""

from __future__ import annotations

import json
import pathlib
import zipfile
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml

pytest.importorskip("rl_zoo3")
pytest.importorskip("huggingface_sb3")

from sb3_crr import CRR  # noqa: E402
from sb3_crr.zoo import main  # noqa: E402
from tests.test_zoo import ENV_ID, PointEnv, entry, rollout_dataset, run_dir, write_yaml  # noqa: E402

th.set_num_threads(1)

ORGA = "someone"
REPO = f"crr-{ENV_ID}"
MODEL_FILES = (f"{REPO}.zip", "config.yml", "args.yml", "env_kwargs.yml", "train_eval_metrics.zip", "README.md",
               "dataset_card.json", "results.json")  # fmt: skip


class NoNetwork:
    """Stands in for ``huggingface_hub.HfApi``: any use of the hub fails the test."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError("the hub was contacted")


class RecordingApi:
    """Stands in for ``huggingface_hub.HfApi`` at the network boundary: records the calls, sends nothing."""

    calls: list[tuple[str, dict[str, Any]]] = []

    def create_repo(self, **kwargs: Any) -> str:
        self.calls.append(("create_repo", kwargs))
        return f"https://huggingface.co/{kwargs['repo_id']}"

    def snapshot_download(self, **kwargs: Any) -> None:
        self.calls.append(("snapshot_download", kwargs))

    def upload_folder(self, **kwargs: Any) -> None:
        self.calls.append(("upload_folder", kwargs))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A tiny CRR run in rl-zoo's log folder ``logs/``, trained on ``point.npz``."""
    root = tmp_path_factory.mktemp("hub")
    rollout_dataset(PointEnv(), n_episodes=6).save(root / "point.npz")
    conf = write_yaml(root / "crr.yml", {ENV_ID: entry(str(root / "point.npz"), n_timesteps=20)})
    main(["train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", str(root / "logs"), "--eval-freq", "-1",
          "--seed", "0", "--num-threads", "1"])  # fmt: skip
    return root


def push(root: pathlib.Path, *extra: str) -> pathlib.Path:
    argv = ["push_to_hub", "--algo", "crr", "--env", ENV_ID, "-f", str(root / "logs"), "-orga", ORGA,
            "--local-repo-path", str(root / "hub"), "--n-eval-episodes", "2", *extra]  # fmt: skip
    main(argv)
    return root / "hub" / REPO


def test_push_with_no_upload_writes_the_repo_folder_and_a_card_naming_dataset_and_env(
    trained: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("huggingface_hub.HfApi", NoNetwork)
    folder = push(trained, "--no-upload")
    for name in MODEL_FILES:
        assert (folder / name).is_file(), name
    assert (folder / REPO / "policy.pth").is_file()  # the zip's unzipped copy, as rl-zoo writes it
    card = json.loads((folder / "dataset_card.json").read_text())
    assert card["source"] == str(trained / "point.npz")
    assert (card["n_transitions"], card["n_episodes"]) == (120, 6)
    readme = (folder / "README.md").read_text()
    header, body = readme.split("---\n")[1], readme.split("---\n", 2)[2]
    metadata = yaml.safe_load(header)
    assert ENV_ID in metadata["tags"] and "offline-reinforcement-learning" in metadata["tags"]
    results = json.loads((folder / "results.json").read_text())
    assert metadata["model-index"][0]["results"][0]["metrics"][0]["value"] == (
        f"{results['mean_reward']:.2f} +/- {results['std_reward']:.2f}"
    )
    assert results["n_eval_episodes"] == 2 and results["mode"] == "cwp"  # the model's own: the default
    assert f"`{trained / 'point.npz'}`" in body and "120 transitions in 6 episodes" in body
    assert f"mean {card['episode_returns']['mean']:.2f}" in body and f"agent for **{ENV_ID}**" in body


def test_the_pushed_zip_records_the_env_id_and_the_dataset_card(trained: pathlib.Path) -> None:
    folder = push(trained, "--no-upload", "--n-eval-episodes", "0")
    with zipfile.ZipFile(folder / f"{REPO}.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["env_id"] == ENV_ID  # plain JSON values, not pickles
    assert data["dataset_card"] == json.loads((folder / "dataset_card.json").read_text())
    assert not (folder / "results.json").exists()  # not evaluated: no evaluation of an earlier push left behind
    assert "Not evaluated" in (folder / "README.md").read_text()


def test_push_uploads_the_folder_it_wrote(trained: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    RecordingApi.calls = []
    monkeypatch.setattr("huggingface_hub.HfApi", RecordingApi)
    folder = push(trained, "--n-eval-episodes", "0", "-m", "first")
    names = [name for name, _ in RecordingApi.calls]
    assert names == ["create_repo", "snapshot_download", "upload_folder"]
    upload = RecordingApi.calls[-1][1]
    assert upload["repo_id"] == f"{ORGA}/{REPO}" and pathlib.Path(upload["folder_path"]) == folder
    assert upload["commit_message"] == "first"


def test_load_from_hub_reads_the_pushed_folder_into_the_zoo_layout(trained: pathlib.Path, monkeypatch) -> None:
    folder = push(trained, "--no-upload", "--n-eval-episodes", "0")
    from requests.exceptions import HTTPError

    def from_folder(repo_id: str, filename: str) -> str:  # the download, served by the folder push wrote
        assert repo_id == f"{ORGA}/{REPO}"
        if not (folder / filename).is_file():
            raise HTTPError(f"404: {filename}")
        return str(folder / filename)

    monkeypatch.setattr("huggingface_sb3.load_from_hub", from_folder)
    logs = trained / "downloaded"
    main(["load_from_hub", "--algo", "crr", "--env", ENV_ID, "-orga", ORGA, "-f", str(logs)])
    model = CRR.load(run_dir(logs) / f"{ENV_ID}.zip")
    assert model.env_id == ENV_ID and model.dataset_card["source"] == str(trained / "point.npz")
    assert (run_dir(logs) / ENV_ID / "config.yml").is_file()
    action, _ = model.predict(np.zeros(2, np.float32), deterministic=True)
    assert action.shape == (1,)


def test_push_refuses_a_model_of_another_env(trained: pathlib.Path, tmp_path: pathlib.Path) -> None:
    import shutil

    logs = tmp_path / "logs"
    shutil.copytree(trained / "logs", logs)
    path = run_dir(logs) / f"{ENV_ID}.zip"
    model = CRR.load(path)
    model.env_id = "SomethingElse-v0"
    model.save(path)
    with pytest.raises(ValueError, match="--env: the model was trained on 'SomethingElse-v0'"):
        main(["push_to_hub", "--algo", "crr", "--env", ENV_ID, "-f", str(logs), "-orga", ORGA, "--no-upload",
              "--local-repo-path", str(tmp_path / "hub")])  # fmt: skip


def test_push_loads_and_names_a_baseline_by_its_own_class(trained: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("huggingface_hub.HfApi", NoNetwork)
    entry = {"policy": "MlpPolicy", "n_timesteps": 10, "batch_size": 16, "dataset": str(trained / "point.npz"),
             "policy_kwargs": "dict(net_arch=[16])"}  # fmt: skip
    conf = write_yaml(trained / "d4pg.yml", {ENV_ID: entry})
    main(["train", "--algo", "d4pg", "--env", ENV_ID, "-conf", conf, "-f", str(trained / "logs"), "--eval-freq", "-1",
          "--seed", "0", "--num-threads", "1"])  # fmt: skip
    main(["push_to_hub", "--algo", "d4pg", "--env", ENV_ID, "-f", str(trained / "logs"), "-orga", ORGA,
          "--local-repo-path", str(trained / "hub"), "--n-eval-episodes", "1", "--no-upload"])  # fmt: skip
    readme = (trained / "hub" / f"d4pg-{ENV_ID}" / "README.md").read_text()
    assert "D4PG" in readme and "BC (CRR" not in readme
    assert json.loads((trained / "hub" / f"d4pg-{ENV_ID}" / "results.json").read_text())["mode"] == "deterministic"
