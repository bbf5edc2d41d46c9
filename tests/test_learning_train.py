"""Training loop (mulsa_drake.learning.train): outputs, resume, validation of arguments."""

import csv
import dataclasses
import json
import math

import pytest
import torch
from safetensors import safe_open

from mulsa_drake.learning.checkpoint import load_checkpoint, read_meta
from mulsa_drake.learning.episode import synthetic_episode
from mulsa_drake.learning.testing import tiny_episodes, tiny_train_config
from mulsa_drake.learning.train import make_train_config, resolve_device, train, train_from_args


def two_condition_episodes(duration_s=2.0):
    conds = ["hard_slanted", "hard_slanted", "soft_slanted", "soft_slanted"]
    return [synthetic_episode("packing", i, duration_s, camera_wh=(40, 30), tactile_wh=(40, 30),
                              condition=c) for i, c in enumerate(conds)]


@pytest.fixture(scope="module")
def episodes():
    return two_condition_episodes()


def _cfg(**kw):
    return tiny_train_config("mulsa", "v", epochs=4, batch_size=32, lr=1e-3,
                             val_fraction=0.5, seed=3, device="cpu", num_threads=1,
                             early_stopping_patience=None, **kw)


def _metrics(history):
    return [(r["epoch"], r["step"], r["lr"], r["train_loss"], r["train_acc"], r["val_loss"],
             r["val_acc"]) for r in history]


def test_resume_equals_straight_run(tmp_path, episodes):
    cfg = _cfg()
    straight = train(cfg, episodes, tmp_path / "straight")

    class Killed(Exception):
        pass

    def kill_after_2(epoch, row):
        if epoch == 2:
            raise Killed

    with pytest.raises(Killed):
        train(cfg, episodes, tmp_path / "killed", on_epoch_end=kill_after_2)
    killed_meta = read_meta(tmp_path / "killed" / "last")
    assert killed_meta["train_state"]["epoch"] == 2
    assert killed_meta["optimizer"] is not None  # an unfinished run keeps the AdamW moments
    with pytest.raises(ValueError, match="resume=True"):
        train(cfg, episodes, tmp_path / "killed")
    # A checkpoint written before a model field existed (modality_dropout) resumes with its default.
    meta_path = tmp_path / "killed" / "last.json"
    meta = json.loads(meta_path.read_text())
    del meta["train_config"]["model"]["modality_dropout"]
    meta_path.write_text(json.dumps(meta))
    resumed = train(cfg, episodes, tmp_path / "killed", resume=True)
    assert _metrics(resumed.history) == _metrics(straight.history)
    for (k, a), (_, b) in zip(straight.model.state_dict().items(),
                              resumed.model.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    # files
    for run in ("straight", "killed"):
        d = tmp_path / run
        for f in ("last.json", "last.safetensors", "best.json", "best.safetensors",
                  "metrics.csv", "metrics.png"):
            assert (d / f).is_file(), f
        rows = list(csv.DictReader(open(d / "metrics.csv")))
        assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
        assert rows[0]["val_acc"] != ""
    best = load_checkpoint(tmp_path / "straight" / "best")
    assert best.train_state["epoch"] == straight.best_epoch
    assert best.meta["split"]["val"] and best.meta["frontends"]["audio"] in ("shared", "private")
    # a finished run's last drops the AdamW moments (two per parameter): a third the size
    n_model = sum(v.numel() for v in straight.model.state_dict().values())
    with safe_open(str(tmp_path / "straight" / "last.safetensors"), "pt") as f:
        keys = list(f.keys())
        assert not [k for k in keys if k.startswith("optim.")]
        assert sum(math.prod(f.get_slice(k).get_shape()) for k in keys) == n_model
    assert read_meta(tmp_path / "straight" / "last")["optimizer"] is None
    # ... and can still be extended: more epochs resume from its weights with fresh moments
    longer = train(dataclasses.replace(cfg, epochs=5), episodes, tmp_path / "straight",
                   resume=True)
    assert [r["epoch"] for r in longer.history] == [1, 2, 3, 4, 5]
    assert _metrics(longer.history[:4]) == _metrics(straight.history)
    # a changed config or dataset cannot resume
    with pytest.raises(ValueError, match="'lr'"):
        train(dataclasses.replace(cfg, lr=5e-4), episodes,
              tmp_path / "killed", resume=True)
    with pytest.raises(ValueError, match="dataset hash"):
        train(cfg, two_condition_episodes(1.5), tmp_path / "killed", resume=True)


def test_train_from_args_quick_and_options(tmp_path):
    eps = tiny_episodes(n=2, duration_s=1.5)
    res = train_from_args("direct_concat", "v", eps, tmp_path / "q", quick=True, device="cpu",
                          seed=1, epochs=1, progress=False, batch_size=16, num_threads=1)
    assert res.epochs_run == 1
    meta = read_meta(res.last_checkpoint)
    assert meta["model_config"]["feature_dim"] == 64
    assert meta["model_config"]["vision_hw"] == [48, 64]
    assert meta["train_config"]["quick"] is True
    assert set(meta["input_shapes"]) == {"v"}
    # authors'-code variants train too
    res2 = train(tiny_train_config("mulsa", "at", epochs=1, token_mode="per_modality",
                                   head="per_dim", aux_pose_head=True, class_weighting=True,
                                   frame_sharing=False, keyframe_weight=4.0, keyframe_hold=2,
                                   device="cpu"), eps, tmp_path / "v")
    assert res2.history[0]["train_loss"] > 0
    res3 = train(tiny_train_config("du_lstm", "vt", epochs=1, task="packing"),
                 eps[:1], tmp_path / "d")
    assert res3.model.config.method == "du_lstm"


def test_pouring_task_is_inferred(tmp_path):
    eps = tiny_episodes("pouring", n=2, duration_s=1.5)
    res = train(tiny_train_config("mulsa", "v", epochs=1), eps, tmp_path / "p")
    assert res.model.config.task == "pouring" and res.model.config.num_classes == 9


def test_bad_arguments_raise_clear_errors(tmp_path):
    eps = tiny_episodes(n=1, duration_s=1.0)
    with pytest.raises(ValueError, match="unknown method 'transformer'"):
        train_from_args("transformer", "vat", eps, tmp_path / "x")
    with pytest.raises(ValueError, match="unknown modality letter"):
        train_from_args("mulsa", "vag", eps, tmp_path / "x")
    with pytest.raises(ValueError, match="unknown device"):
        make_train_config("mulsa", "v", device="tpu")
    with pytest.raises(ValueError, match="unknown training option"):
        make_train_config("mulsa", "v", learning_rate=1.0)
    with pytest.raises(ValueError, match="wrong task"):
        train(tiny_train_config("mulsa", "v", epochs=1, task="pouring"), eps, tmp_path / "x")
    with pytest.raises(ValueError, match="empty dataset"):
        train(tiny_train_config("mulsa", "v", epochs=1), [], tmp_path / "x")
    with pytest.raises(ValueError, match="keyframe_weight must be > 0"):
        make_train_config("mulsa", "v", keyframe_weight=0.0)
    with pytest.raises(ValueError, match="keyframe_span must be >= 1"):
        make_train_config("mulsa", "v", keyframe_span=0)
    with pytest.raises(ValueError, match="does not match the window"):
        make_train_config("mulsa", "v", vision_hw=(10, 10))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
    assert resolve_device("cpu").type == "cpu"
