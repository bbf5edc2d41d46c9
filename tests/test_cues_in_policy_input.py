"""Which modality carries each packing decision, measured in the policy's own input.

The paper: "the tactile signal can be very important to distinguish the two flat bumps"
(vision cannot: the base's walls hide the pocket; sound cannot: both shelves are the same
printed plastic), and the hard and soft slanted bumps "look and feel alike but sound
different". Here both are checked on expert demonstrations through the training loader
(``WindowDataset``, the quick preset's window, the frames a policy is fed): a linear
read-out of the latest frame of one modality, fitted on the other episodes
(leave-one-episode-out ridge regression on the pixels), labels the held-out episode's base.

* Flat bumps, at the response's first tick (the tick the policy must choose -x for back
  flat or -y for left flat): touch labels all but at most one episode, the camera and the
  microphone no more than 3 in 4. Touch carries it because the left shelf supports the peg's tip off its
  axis towards one pad, so the two pads share the support unequally
  (tests/test_gelsight_station.py, docs/gelsight.md), and the expert always lands the peg
  with its axis off the shelf (the shelves' edges lie ``geometry.FLAT_SHELF_EDGE`` past the
  pocket's centre, beyond the alignment spread).
* Slanted bumps, 0.3 s after the first touch (before the expert's hard-slanted response at
  2 N): the microphone labels every episode (a hard wedge rings, the sponge thuds), the
  camera no more than 3 in 4. Touch is not asserted: at equal load the two feel alike
  (tests/test_gelsight_station.py), but the sponge loads the peg more slowly, which a
  read-out a few tenths of a second later does find (docs/reproduce.md, session 9).
* Slanted bumps, at the first touch: the rigid wedge loads the peg within the tick of the
  touch and shows in the tactile input the tick after it; the sponge does not (the reason
  V+T need not confuse the two here: docs/reproduce.md, session 24).
"""

from __future__ import annotations

import numpy as np
import pytest

from mulsa_drake.config import Scenario
from mulsa_drake.data.collect import collect
from mulsa_drake.data.store import Dataset
from mulsa_drake.data.training import load_training_episodes
from mulsa_drake.learning.dataset import WindowDataset
from mulsa_drake.learning.train import make_train_config

FLAT = ("back_flat", "left_flat")
SLANTED = ("hard_slanted", "soft_slanted")
DEMOS_PER_BASE = 4
SETTLED = 20  # ticks: the response never starts this early (alignment and descent come first)
TOUCH_N = 0.05  # first touch: |object.force_W| over this (privileged.force, N)
AFTER_TOUCH = 0.3  # s: the slanted read-out, before the expert responds at 2 N on the hard wedge


def response_onset(actions: np.ndarray) -> int | None:
    """First tick whose label starts a lateral move held for 5 ticks (the expert's response)."""
    for t in range(SETTLED, len(actions) - 5):
        for i in (0, 1):
            if actions[t - 1, i] == 0 and actions[t, i] != 0 and np.all(actions[t:t + 5, i] == actions[t, i]):
                return t
    return None


def first_touch_time(record) -> float:
    """Time (s) of the first action tick whose bump contact force exceeds TOUCH_N."""
    force, times = record.array("privileged.force"), record.array("action.timestamp")
    assert (force > TOUCH_N).any(), f"{record.episode_id}: the peg never touched the bump"
    return float(times[int(np.argmax(force > TOUCH_N))])


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """(training episodes, stored records by id, quick window): DEMOS_PER_BASE expert
    demonstrations of each flat and slanted base."""
    out = tmp_path_factory.mktemp("demos")
    sc = Scenario()
    sc.task = "packing"
    collect(sc.validate(), list(FLAT + SLANTED), DEMOS_PER_BASE, out, workers=1, progress=False)
    window = make_train_config("mulsa", "vat", quick=True).window
    episodes = load_training_episodes(out, camera_wh=window.camera_resize_wh,
                                      tactile_wh=window.tactile_resize_wh)
    assert sorted(ep.condition for ep in episodes) == sorted((FLAT + SLANTED) * DEMOS_PER_BASE)
    records = {rec.episode_id: rec for rec in Dataset.open(out).episodes()}
    return episodes, records, window


@pytest.fixture(scope="module")
def decision_inputs(demos):
    """{pair: {modality: (features (E, n), label (E,) +1 for the pair's first base, else -1)}}: each
    episode's latest frame at its decision (flat: response onset; slanted: first touch + 0.3 s)."""
    episodes, records, window = demos
    inputs = {}
    for pair in (FLAT, SLANTED):
        feats, labels = {m: [] for m in "vat"}, []
        for ep in (e for e in episodes if e.condition in pair):
            if pair is FLAT:
                tick = response_onset(ep.action.astype(int))
                assert tick is not None, f"{ep.condition}: no lateral response in the labels"
                expected = (-1, 0) if ep.condition == "back_flat" else (0, -1)
                assert tuple(int(v) for v in ep.action[tick, :2]) == expected
            else:
                t = first_touch_time(records[ep.episode_id]) + AFTER_TOUCH
                tick = int(np.searchsorted(ep.action_times, t))
                assert tick < len(ep.action_times), f"{ep.episode_id} ends before {t:.2f} s"
            batch = WindowDataset([ep], window, "vat", "packing", training=False).collate([tick])
            for m in "vat":
                feats[m].append(batch.inputs[m].dense()[0, -1].reshape(-1).numpy().astype(np.float64))
            labels.append(1.0 if ep.condition == pair[0] else -1.0)
        inputs[pair] = {m: (np.stack(f), np.array(labels)) for m, f in feats.items()}
    return inputs


