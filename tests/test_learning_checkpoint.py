"""Checkpoints (mulsa_drake.learning.checkpoint) and streaming inference."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from mulsa_drake.learning.checkpoint import load_checkpoint, read_meta, save_checkpoint
from mulsa_drake.learning.dataset import WindowDataset, latest_frame_index
from mulsa_drake.learning.episode import synthetic_episode
from mulsa_drake.learning.inference import ObservationPreprocessor, StreamingPolicy
from mulsa_drake.learning.models import build_model
from mulsa_drake.learning.testing import tiny_episodes, tiny_model_config, tiny_window


@pytest.fixture(scope="module")
def trained_like():
    """A model with non-trivial weights, BN statistics and normalisation."""
    torch.manual_seed(0)
    ds = WindowDataset(tiny_episodes(n=1, duration_s=3.0), tiny_window(), "vat")
    model = build_model(tiny_model_config("mulsa", "vat", aux_pose_head=True))
    model.set_normalization(ds.normalization_stats())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    for b in ds.iter_batches(16, shuffle=True, seed=0):
        out = model(b.inputs)
        loss = out.logits.logsumexp(-1).mean() + out.pose.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        break
    model.eval()
    return ds, model, opt


def test_round_trip_reproduces_logits_exactly(tmp_path, trained_like):
    ds, model, opt = trained_like
    js = save_checkpoint(tmp_path / "ck", model, window_config=ds.window, dataset_hash=ds.hash,
                         frontends=ds.frontends, optimizer=opt, train_state={"epoch": 1})
    assert js.name == "ck.json" and (tmp_path / "ck.safetensors").is_file()
    assert not list(tmp_path.glob("*.tmp"))
    ck = load_checkpoint(tmp_path / "ck", expected_config=model.config,
                         expected_input_shapes=model.config.input_shapes(),
                         expected_window=ds.window)
    b = ds.subset([0], training=False).collate(list(range(12)))
    with torch.no_grad():
        a, c = model(b.inputs), ck.model(b.inputs)
    assert torch.equal(a.logits, c.logits) and torch.equal(a.attention, c.attention)
    assert ck.normalization == model.normalization()
    assert ck.window_config == ds.window and ck.train_state == {"epoch": 1}
    meta = read_meta(tmp_path / "ck.json")
    assert meta["task"] == "packing" and meta["action_dims"] == 3 and meta["num_classes"] == 27
    assert meta["dataset_hash"] == ds.hash
    # optimizer state restores exactly
    opt2 = torch.optim.AdamW(ck.model.parameters(), lr=1e-3)
    ck.restore_optimizer(opt2)
    s1, s2 = opt.state_dict(), opt2.state_dict()
    for pid in s1["state"]:
        for k, v in s1["state"][pid].items():
            assert torch.equal(v, s2["state"][pid][k])


def test_mismatching_checkpoint_is_refused(tmp_path, trained_like):
    ds, model, _ = trained_like
    save_checkpoint(tmp_path / "ck", model, window_config=ds.window)
    other = dataclasses.replace(model.config, feature_dim=32)
    with pytest.raises(ValueError, match="'feature_dim' is 16 but expected 32"):
        load_checkpoint(tmp_path / "ck", expected_config=other)
    with pytest.raises(ValueError, match=r"input_shapes\['v'\]"):
        load_checkpoint(tmp_path / "ck", expected_input_shapes={**model.config.input_shapes(),
                                                                "v": (6, 3, 96, 128)})
    with pytest.raises(ValueError, match="camera_crop_wh"):
        load_checkpoint(tmp_path / "ck",
                        expected_window=dataclasses.replace(ds.window, camera_crop_wh=(30, 24)))
    # a sidecar edited to claim another architecture no longer matches the tensors
    meta = json.loads((tmp_path / "ck.json").read_text())
    meta["model_config"]["feature_dim"] = 32
    (tmp_path / "ck.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="has shape"):
        load_checkpoint(tmp_path / "ck")
    # torn pair: weights replaced without the sidecar
    save_checkpoint(tmp_path / "ck2", model)
    other_model = build_model(model.config)
    save_checkpoint(tmp_path / "ck3", other_model)
    (tmp_path / "ck3.safetensors").replace(tmp_path / "ck2.safetensors")
    with pytest.raises(ValueError, match="sha256"):
        load_checkpoint(tmp_path / "ck2")
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing")


def test_streaming_policy_matches_window_loader(trained_like):
    """Online preprocessing + per-frame embedding cache == offline windows (eval)."""
    ds, model, _ = trained_like
    ep = ds.episodes[0]
    ev = ds.subset([0], training=False)
    pre = ObservationPreprocessor(ds.window, ds.frontends)
    cached = StreamingPolicy(model, use_cache=True)
    plain = StreamingPolicy(model, use_cache=False)
    compare = list(range(0, len(ep.action_times), 3))
    with torch.no_grad():
        ref = model(ev.collate(compare).inputs).logits
    rows = {k: r for r, k in enumerate(compare)}
    for k, t in enumerate(ep.action_times.tolist()):  # the policy sees every tick
        ci = latest_frame_index(ep.camera_times, np.array([t]))[0]
        ti = latest_frame_index(ep.tactile_times, np.array([t]))[0]
        obs = pre(camera=ep.camera[ci], tactile_left=ep.tactile_left[ti],
                  tactile_right=ep.tactile_right[ti],
                  audio=ep.audio[:int(round(t * ep.audio_rate))], audio_rate=ep.audio_rate)
        a = cached.step(t, obs).logits[0]
        b = plain.step(t, obs).logits[0]
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        if k in rows:
            torch.testing.assert_close(a, ref[rows[k]], rtol=1e-4, atol=1e-4)
    n = len(ep.action_times)
    assert cached.encoder_calls == 3 * n  # one encoder pass per modality per tick
    assert plain.encoder_calls == 3 * 6 * n


def test_online_audio_at_44k_matches_loader():
    """Tail-only resampling on the episode's output grid == the loader's full resampling,
    except for the last frame, which the offline (non-causal) filter sees past t."""
    ep = synthetic_episode("packing", 2, 3.0, camera_wh=(40, 30), tactile_wh=(40, 30),
                           audio_rate=44100)
    ds = WindowDataset([ep], tiny_window(), "a", training=False)
    pre = ObservationPreprocessor(ds.window, ds.frontends)
    for k in (3, 17, 30):
        t = float(ep.action_times[k])
        online = pre.audio(ep.audio[:int(round(t * 44100))], 44100)[0]
        offline = ds[k]["a"][-1, 0]
        torch.testing.assert_close(online[:, :-1], offline[:, :-1], rtol=1e-3, atol=1e-3)
        if t < 1.0:
            continue
        # the same from a ring buffer that starts later in the episode (at 0.07 s)
        s0 = 441 * 7
        ring = pre.audio(ep.audio[s0:int(round(t * 44100))], 44100, start_sample=s0)[0]
        torch.testing.assert_close(ring, online, rtol=1e-4, atol=1e-4)
