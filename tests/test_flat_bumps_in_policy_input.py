"""Which modality tells the two flat bumps apart, measured in the policy's own input.

The paper: "the tactile signal can be very important to distinguish the two flat bumps";
vision cannot (the base's walls hide the pocket) and neither can sound (both shelves are the
same printed plastic). Here that is checked on expert demonstrations through the training
loader (``WindowDataset``, the quick preset's window, the frames a policy is fed): at the
response's first tick, the tick the policy must choose -x (back flat) or -y (left flat), a
linear read-out of the latest frame of one modality, fitted on the other episodes
(leave-one-episode-out ridge regression on the pixels), labels the base of every held-out
episode from touch and of no more than 3 in 4 from the camera or the microphone.

Touch carries it because the left shelf supports the peg's tip off its axis towards one pad,
so the two pads share the support unequally (tests/test_gelsight_station.py, docs/gelsight.md),
and the expert always lands the peg with its axis off the shelf (the shelves' edges lie
``geometry.FLAT_SHELF_EDGE`` past the pocket's centre, beyond the alignment spread).
"""

from __future__ import annotations

import numpy as np
import pytest

from mulsa_drake.config import Scenario
from mulsa_drake.data.collect import collect
from mulsa_drake.data.training import load_training_episodes
from mulsa_drake.learning.dataset import WindowDataset
from mulsa_drake.learning.train import make_train_config

FLAT = ("back_flat", "left_flat")
DEMOS_PER_BASE = 4
SETTLED = 20  # ticks: the response never starts this early (alignment and descent come first)


def response_onset(actions: np.ndarray) -> int | None:
    """First tick whose label starts a lateral move held for 5 ticks (the expert's response)."""
    for t in range(SETTLED, len(actions) - 5):
        for i in (0, 1):
            if actions[t - 1, i] == 0 and actions[t, i] != 0 and np.all(actions[t:t + 5, i] == actions[t, i]):
                return t
    return None


@pytest.fixture(scope="module")
def onset_inputs(tmp_path_factory):
    """{modality: (features (E, n), label (E,) +1 left / -1 back)} at each episode's onset."""
    out = tmp_path_factory.mktemp("flat_demos")
    sc = Scenario()
    sc.task = "packing"
    collect(sc.validate(), list(FLAT), DEMOS_PER_BASE, out, workers=1, progress=False)
    window = make_train_config("mulsa", "vat", quick=True).window
    episodes = load_training_episodes(out, camera_wh=window.camera_resize_wh,
                                      tactile_wh=window.tactile_resize_wh)
    assert sorted(ep.condition for ep in episodes) == sorted(FLAT * DEMOS_PER_BASE)
    feats = {m: [] for m in "vat"}
    labels = []
    for ep in episodes:
        t0 = response_onset(ep.action.astype(int))
        assert t0 is not None, f"{ep.condition}: no lateral response in the labels"
        expected = (-1, 0) if ep.condition == "back_flat" else (0, -1)
        assert tuple(int(v) for v in ep.action[t0, :2]) == expected
        batch = WindowDataset([ep], window, "vat", "packing", training=False).collate([t0])
        for m in "vat":
            feats[m].append(batch.inputs[m].dense()[0, -1].reshape(-1).numpy().astype(np.float64))
        labels.append(1.0 if ep.condition == "left_flat" else -1.0)
    y = np.array(labels)
    return {m: (np.stack(f), y) for m, f in feats.items()}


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


def test_only_touch_tells_the_flat_bumps_apart_at_the_response(onset_inputs):
    n = {m: leave_one_out_correct(*onset_inputs[m]) for m in "vat"}
    total = len(onset_inputs["t"][1])
    msg = f"held-out episodes labelled correctly (of {total}): {n}"
    assert n["t"] == total, msg
    assert n["v"] <= 0.75 * total and n["a"] <= 0.75 * total, msg
    print("\n" + msg)
