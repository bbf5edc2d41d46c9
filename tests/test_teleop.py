"""Keyboard teleop: key presses injected through Meshcat's websocket, as a browser sends them."""

import msgspec
import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams

from mulsa_drake.config import Scenario
from mulsa_drake.data.store import Dataset
from mulsa_drake.teleop import DISCARD, KEYMAPS, PAUSE, SAVE, teleop_episode


def press(meshcat, label: str, times: int = 1) -> None:
    for _ in range(times):
        meshcat._InjectWebsocketMessage(msgspec.msgpack.encode({"type": "button", "name": label}))


def _keys(task):
    return {k.code: k.label for k in KEYMAPS[task]}


def test_teleop_records_the_pressed_keys_and_saves_on_enter(tmp_path):
    sc = Scenario()
    sc.packing.base = "back_flat"
    sc.camera.enabled = False
    sc.gelsight.sensor.image_width, sc.gelsight.sensor.image_height = 80, 60
    sc.gelsight.sensor.pixel_size_mm = 0.3
    params = MeshcatParams()
    params.port = 0
    meshcat = Meshcat(params)
    keys = _keys("packing")
    ticks = []

    def on_tick(ctx):
        k = len(ticks)
        ticks.append(ctx.get_time())
        if k == 2:
            press(meshcat, keys["KeyE"], 6)  # 6 steps down
            press(meshcat, keys["KeyW"], 4)  # 4 steps back
        if k == 12:
            press(meshcat, PAUSE.label)
            press(meshcat, keys["KeyA"], 3)  # queued while paused
        if k == 16:
            press(meshcat, PAUSE.label)
        if k == 24:
            press(meshcat, SAVE.label)

    outcome, saved = teleop_episode(sc, 5, tmp_path / "human", meshcat=meshcat, realtime=False, on_tick=on_tick,
                                    decision_timeout_s=1.0, log=None)
    assert saved == "human_back_flat_s00005" and outcome.reason == "ended_by_user_save"
    rec = Dataset.open(tmp_path / "human").episode(saved)
    a = rec.array("action")
    assert rec.attrs["policy"] == "human"
    # The presses at tick 2 are read by the policy at tick 3: z for 6 ticks, x for 4.
    assert (a[3:9, 2] == -1).all() and (a[:3, 2] == 0).all() and a[9:, 2].tolist().count(-1) == 0
    assert (a[3:7, 0] == 1).all() and (a[7:, 0] == 0).all()
    # Paused from tick 13 to 17: the queued +y steps come after the pause.
    assert (a[13:17, 1] == 0).all() and (a[17:20, 1] == 1).all() and a[:, 1].sum() == 3
    # The same streams as an expert episode.
    for key in ("observation.audio", "observation.images.tactile_left", "action.command",
                "observation.state.tcp_pose"):
        assert key in rec.keys()
    assert np.all(np.diff(rec.array("action.timestamp")) > 0)
    # Live sensor panels (on by default) for the sensors that are on: no camera here.
    for name in ("gelsight_left", "gelsight_right", "microphone", "microphone_level"):
        assert meshcat.HasPath(f"/sensor_panels/{name}")
    assert not meshcat.HasPath("/sensor_panels/camera")


def test_escape_discards(tmp_path):
    sc = Scenario()
    sc.camera.enabled = False
    sc.gelsight.enabled = False
    sc.microphone.enabled = False
    params = MeshcatParams()
    params.port = 0
    meshcat = Meshcat(params)

    def on_tick(ctx):
        if ctx.get_time() > 0.45:
            press(meshcat, DISCARD.label)

    outcome, saved = teleop_episode(sc, 0, tmp_path / "human", meshcat=meshcat, realtime=False, on_tick=on_tick,
                                    decision_timeout_s=0.5, log=None)
    assert saved is None and outcome.reason == "ended_by_user_discard"
    assert not meshcat.HasPath("/sensor_panels/gelsight_left")  # no sensors, no panels
    assert Dataset.open(tmp_path / "human").episode_ids() == []
