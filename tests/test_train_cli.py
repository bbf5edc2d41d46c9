"""`mulsa train` on a recorded dataset: the dataset -> Episode adapter and the CLI contract."""

import subprocess
import sys

import numpy as np
import pytest

from mulsa_drake.data.recorder import episode_id, record_episode
from mulsa_drake.data.store import Dataset
from mulsa_drake.data.training import load_training_episodes

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_data import small_scenario  # noqa: E402


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "ds"
    ds = Dataset.create_or_open(root, "packing")
    for base, seed in (("back_flat", 0), ("left_flat", 1)):
        sc = small_scenario(base, time_limit=3.0)
        rec = record_episode(sc, seed)
        ds.write_episode(episode_id(sc, seed), rec.arrays, rec.attrs)
    return root


def test_adapter_gives_episodes_with_every_stream(tiny_dataset):
    eps = load_training_episodes(tiny_dataset, include_failed=True, camera_wh=(70, 52), tactile_wh=(70, 52))
    assert [e.condition for e in eps] == ["back_flat", "left_flat"]
    e = eps[0]
    assert e.camera.shape[1:] == (52, 70, 3) and e.tactile_left.shape[1:] == (52, 70, 3)
    assert e.audio.shape == (3 * 44100,) and e.audio_rate == 44100
    assert e.action.shape == (len(e.action_times), 3) and e.proprio["ee_pose"].shape == (len(e.action_times), 6)
    # The pose target: p_WT in m and the tool axis z_T in World, which points down in packing
    # (a unit vector, no angle to wrap at +-pi as the downward tool's roll did).
    pose = e.proprio["ee_pose"]
    assert np.allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, atol=1e-6)
    assert np.all(pose[:, 5] < -0.99)
    assert np.all(np.abs(pose[:, :2] - [0.5, 0.0]) < 0.05)  # the TCP above the pocket
    with pytest.raises(ValueError, match="no successful episodes"):
        load_training_episodes(tiny_dataset)  # these short episodes time out


def _train(*args):
    return subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "train", *args], capture_output=True,
                          text=True, timeout=900)


def test_train_quick_writes_checkpoints_and_resumes(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    out = _train("--data", str(tiny_dataset), "--method", "mulsa", "--modalities", "vat", "--out", str(run),
                 "--quick", "--epochs", "1", "--include-failed")
    assert out.returncode == 0, out.stderr
    for name in ("best.json", "best.safetensors", "last.json", "metrics.csv", "metrics.png"):
        assert (run / name).is_file(), name
    assert len((run / "metrics.csv").read_text().strip().splitlines()) == 2  # header + 1 epoch
    again = _train("--data", str(tiny_dataset), "--out", str(run), "--quick", "--epochs", "2", "--include-failed",
                   "--resume")
    assert again.returncode == 0, again.stderr
    assert len((run / "metrics.csv").read_text().strip().splitlines()) == 3


@pytest.mark.parametrize("args, fragment", [
    (["--method", "transformer"], "unknown method 'transformer'"),
    (["--modalities", "vq"], "unknown modality letter"),
    (["--task", "pouring"], "holds task 'packing', not 'pouring'"),
])
def test_train_bad_input(tiny_dataset, tmp_path, args, fragment):
    out = _train("--data", str(tiny_dataset), "--out", str(tmp_path / "r"), "--include-failed", *args)
    assert out.returncode == 2 and fragment in out.stderr and "Traceback" not in out.stderr


def test_train_refuses_an_empty_dataset(tmp_path):
    Dataset.create_or_open(tmp_path / "empty", "packing")
    out = _train("--data", str(tmp_path / "empty"), "--out", str(tmp_path / "r"))
    assert out.returncode == 2 and "no successful episodes" in out.stderr
