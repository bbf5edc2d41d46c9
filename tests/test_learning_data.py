"""Episode interface and window loader (mulsa_drake.learning.episode / .dataset)."""

import numpy as np
import pytest
import torch

from mulsa_drake.learning import preprocess
from mulsa_drake.learning.dataset import (
    POSE_STD_FLOOR,
    FrameSharingBatchSampler,
    RandomBatchSampler,
    WindowConfig,
    WindowDataset,
    keyframe_mask,
    parse_modalities,
    split_by_episode,
)
from mulsa_drake.learning.episode import (
    Episode,
    action_to_class,
    class_to_action,
    num_classes,
    synthetic_episode,
)
from mulsa_drake.learning.testing import tiny_episodes, tiny_window


def indexed_episode(duration_s=4.0, task="packing"):
    """Camera 30 Hz and tactile 15 Hz whose frame i has every pixel = i; 16 kHz ramp audio."""
    ct = np.arange(int(duration_s * 30) + 1) / 30
    tt = np.arange(int(duration_s * 15) + 1) / 15
    at = np.arange(int(duration_s * 10) + 1) / 10
    cam = np.broadcast_to(np.arange(len(ct), dtype=np.uint8)[:, None, None, None],
                          (len(ct), 30, 40, 3)).copy()
    tac = np.broadcast_to(np.arange(len(tt), dtype=np.uint8)[:, None, None, None],
                          (len(tt), 30, 40, 3)).copy()
    rng = np.random.default_rng(0)
    audio = rng.standard_normal(int(duration_s * 16000)).astype(np.float32)
    d = 3 if task == "packing" else 2
    action = rng.integers(-1, 2, size=(len(at), d)).astype(np.int8)
    return Episode(task=task, condition="hard_slanted", episode_id="indexed", camera_times=ct,
                   camera=cam, tactile_times=tt, tactile_left=tac, tactile_right=tac.copy(),
                   audio=audio, audio_rate=16000, action_times=at, action=action)


@pytest.fixture(scope="module")
def indexed():
    ep = indexed_episode()
    return ep, WindowDataset([ep], tiny_window(), "vat", training=False)


@pytest.fixture(scope="module")
def tiny_ds():
    return WindowDataset(tiny_episodes(n=4, duration_s=4.0), tiny_window(), "vat")


# ------------------------------------------------------------------ episode

def test_class_index_formula():
    assert action_to_class(np.array([-1, -1, -1])) == 0
    assert action_to_class(np.array([0, 0, 0])) == 13
    assert action_to_class(np.array([1, 1, 1])) == 26
    assert action_to_class(np.array([1, -1, 0])) == 2 * 9 + 0 * 3 + 1
    assert action_to_class(np.array([0, 1])) == 1 * 3 + 2
    assert num_classes("packing") == 27 and num_classes("pouring") == 9
    for d in (2, 3):
        idx = np.arange(3**d)
        assert np.array_equal(action_to_class(class_to_action(idx, d)), idx)


def test_episode_validation_and_features_round_trip():
    ep = synthetic_episode("pouring", 1, 2.0, camera_wh=(20, 16), tactile_wh=(20, 16))
    assert ep.action.shape[1] == 2
    back = Episode.from_features(ep.to_features())
    assert back.episode_id == ep.episode_id and np.array_equal(back.camera, ep.camera)
    assert np.array_equal(back.proprio["ee_pose"], ep.proprio["ee_pose"])
    with pytest.raises(ValueError, match="action must have shape"):
        ep.replace(task="packing")
    with pytest.raises(ValueError, match="unknown task"):
        ep.replace(task="stacking")
    with pytest.raises(ValueError, match="timestamps"):
        ep.replace(camera_times=ep.camera_times[:-1])


# ------------------------------------------------------------------ windows