def leave_one_out_correct(x: np.ndarray, y: np.ndarray, ridge: float = 10.0) -> int:
    """Held-out episodes a ridge read-out (fitted on the others, dual form) labels correctly."""
    correct = 0
    for k in range(len(y)):
        train = np.arange(len(y)) != k
        mean = x[train].mean(0)
        a = x[train] - mean
        # No intercept: left out of a balanced set, an episode's own class is the minority of
        # the rest, and a fitted offset would vote against it whenever the pixels say nothing.
        w = a.T @ np.linalg.solve(a @ a.T + ridge * np.eye(len(a)), y[train])
        correct += int(np.sign((x[k] - mean) @ w) == y[k])
    return correct


def _correct(inputs) -> tuple[dict, int]:
    n = {m: leave_one_out_correct(*inputs[m]) for m in "vat"}
    return n, len(inputs["t"][1])


def test_only_touch_tells_the_flat_bumps_apart_at_the_response(decision_inputs):
    n, total = _correct(decision_inputs[FLAT])
    msg = f"flat bumps, held-out episodes labelled correctly (of {total}): {n}"
    # The reference of the tactile difference is a real, noisy frame (the episode's first,
    # already grasping): measured touch 7 of 8 (8 of 8 on 20 demonstrations in session 8's
    # probe, when the first frame was a noise-free no-contact placeholder).
    assert n["t"] >= total - 1 and n["t"] > max(n["v"], n["a"]), msg
    assert n["v"] <= 0.75 * total and n["a"] <= 0.75 * total, msg
    print("\n" + msg)


def test_sound_tells_hard_from_soft_slanted_after_first_touch(decision_inputs):
    n, total = _correct(decision_inputs[SLANTED])
    msg = f"slanted bumps, held-out episodes labelled correctly (of {total}): {n}"
    assert n["a"] == total, msg
    assert n["v"] <= 0.75 * total, msg
    print("\n" + msg)


def test_the_rigid_wedge_is_felt_at_the_first_touch_and_the_sponge_is_not(demos):
    """Why V+T need not confuse the slanted bumps here (finding 5, docs/reproduce.md, session 24).

    The wedge is rigid: in the 0.1 s tick in which the peg meets it, the felt load jumps to
    the arm's stiffness times the overshoot (0.12-1.83 N over run 40's 10 seeds). The
    sponge yields: its first tick over TOUCH_N carries 0.05-0.07 N. So at the first touch the
    wedge already shows in the policy's own tactile input, the tick after it clearly above
    the frame-to-frame sensor noise, while the sponge's frames change by no more than that
    noise; a reaction one tick after the click is a reaction by touch."""
    episodes, records, window = demos
    load, change, noise = {}, {}, {}
    for ep in (e for e in episodes if e.condition in SLANTED):
        force = records[ep.episode_id].array("privileged.force")
        tick = int(np.argmax(force > TOUCH_N))
        assert tick >= SETTLED, f"{ep.episode_id}: touched the bump at tick {tick}, before the descent"
        batch = WindowDataset([ep], window, "t", "packing", training=False).collate(
            [tick - 2, tick - 1, tick + 1])
        frames = batch.inputs["t"].dense()[:, -1].numpy().astype(np.float64) * 255.0  # grey levels
        load.setdefault(ep.condition, []).append(float(force[tick]))
        noise.setdefault(ep.condition, []).append(float(np.abs(frames[1] - frames[0]).mean()))
        change.setdefault(ep.condition, []).append(float(np.abs(frames[2] - frames[1]).mean()))
    hard, soft = SLANTED
    msg = (f"first-touch load N {load}; tactile change over the touch (grey levels, mean abs) {change}; "
           f"frame-to-frame noise {noise}")
    # Measured (seeds 0-3): load wedge 0.31-1.83 N, sponge 0.055-0.070 N; change wedge
    # 2.37-7.99, sponge 1.32-1.35, noise 1.30-1.33 grey levels.
    assert min(load[hard]) > 3.0 * max(load[soft]), msg
    assert max(load[soft]) < 0.1, msg
    assert min(c - n for c, n in zip(change[hard], noise[hard])) > 0.5, msg
    assert max(c - n for c, n in zip(change[soft], noise[soft])) < 0.2, msg
    print("\n" + msg)
