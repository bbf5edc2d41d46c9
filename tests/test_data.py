"""Demonstrations: recorder, dataset format, atomic writes and resume, info, view, CLI."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mulsa_drake.config import Scenario, dump_scenario, load_scenario
from mulsa_drake.data.inspect import format_summary, render_episode_video, summarize
from mulsa_drake.data.recorder import episode_id, record_episode
from mulsa_drake.data.store import Dataset, DatasetError


def small_scenario(base="left_flat", time_limit=3.0) -> Scenario:
    """All sensors on, small images, short episodes: what the tests can afford."""
    sc = Scenario()
    sc.packing.base = base
    sc.packing.time_limit = time_limit
    sc.camera.width, sc.camera.height = 64, 48
    sc.gelsight.sensor.image_width, sc.gelsight.sensor.image_height = 80, 60
    sc.gelsight.sensor.pixel_size_mm = 0.3
    return sc.validate()


@pytest.fixture(scope="module")
def recorded():
    sc = small_scenario()
    return sc, record_episode(sc, seed=7)


def test_streams_have_their_rates_and_lengths(recorded):
    sc, rec = recorded
    a = rec.arrays
    T = rec.outcome.sim_time
    assert T == pytest.approx(3.0)
    # Audio: continuous, exactly duration x rate samples (no dropped or duplicated blocks).
    assert a["observation.audio"].shape == (int(round(T * 44100)),)
    # Timestamps monotonic and at the configured rates, starting at 0.
    for key, rate in (("observation.images.camera.timestamp", sc.camera.fps),
                      ("observation.images.tactile.timestamp", sc.recording.tactile_image_hz),
                      ("observation.tactile.timestamp", sc.gelsight.sensor.update_rate_hz),
                      ("action.timestamp", sc.policy_rate_hz)):
        t = a[key]
        assert np.all(np.diff(t) > 0), key
        expected = np.arange(len(t)) / rate + (0.0 if key != "action.timestamp" else 1 / rate)
        assert t == pytest.approx(expected, abs=1e-9), key
    assert a["observation.images.camera"].shape[1:] == (48, 64, 3)
    assert a["observation.images.tactile_left"].shape[1:] == (60, 80, 3)
    assert len(a["observation.images.tactile_left"]) == len(a["observation.images.tactile.timestamp"])
    assert len(a["observation.tactile.markers_left"]) == len(a["observation.tactile.timestamp"])
    K = len(a["action.timestamp"])
    for key in ("action", "action.command", "observation.state.joint_positions", "observation.state.tcp_pose",
                "privileged.depth", "privileged.force"):
        assert len(a[key]) == K, key
    assert set(np.unique(a["action"])) <= {-1, 0, 1}
    # The Cartesian command is the action times the step, one tick later.
    step = sc.packing.step
    assert a["action.command"][1:] == pytest.approx(a["action"][:-1] * step, abs=1e-12)


def test_round_trip_is_identical(recorded, tmp_path):
    sc, rec = recorded
    ds = Dataset.create_or_open(tmp_path / "ds", "packing")
    eid = episode_id(sc, 7)
    ds.write_episode(eid, rec.arrays, rec.attrs)
    back = Dataset.open(tmp_path / "ds").episode(eid)
    arrays = back.arrays()
    assert set(arrays) == set(rec.arrays)
    for k, v in rec.arrays.items():
        assert arrays[k].dtype == v.dtype, k
        np.testing.assert_array_equal(arrays[k], v, err_msg=k)
    assert back.attrs["seed"] == 7 and back.attrs["condition"] == "left_flat"
    assert back.attrs["drake_version"] and back.attrs["mulsa_version"]
    assert load_scenario(data=back.attrs["scenario"]) == sc
    with pytest.raises(DatasetError, match="already exists"):
        ds.write_episode(eid, rec.arrays, rec.attrs)


def test_resimulating_from_stored_seed_and_config_is_bit_identical(recorded):
    sc, rec = recorded
    again = record_episode(load_scenario(data=rec.attrs["scenario"]), seed=rec.attrs["seed"])
    for k, v in rec.arrays.items():
        np.testing.assert_array_equal(again.arrays[k], v, err_msg=k)


def test_info_matches_a_hand_count(tmp_path):
    ds = Dataset.create_or_open(tmp_path / "ds", "packing")
    rng = np.random.default_rng(0)
    hand = {"x": {-1: 0, 0: 0, 1: 0}}
    for i, cond in enumerate(["back_flat", "back_flat", "left_flat"]):
        act = rng.integers(-1, 2, size=(20 + i, 3)).astype(np.int8)
        for v in (-1, 0, 1):
            hand["x"][v] += int((act[:, 0] == v).sum())
        ds.write_episode(f"{cond}_s{i:05d}", {"action": act, "action.timestamp": np.arange(len(act)) / 10.0},
                         {"condition": cond, "success": True, "sim_time": 10.0 + i, "task": "packing"})
    ds.write_failure("left_flat_s00009", {"condition": "left_flat", "seed": 9, "success": False})
    s = summarize(Dataset.open(tmp_path / "ds"))
    assert s["episodes"] == 3
    assert s["conditions"]["back_flat"]["episodes"] == 2
    assert s["conditions"]["left_flat"]["failed_attempts"] == 1
    assert s["conditions"]["left_flat"]["success_rate"] == pytest.approx(0.5)
    assert s["conditions"]["back_flat"]["duration_mean_s"] == pytest.approx(10.5)
    assert s["success_rate"] == pytest.approx(3 / 4)
    assert s["action_histogram"]["x"] == {str(k): v for k, v in hand["x"].items()}
    assert "back_flat" in format_summary(s)


def test_view_writes_a_video_and_wav(recorded, tmp_path):
    sc, rec = recorded
    ds = Dataset.create_or_open(tmp_path / "ds", "packing")
    ds.write_episode("left_flat_s00007", rec.arrays, rec.attrs)
    import cv2

    from mulsa_drake.audio import read_wav
    from mulsa_drake.data.inspect import export_wav

    path = render_episode_video(ds.episode(0), tmp_path / "ep.mp4")
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 31  # 3 s at 10 fps, both ends
    audio, rate = read_wav(export_wav(ds.episode(0), tmp_path / "ep.wav"))
    assert rate == 44100 and len(audio) == len(rec.arrays["observation.audio"])


def _collect_cmd(out, scenario_path, extra=()):
    return [sys.executable, "-m", "mulsa_drake.cli", "collect", "packing", "--demos-per-base", "2",
            "--bases", "back_flat", "left_flat", "--out", str(out), "--workers", "2", "--keep-failed",
            "--scenario", str(scenario_path), "--no-progress", *extra]


def _check_readable(root) -> list[str]:
    ds = Dataset.open(root)
    ids = ds.episode_ids()
    for eid in ids:
        rec = ds.episode(eid)
        arrays = rec.arrays()
        assert arrays["action"].shape[0] == arrays["action.timestamp"].shape[0]
        assert arrays["observation.audio"].shape[0] == int(round(rec.attrs["sim_time"] * 44100))
    return ids


def test_sigkill_during_collection_never_corrupts_and_resume_completes(tmp_path):
    scenario_path = tmp_path / "small.yaml"
    scenario_path.write_text(dump_scenario(small_scenario(time_limit=2.0)))
    out = tmp_path / "ds"
    seen = []
    for delay in (6.0, 9.0, 12.0):  # kill while workers simulate / write
        proc = subprocess.Popen(_collect_cmd(out, scenario_path), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        if (out / "dataset.json").exists():
            seen.append(_check_readable(out))
    done = subprocess.run(_collect_cmd(out, scenario_path), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    ids = _check_readable(out)
    assert ids == sorted(["back_flat_s00000", "back_flat_s00001", "left_flat_s00000", "left_flat_s00001"])
    assert not [p for p in (out / "episodes").iterdir() if p.name.startswith(".tmp-")]
    for earlier in seen:  # nothing that was complete ever disappeared or changed id
        assert set(earlier) <= set(ids)


def test_collect_rejects_bad_input_and_writes_nothing(tmp_path):
    not_ds = tmp_path / "photos"
    not_ds.mkdir()
    (not_ds / "cat.jpg").write_bytes(b"x")
    cases = [
        (["collect", "packing", "--out", str(not_ds)], "not a mulsa_drake dataset"),
        (["collect", "packing", "--demos-per-base", "0", "--out", str(tmp_path / "a")], "positive integer"),
        (["collect", "sorting", "--out", str(tmp_path / "b")], "invalid choice: 'sorting'"),
        (["collect", "packing", "--bases", "round", "--out", str(tmp_path / "c")], "invalid choice: 'round'"),
        (["collect", "packing", "--driver", str(tmp_path / "no_run"), "--out", str(tmp_path / "d")],
         "no checkpoint"),
        (["collect", "packing", "--seed-offset", "-1", "--out", str(tmp_path / "e")], "non-negative"),
    ]
    for args, fragment in cases:
        out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", *args], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 2, args
        assert fragment in out.stderr, (args, out.stderr)
        assert "Traceback" not in out.stderr
    assert sorted(p.name for p in not_ds.iterdir()) == ["cat.jpg"]
    assert not any((tmp_path / d).exists() for d in "abcde")


def test_dataset_of_another_task_is_refused(tmp_path):
    Dataset.create_or_open(tmp_path / "ds", "pouring")
    with pytest.raises(DatasetError, match="holds task 'pouring'"):
        Dataset.create_or_open(tmp_path / "ds", "packing")
    out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "dataset", "info", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not a mulsa_drake dataset" in out.stderr
    info = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "dataset", "info", str(tmp_path / "ds"),
                           "--json"], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and json.loads(info.stdout)["episodes"] == 0