def test_window_frames_match_hand_built_index(indexed):
    ep, ds = indexed
    w = ds.window
    # tick 2 (t = 0.2 s): obs times -2.3, -1.8, -1.3, -0.8, -0.3, 0.2 -> first frame repeated
    # tick 30 (t = 3.0 s): obs times 0.5 .. 3.0 every 0.5 s
    # tick 35 (t = 3.5 s): 1.0 .. 3.5
    expected_cam = {2: [0, 0, 0, 0, 0, 6], 30: [15, 30, 45, 60, 75, 90],
                    35: [30, 45, 60, 75, 90, 105]}
    expected_tac = {2: [0, 0, 0, 0, 0, 3], 30: [7, 15, 22, 30, 37, 45],
                    35: [15, 22, 30, 37, 45, 52]}
    for k, cam_idx in expected_cam.items():
        item = ds[k]
        v = item["v"]
        assert v.shape == (6, 3, 24, 32)  # centre crop of the 36 x 27 resize
        want = torch.tensor(cam_idx, dtype=torch.float32) / 255
        assert torch.allclose(v.mean(dim=(1, 2, 3)), want)
        t = item["t"]
        assert t.shape == (6, 6, 24, 32)
        want = 0.5 + torch.tensor(expected_tac[k], dtype=torch.float32) / 255  # frame - first + .5
        assert torch.allclose(t.mean(dim=(1, 2, 3)), want, atol=1 / 255)
        assert int(item["label"]) == int(action_to_class(ep.action[k]))
    # the unique-frame cache holds each referenced frame once
    assert len(ds.caches[0].frames["v"]) == len(np.unique(ds.caches[0].tables["v"]))
    assert w.mel_frames == 50


def test_audio_segments_and_mel_shape(indexed):
    ep, ds = indexed
    _, log_mel, _ = preprocess.get_audio_frontend(ds.window.frontend)
    for k in (2, 30):
        a = ds[k]["a"]
        assert a.shape == (6, 1, 64, 50)
        t_k = ep.action_times[k]
        ends = np.rint((t_k - 0.5 * np.arange(5, -1, -1)) * 16000).astype(int)
        segs = preprocess.audio_segments(ep.audio, ends, 8000)
        ref = torch.from_numpy(np.asarray(log_mel(segs, 16000), np.float32))
        assert torch.allclose(a[:, 0], ref)
    a2 = ds[2]["a"][:, 0]
    silent = float(np.log(1e-8))
    assert torch.allclose(a2[:5], torch.full_like(a2[:5], silent), atol=1e-3)  # before t=0
    assert a2[5].max() > silent + 1  # the last segment holds 0.2 s of signal


def test_private_log_mel_is_64_by_50():
    x = np.random.default_rng(0).standard_normal((3, 8000)).astype(np.float32)
    assert preprocess._private_log_mel_batch(x).shape == (3, 64, 50)


def test_random_crop_in_training_and_centre_crop_otherwise():
    ep = synthetic_episode("packing", 0, 3.0, camera_wh=(40, 30), tactile_wh=(40, 30))
    w = tiny_window()
    ds = WindowDataset([ep], w, "v", training=True)
    cached = ds.caches[0].frames["v"].float() / 255
    rng = np.random.default_rng(3)
    for _ in range(4):
        x = ds.collate([20], rng).inputs["v"].frames
        assert x.shape[1:] == (3, 24, 32) and 0 <= float(x.min()) and float(x.max()) <= 1
    ev = ds.subset([0], training=False)
    x0, y0 = (36 - 32) // 2, (27 - 24) // 2
    b = ev.collate([20], None)
    local = ds.caches[0].tables["v"][20]
    dense = b.dense()["v"][0]
    assert torch.equal(dense, cached[local][:, :, y0:y0 + 24, x0:x0 + 32])
    # training crops vary
    w0 = WindowConfig(**{**w.to_dict(), "color_jitter": 0.0})
    ds0 = WindowDataset([ep], w0, "v", training=True)
    outs = {ds0.collate([20], np.random.default_rng(s)).dense()["v"][0].sum().item()
            for s in range(8)}
    assert len(outs) > 1


def test_frame_sharing_sampler_covers_each_window_once_and_shares_frames(tiny_ds):
    s = FrameSharingBatchSampler(tiny_ds, 32, seed=5, chunk_len=16)
    s.set_epoch(3)
    batches = list(s)
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == list(range(len(tiny_ds)))
    assert len(batches) == len(s)
    s2 = FrameSharingBatchSampler(tiny_ds, 32, seed=5, chunk_len=16)
    s2.set_epoch(3)
    assert [b for b in s2] == batches  # order depends on (seed, epoch) only
    s2.set_epoch(4)
    assert [b for b in s2] != batches
    b = tiny_ds.collate(batches[0])
    naive = 32 * 6
    assert b.num_unique_frames()["v"] <= naive / 3
    r = RandomBatchSampler(tiny_ds, 32, seed=5)
    assert sorted(np.concatenate(list(r)).tolist()) == list(range(len(tiny_ds)))


def test_shared_batch_dense_equals_per_window_items(tiny_ds):
    ev = tiny_ds.subset(range(4), training=False)
    idx = [0, 5, 10, 45, 50]
    b = ev.collate(idx)
    dense = b.dense()
    for row, i in enumerate(idx):
        item = ev[i]
        for m in "vat":
            assert torch.equal(dense[m][row], item[m])
        assert int(b.labels[row]) == int(item["label"])


