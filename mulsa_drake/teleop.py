"""Keyboard teleoperation in Meshcat, like the paper's human demonstrators.

Keys (Meshcat buttons with key codes; the button labels in the Meshcat panel are
the key map):

    packing   W / S   +x / -x (back / front)     A / D   +y / -y (left / right)
              Q / E   +z / -z (up / down)
    pouring   D / A   +x / -x                     Q / E   +phi (pour) / -phi (back)
    both      Space   pause / resume   Enter   end and save   Escape   end and discard

Each key press moves one step (one 10 Hz tick) along its axis; held keys repeat.
The episode also ends when the task ends (success or failure); it is then saved
on Enter or discarded on Escape. Recorded episodes use the expert's format.

Live sensor panels (``panels=True``, the default; ``mulsa teleop ... --no-panels``
turns them off): beside the robot, on the right of the default Meshcat view, the
camera image, both GelSight tactile images and the microphone's scrolling log-mel
spectrogram with a level meter, refreshed at 5 Hz under ``/sensor_panels`` (see
mulsa_drake.sensor_panels). Disabled sensors have no panel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem


@dataclass(frozen=True)
class Key:
    label: str  # button label shown in Meshcat
    code: str  # javascript KeyboardEvent.code
    axis: int | None = None  # action dimension, or None for a command key
    sign: int = 0


KEYMAPS = {
    "packing": [
        Key("W: +x (back)", "KeyW", 0, +1), Key("S: -x (front)", "KeyS", 0, -1),
        Key("A: +y (left)", "KeyA", 1, +1), Key("D: -y (right)", "KeyD", 1, -1),
        Key("Q: +z (up)", "KeyQ", 2, +1), Key("E: -z (down)", "KeyE", 2, -1),
    ],
    "pouring": [
        Key("D: +x", "KeyD", 0, +1), Key("A: -x", "KeyA", 0, -1),
        Key("Q: +phi (pour)", "KeyQ", 1, +1), Key("E: -phi (back)", "KeyE", 1, -1),
    ],
}
PAUSE = Key("Space: pause / resume", "Space")
SAVE = Key("Enter: end and save", "Enter")
DISCARD = Key("Escape: end and discard", "Escape")


class KeyboardTeleopPolicy(LeafSystem):
    """Turns Meshcat key presses into discrete actions at the policy rate.

    State (abstract): the click counts seen so far, the queue of pending steps per
    axis, paused flag and the end request ("save" / "discard" / None). Output
    ``action`` (d).
    """

    def __init__(self, meshcat, task: str, rate_hz: float = 10.0):
        super().__init__()
        if task not in KEYMAPS:
            raise ValueError(f"no key map for task {task!r}; allowed: {', '.join(KEYMAPS)}")
        self.meshcat = meshcat
        self.keys = KEYMAPS[task]
        self.d = 1 + max(k.axis for k in self.keys)
        for k in self.keys + [PAUSE, SAVE, DISCARD]:
            meshcat.AddButton(k.label, k.code)
        self._mem = self.DeclareAbstractState(AbstractValue.Make(self._fresh()))
        self._action = self.DeclareDiscreteState(self.d)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("action", self._action)

    def _fresh(self) -> dict:
        counts = {k.label: self.meshcat.GetButtonClicks(k.label) for k in self.keys + [PAUSE, SAVE, DISCARD]}
        return {"counts": counts, "queue": [0] * self.d, "paused": False, "end": None}

    def reset(self, context, seed: int = 0) -> None:
        context.get_mutable_abstract_state(int(self._mem)).set_value(self._fresh())
        context.get_mutable_discrete_state(self._action).SetFromVector(np.zeros(self.d))

    def end_request(self, context) -> str | None:
        return context.get_abstract_state(int(self._mem)).get_value()["end"]

    def _new_clicks(self, mem, key: Key) -> int:
        n = self.meshcat.GetButtonClicks(key.label)
        new = n - mem["counts"][key.label]
        mem["counts"][key.label] = n
        return max(0, new)

    def _update(self, context, state):
        old = context.get_abstract_state(int(self._mem)).get_value()
        mem = {"counts": dict(old["counts"]), "queue": list(old["queue"]), "paused": old["paused"],
               "end": old["end"]}
        for k in self.keys:
            mem["queue"][k.axis] += k.sign * self._new_clicks(mem, k)
        if self._new_clicks(mem, PAUSE) % 2:
            mem["paused"] = not mem["paused"]
        if self._new_clicks(mem, SAVE):
            mem["end"] = "save"
        elif self._new_clicks(mem, DISCARD):
            mem["end"] = "discard"
        a = np.zeros(self.d)
        if not mem["paused"] and mem["end"] is None:
            q = np.asarray(mem["queue"])
            a = np.sign(q)
            mem["queue"] = (q - a).astype(int).tolist()
        state.get_mutable_abstract_state(int(self._mem)).set_value(mem)
        state.get_mutable_discrete_state(self._action).SetFromVector(a)


class TeleopTask:
    """Wraps a task: the episode also ends on Enter / Escape."""

    def __init__(self, task, policy: KeyboardTeleopPolicy):
        self.task = task
        self.policy = policy

    def reset(self, station, root_context, seed):
        return self.task.reset(station, root_context, seed)

    def time_limit(self, station):
        return self.task.time_limit(station)

    def measure(self, station, root_context):
        return self.task.measure(station, root_context)

    def check(self, station, root_context):
        from mulsa_drake.tasks.common import Outcome

        end = self.policy.end_request(self.policy.GetMyContextFromRoot(root_context))
        if end is not None:
            out = self.task.check(station, root_context)
            return out or Outcome(False, f"ended_by_user_{end}")
        return self.task.check(station, root_context)


def wait_for_decision(meshcat, policy: KeyboardTeleopPolicy, root_context, timeout_s: float = 120.0) -> bool:
    """After the episode: Enter saves (True), Escape discards (False)."""
    end = policy.end_request(policy.GetMyContextFromRoot(root_context))
    if end is not None:
        return end == "save"
    mem = policy.GetMyContextFromRoot(root_context).get_abstract_state(int(policy._mem)).get_value()
    seen_save, seen_discard = mem["counts"][SAVE.label], mem["counts"][DISCARD.label]
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if meshcat.GetButtonClicks(SAVE.label) > seen_save:
            return True
        if meshcat.GetButtonClicks(DISCARD.label) > seen_discard:
            return False
        time.sleep(0.05)
    return False


def teleop_episode(scenario, seed: int, out, *, meshcat=None, realtime: bool = True, on_tick=None,
                   decision_timeout_s: float = 120.0, log=print, panels: bool = True,
                   panels_hz: float = 5.0):
    """Runs one keyboard-teleoperated episode and saves it to the dataset ``out`` on Enter.

    ``panels``: draw the live sensor panels (at ``panels_hz``) in the Meshcat scene.
    """
    from mulsa_drake.data.recorder import EpisodeRecorder, episode_attrs, episode_id
    from mulsa_drake.data.store import Dataset
    from mulsa_drake.episodes import start_meshcat, task_for
    from mulsa_drake.sensor_panels import add_sensor_panels
    from mulsa_drake.station import build_station
    from mulsa_drake.tasks.common import EpisodeLoop

    ds = Dataset.create_or_open(out, scenario.task, {"created_by": "mulsa teleop"})
    meshcat = meshcat or start_meshcat()
    station = build_station(scenario, meshcat=meshcat)
    policy = KeyboardTeleopPolicy(meshcat, scenario.task, scenario.policy_rate_hz)

    def add_panels(builder, station_system):
        add_sensor_panels(builder, station_system, meshcat, scenario, publish_hz=panels_hz)

    loop = EpisodeLoop(station, policy, TeleopTask(task_for(scenario), policy),
                       add_systems=add_panels if panels else None)
    if realtime:
        loop.simulator.set_target_realtime_rate(1.0)
    if log:
        log(f"teleop: open {meshcat.web_url()} and use the keys listed in the controls panel"
            + ("; live sensor panels are beside the robot" if panels else ""))
    rec = EpisodeRecorder(loop)

    def tick(ctx):
        rec.on_tick(ctx)
        if on_tick is not None:
            on_tick(ctx)

    outcome = loop.run(seed, on_tick=tick, observers=rec.observers())
    if log:
        log(f"teleop: episode ended ({outcome.reason}); Enter saves, Escape discards")
    save = wait_for_decision(meshcat, policy, loop.context, decision_timeout_s)
    eid = f"human_{episode_id(scenario, seed)}"
    if save:
        attrs = episode_attrs(scenario, seed, outcome, "human")
        ds.write_episode(eid, rec.arrays(), attrs)
    return outcome, (eid if save else None)
