"""EpisodeRecorder: everything the sensors and the policy saw and did, on the sim clock.

The recorder is a set of EpisodeLoop observers, each at its stream's own rate
(camera fps, GelSight rate, microphone block rate) plus the 10 Hz policy tick.
Observers run after the events of their instant, so a stream's sample at time t
is the one its sensor took at t. ``record_episode`` runs one episode and returns
its arrays and attributes in the layout of :mod:`mulsa_drake.data.store`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

import mulsa_drake
from mulsa_drake.config import Scenario, dump_scenario
from mulsa_drake.media import AudioRecorder
from mulsa_drake.station import build_station
from mulsa_drake.tasks.common import EpisodeLoop, Outcome


def _pose7(X) -> np.ndarray:
    q = X.rotation().ToQuaternion()
    return np.concatenate([X.translation(), [q.w(), q.x(), q.y(), q.z()]])


class EpisodeRecorder:
    """Observers that record every stream of a station during one EpisodeLoop run."""

    def __init__(self, loop: EpisodeLoop):
        self.loop = loop
        st = self.station = loop.station
        self._d = st.diagram
        self.camera: list[np.ndarray] = []
        self.camera_times: list[float] = []
        self.tactile: dict[str, list] = {k: [] for k in (
            "image_left", "image_right", "pressure_left", "pressure_right", "markers_left", "markers_right",
            "wrench_left", "wrench_right")}
        self.tactile_times: list[float] = []
        self.tactile_image_times: list[float] = []
        self.ticks: dict[str, list] = {k: [] for k in (
            "time", "joint_positions", "joint_velocities", "tcp_pose", "gripper", "action", "executed",
            "command")}
        d = loop.diagram
        # The label: a demonstrator's own action where it perturbs what it executes (DART).
        self._label_port = d.GetOutputPort("policy.expert_action" if d.HasOutputPort("policy.expert_action")
                                           else "policy.action")
        self.privileged: dict[str, list] = {}
        self.audio = AudioRecorder(st) if "microphone" in st.systems else None

    def observers(self) -> list:
        obs = []
        sc = self.station.scenario
        if "camera" in self.station.systems:
            obs.append((sc.camera.fps, self._camera))
        if "gelsight_left" in self.station.systems:
            obs.append((self.station.systems["gelsight_left"].config.frame_rate_hz, self._tactile))
            obs.append((sc.recording.tactile_image_hz, self._tactile_images))
        if self.audio is not None:
            obs.append((self.audio.rate_hz, self.audio))
        return obs

    def _ctx(self, root):
        return self._d.GetMyContextFromRoot(root)

    def _camera(self, root) -> None:
        img = self._d.GetOutputPort("camera.rgb_image").Eval(self._ctx(root))
        self.camera.append(np.array(img.data[:, :, :3], dtype=np.uint8))
        self.camera_times.append(root.get_time())

    def _frame(self, root, side):
        sensor = self.station.systems[f"gelsight_{side}"]
        return sensor.get_frame(sensor.GetMyContextFromRoot(root))

    def _tactile_images(self, root) -> None:
        for side in ("left", "right"):
            f = self._frame(root, side)
            self.tactile[f"image_{side}"].append(np.array(f.image, dtype=np.uint8))
            self.tactile[f"pressure_{side}"].append(np.array(f.pressure_coarse, dtype=np.float32))
        self.tactile_image_times.append(root.get_time())

    def _tactile(self, root) -> None:
        for side in ("left", "right"):
            f = self._frame(root, side)
            self.tactile[f"markers_{side}"].append(np.array(f.markers, dtype=np.float32))
            self.tactile[f"wrench_{side}"].append(np.array(f.wrench, dtype=np.float32))
        self.tactile_times.append(root.get_time())

    def on_tick(self, root) -> None:
        ctx = self._ctx(root)
        d = self._d
        tk = self.ticks
        tk["time"].append(root.get_time())
        tk["joint_positions"].append(np.array(d.GetOutputPort("panda.position_measured").Eval(ctx)))
        tk["joint_velocities"].append(np.array(d.GetOutputPort("panda.velocity_estimated").Eval(ctx)))
        tk["tcp_pose"].append(_pose7(d.GetOutputPort("panda.tcp_pose_measured").Eval(ctx)))
        tk["gripper"].append(np.array(d.GetOutputPort("panda_hand.state_measured").Eval(ctx)[:2]))
        tk["action"].append(np.array(self._label_port.Eval(root)))
        tk["executed"].append(np.array(self.loop.diagram.GetOutputPort("policy.action").Eval(root)))
        tk["command"].append(np.array(d.GetOutputPort("command.step").Eval(ctx)))
        for key, value in self.loop.task.measure(self.station, root).items():
            self.privileged.setdefault(key, []).append(np.asarray(value, dtype=np.float64))

    def arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        if self.camera:
            out["observation.images.camera"] = np.stack(self.camera)
            out["observation.images.camera.timestamp"] = np.asarray(self.camera_times)
        if self.tactile_times:
            t = self.tactile
            out["observation.images.tactile_left"] = np.stack(t["image_left"])
            out["observation.images.tactile_right"] = np.stack(t["image_right"])
            out["observation.images.tactile.timestamp"] = np.asarray(self.tactile_image_times)
            out["observation.tactile.timestamp"] = np.asarray(self.tactile_times)
            for side in ("left", "right"):
                out[f"observation.tactile.pressure_{side}"] = np.stack(t[f"pressure_{side}"])
                out[f"observation.tactile.markers_{side}"] = np.stack(t[f"markers_{side}"])
                out[f"observation.tactile.wrench_{side}"] = np.stack(t[f"wrench_{side}"])
        if self.audio is not None:
            # The block synthesised at the final instant covers time after the end.
            n = int(round(self.loop.context.get_time() * self.audio.sample_rate))
            out["observation.audio"] = self.audio.waveform[:n]
        tk = self.ticks
        out["action.timestamp"] = np.asarray(tk["time"])
        out["action"] = np.asarray(tk["action"]).round().astype(np.int8)
        out["action.executed"] = np.asarray(tk["executed"]).round().astype(np.int8)
        out["action.command"] = np.asarray(tk["command"], dtype=np.float64)
        out["observation.state.joint_positions"] = np.asarray(tk["joint_positions"])
        out["observation.state.joint_velocities"] = np.asarray(tk["joint_velocities"])
        out["observation.state.tcp_pose"] = np.asarray(tk["tcp_pose"])
        out["observation.state.gripper"] = np.asarray(tk["gripper"])
        for key, values in self.privileged.items():
            out[f"privileged.{key}"] = np.stack(values)
        return out


@dataclass
class RecordedEpisode:
    outcome: Outcome
    arrays: dict
    attrs: dict


def condition_of(scenario: Scenario) -> str:
    """The dataset condition of a scenario: the packing base, or ``mass_<g>`` for pouring."""
    if scenario.task == "packing":
        return scenario.packing.base
    return f"mass_{int(round(scenario.pouring.initial_mass_g))}"


def episode_id(scenario: Scenario, seed: int) -> str:
    return f"{condition_of(scenario)}_s{seed:05d}"


def record_episode(scenario: Scenario, seed: int, policy_factory=None, *, policy_name: str = "expert",
                   loop: EpisodeLoop | None = None) -> RecordedEpisode:
    """Runs one episode of ``scenario`` from ``seed`` and records it.

    ``policy_factory(station)`` makes the policy (default: the task's scripted
    expert). Pass a prebuilt ``loop`` to reuse a station across episodes.
    """
    from mulsa_drake.episodes import expert_for, task_for

    if loop is None:
        station = build_station(scenario)
        policy = (policy_factory or expert_for)(station)
        loop = EpisodeLoop(station, policy, task_for(scenario))
    rec = EpisodeRecorder(loop)
    wall0 = time.perf_counter()
    outcome = loop.run(seed, on_tick=rec.on_tick, observers=rec.observers())
    arrays = rec.arrays()
    attrs = episode_attrs(scenario, seed, outcome, policy_name)
    attrs["record_wall_time"] = time.perf_counter() - wall0
    return RecordedEpisode(outcome, arrays, attrs)


def episode_attrs(scenario: Scenario, seed: int, outcome: Outcome, policy_name: str) -> dict:
    from importlib.metadata import version

    sc = scenario
    return {
        "task": sc.task,
        "condition": condition_of(sc),
        "seed": int(seed),
        "policy": policy_name,
        "success": bool(outcome.success),
        "reason": outcome.reason,
        "sim_time": float(outcome.sim_time),
        "wall_time": float(outcome.wall_time),
        "info": outcome.info,
        "rates": {
            "policy_hz": sc.policy_rate_hz,
            "camera_hz": sc.camera.fps if sc.camera.enabled else None,
            "tactile_hz": sc.gelsight.sensor.frame_rate_hz if sc.gelsight.enabled else None,
            "tactile_image_hz": sc.recording.tactile_image_hz if sc.gelsight.enabled else None,
            "tactile_pressure_scale": sc.gelsight.sensor.internal_scale,
            "audio_hz": sc.microphone.sensor.sample_rate if sc.microphone.enabled else None,
        },
        "scenario": dump_scenario(sc),
        "drake_version": version("drake"),
        "mulsa_version": mulsa_drake.__version__,
    }