def test_split_by_episode_is_seeded_and_stratified():
    eps = tiny_episodes(n=8, duration_s=2.0)
    ds = WindowDataset(eps, tiny_window(), "v")
    tr, va = split_by_episode(ds, 0.25, seed=1)
    tr2, va2 = split_by_episode(ds, 0.25, seed=1)
    ids = lambda d: [e.episode_id for e in d.episodes]  # noqa: E731
    assert ids(tr) == ids(tr2) and ids(va) == ids(va2)
    assert not set(ids(tr)) & set(ids(va))
    assert len(va.episodes) == 4  # one of the two episodes of each of 4 conditions
    assert sorted({e.condition for e in va.episodes}) == sorted({e.condition for e in eps})
    assert split_by_episode(ds, 0.0)[1] is None


def test_normalization_stats_per_channel(tiny_ds):
    st = tiny_ds.normalization_stats()
    assert [len(st[m]["mean"]) for m in "vat"] == [3, 1, 6]
    assert all(s > 0 for m in "vat" for s in st[m]["std"])
    # The auxiliary pose target's spread, measured on the episodes' poses; a constant
    # component (here the tool axis) gets the floor instead of a zero std.
    pose = np.concatenate([e.proprio["ee_pose"] for e in tiny_ds.episodes])
    assert np.allclose(st["pose"]["mean"], pose.mean(0), atol=1e-6)
    assert np.allclose(st["pose"]["std"][:3], np.maximum(pose[:, :3].std(0), POSE_STD_FLOOR), rtol=1e-4)
    assert st["pose"]["std"][3:] == [POSE_STD_FLOOR] * 3


def test_bad_inputs_raise_clear_errors(tiny_ds):
    with pytest.raises(ValueError, match="empty dataset"):
        WindowDataset([], tiny_window())
    eps = tiny_episodes(n=1, duration_s=1.0)
    with pytest.raises(ValueError, match="wrong task"):
        WindowDataset(eps, tiny_window(), task="pouring")
    with pytest.raises(ValueError, match="unknown modality letter"):
        WindowDataset(eps, tiny_window(), "vx")
    with pytest.raises(ValueError, match="unknown modality letter"):
        parse_modalities("vad")
    with pytest.raises(ValueError, match="non-empty"):
        parse_modalities("")
    mixed = eps + tiny_episodes("pouring", n=1, duration_s=1.0, seed0=10)
    with pytest.raises(ValueError, match="several tasks"):
        WindowDataset(mixed, tiny_window())
    with pytest.raises(ValueError, match="crop"):
        WindowConfig(camera_resize_wh=(30, 20), camera_crop_wh=(32, 24))
    assert parse_modalities("tav") == "vat"


def test_keyframe_mask_marks_held_decisions_not_one_tick_perturbations():
    # descend, a one-tick DART perturbation in x at tick 3, then at tick 6 the response:
    # slide -x (held) while z regulates the load (one-tick z changes are not decisions).
    a = np.zeros((14, 3), np.int64)
    a[:, 2] = -1
    a[3, 0] = 1
    a[6:, 0] = -1
    a[6:, 2] = [0, 0, 1, 0, 0, 1, 0, 0]
    m = keyframe_mask(a, hold=5, span=3)
    assert np.flatnonzero(m).tolist() == [6, 7, 8]
    assert np.flatnonzero(keyframe_mask(a, hold=5, span=1)).tolist() == [6]
    # soft bump: the push goes on, no decision is visible in the actions
    assert not keyframe_mask(np.tile([0, 0, -1], (20, 1))).any()
    with pytest.raises(ValueError, match="hold and span must be >= 1"):
        keyframe_mask(a, hold=0)
    with pytest.raises(ValueError, match=r"\(K, d\)"):
        keyframe_mask(a[:, 0])


def test_keyframe_weights_per_episode(tiny_ds):
    w = tiny_ds.keyframe_weights(4.0, hold=2, span=1)
    assert [len(x) for x in w] == [c.num_ticks for c in tiny_ds.caches]
    for x, c in zip(w, tiny_ds.caches, strict=True):
        np.testing.assert_array_equal(x, np.where(keyframe_mask(c.actions, 2, 1), 4.0, 1.0))
    with pytest.raises(ValueError, match="keyframe weight must be > 0"):
        tiny_ds.keyframe_weights(0.0)
