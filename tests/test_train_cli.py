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


def assert_same_episodes(a, b):
    """Field by field, arrays bit for bit (values, dtype, shape)."""
    import dataclasses

    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        for f in dataclasses.fields(ea):
            va, vb = getattr(ea, f.name), getattr(eb, f.name)
            if isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and va.shape == vb.shape and np.array_equal(va, vb), f.name
            elif isinstance(va, dict):
                assert va.keys() == vb.keys() and all(np.array_equal(va[k], vb[k]) for k in va), f.name
            else:
                assert va == vb, f.name


def test_training_views_load_what_decoding_the_episodes_gives(tiny_dataset, tmp_path, monkeypatch):
    """The stored training views (resized frames, uncompressed) give the very episodes that
    decoding and resizing the zarr arrays gives; a view of another episode or version is
    ignored and rewritten."""
    import shutil

    from mulsa_drake.data import training
    from mulsa_drake.data.training import training_view_path, write_training_view

    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    shutil.rmtree(root / training.TRAINING_VIEW_DIR, ignore_errors=True)
    kw = dict(include_failed=True, camera_wh=(48, 36), tactile_wh=(70, 52))
    decoded = load_training_episodes(root, use_views=False, **kw)
    assert not (root / training.TRAINING_VIEW_DIR).exists()  # nothing written without views
    first = load_training_episodes(root, **kw)  # decodes, writes the views
    paths = [training_view_path(root, e.episode_id, (48, 36), (70, 52)) for e in decoded]
    assert all(p.is_file() for p in paths) and paths[0].parent.name == "camera_48x36_tactile_70x52"
    with monkeypatch.context() as m:
        m.setattr(training, "training_view", lambda *a, **k: pytest.fail("decoded although a view was stored"))
        from_views = load_training_episodes(root, **kw)
    assert_same_episodes(first, decoded)
    assert_same_episodes(from_views, decoded)
    # a view made of other attributes (another recording under the same id) is not used
    ds = Dataset.open(root)
    rec = ds.episode(decoded[0].episode_id)
    wrong = training.training_view(rec.group(), (48, 36), (70, 52))
    wrong["action"] = np.zeros_like(wrong["action"])
    write_training_view(root, rec.episode_id, wrong, {**rec.attrs, "seed": 99}, (48, 36), (70, 52))
    assert_same_episodes(load_training_episodes(root, **kw), decoded)
    assert_same_episodes(load_training_episodes(root, **kw), decoded)  # rewritten: right again from the view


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
