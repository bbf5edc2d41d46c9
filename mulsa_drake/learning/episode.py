"""In-memory episode: the interface between the dataset store and the learning code.

An :class:`Episode` holds one demonstration with every sensor stream at its own rate and
the 10 Hz discrete action labels. The on-disk store (zarr, ``mulsa_drake/data``) produces
exactly this; the learning code never reads files itself.

Feature keys follow LeRobot's namespacing (``observation.images.camera``, ``action``...);
:data:`FEATURE_KEYS` maps each dataclass field to its namespaced key, and
:meth:`Episode.to_features` / :meth:`Episode.from_features` convert.

Action classes (the joint 3^d index, first axis most significant)::

    class = sum_i (a_i + 1) * 3**(d - 1 - i),   a_i in {-1, 0, +1}

packing (x, y, z): (-1,-1,-1) -> 0, (0,0,0) -> 13, (+1,+1,+1) -> 26;
pouring (x, phi): (-1,-1) -> 0, (0,0) -> 4, (+1,+1) -> 8.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from mulsa_drake.geometry import PACKING_BASES

TASKS = ("packing", "pouring")
#: Number of action dimensions per task: packing (x, y, z), pouring (x, phi).
ACTION_DIMS = {"packing": 3, "pouring": 2}
#: Axis names of the action vector per task.
ACTION_AXES = {"packing": ("x", "y", "z"), "pouring": ("x", "phi")}
#: The conditions a task's contacts tell apart, the classes of the auxiliary contact head
#: (``ModelConfig.aux_contact_head``): packing's bases;
#: pouring has none (its cup is held throughout, nothing is met).
CONTACT_CONDITIONS = {"packing": PACKING_BASES, "pouring": ()}
#: N: a tick whose recorded load on the held object (``proprio["load"]``) exceeds this is in contact.
CONTACT_LOAD = 0.5

#: dataclass field -> LeRobot-style namespaced feature key.
FEATURE_KEYS = {
    "camera": "observation.images.camera",
    "camera_times": "observation.images.camera.timestamp",
    "tactile_left": "observation.images.tactile_left",
    "tactile_right": "observation.images.tactile_right",
    "tactile_times": "observation.images.tactile.timestamp",
    "audio": "observation.audio",
    "action": "action",
    "action_times": "action.timestamp",
}


def num_classes(task_or_dims: str | int) -> int:
    """Number of joint action classes, 3^d (27 packing, 9 pouring)."""
    d = ACTION_DIMS[_check_task(task_or_dims)] if isinstance(task_or_dims, str) else task_or_dims
    return 3**d


def action_to_class(action: np.ndarray) -> np.ndarray:
    """Joint class index of actions in {-1,0,1}^d: sum_i (a_i+1) 3^(d-1-i); (..., d) -> (...)."""
    a = np.asarray(action).astype(np.int64)
    if a.size and (a.min() < -1 or a.max() > 1):
        raise ValueError(f"actions must lie in {{-1, 0, 1}}, got values in [{a.min()}, {a.max()}]")
    d = a.shape[-1]
    weights = 3 ** np.arange(d - 1, -1, -1, dtype=np.int64)
    return ((a + 1) * weights).sum(axis=-1)


def class_to_action(index: np.ndarray | int, action_dims: int) -> np.ndarray:
    """Inverse of :func:`action_to_class`: (...) -> (..., d) int8 in {-1, 0, 1}."""
    idx = np.asarray(index, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= 3**action_dims):
        raise ValueError(f"class index must be in [0, {3**action_dims}), "
                         f"got {idx.min()}..{idx.max()}")
    digits = [(idx // 3 ** (action_dims - 1 - i)) % 3 for i in range(action_dims)]
    return (np.stack(digits, axis=-1) - 1).astype(np.int8)


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    return task


@dataclass
class Episode:
    """One demonstration, every stream at its own rate (times in seconds from episode start).

    Attributes:
        task: "packing" or "pouring".
        condition: base condition name, e.g. "hard_slanted" or "mass_60".
        episode_id: unique id within the dataset.
        camera_times: (Tc,) float64, increasing.
        camera: (Tc, H, W, 3) uint8 RGB (320 x 240 by default).
        tactile_times: (Tt,) float64, increasing.
        tactile_left, tactile_right: (Tt, H, W, 3) uint8 GelSight RGB (400 x 300 by default).
        audio: (Ta,) float32 raw waveform, sample 0 at t = 0.
        audio_rate: sample rate of ``audio`` in Hz (44100 by default).
        action_times: (K,) float64, the 10 Hz policy ticks.
        action: (K, d) int8 in {-1, 0, 1}; d = 3 packing (x, y, z), d = 2 pouring (x, phi).
        proprio: optional extra arrays at ``action_times``: ``"ee_pose"`` (K, 6) for the
            auxiliary pose head, ``"load"`` (K,) N, the norm of the force on the held object
            (packing's ``privileged.force``), for the auxiliary contact head. Ignored otherwise.
        camera_source_wh: (W, H) px of the recorded camera frames (before a resize on load).
        plant_time_step: s, the recording's plant time step (None: unknown).
    """

    task: str
    condition: str
    episode_id: str
    camera_times: np.ndarray
    camera: np.ndarray
    tactile_times: np.ndarray
    tactile_left: np.ndarray
    tactile_right: np.ndarray
    audio: np.ndarray
    action_times: np.ndarray
    action: np.ndarray
    audio_rate: int = 44100
    proprio: dict[str, np.ndarray] = field(default_factory=dict)
    # (W, H) px of the camera frames as recorded, before any resize on load (None: unknown).
    # Checkpoints keep it so that closed-loop trials render the frames the policy learned on.
    camera_source_wh: tuple[int, int] | None = None
    # s, the discrete time step of the plant the episode was recorded with (None: unknown);
    # checkpoints keep it so that closed-loop trials run the physics the demonstrations had.
    plant_time_step: float | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def action_dims(self) -> int:
        return ACTION_DIMS[self.task]

    @property
    def duration_s(self) -> float:
        return float(self.action_times[-1]) if len(self.action_times) else 0.0

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_task(self.task)
        eid = self.episode_id

        def fail(msg: str) -> None:
            raise ValueError(f"episode {eid!r}: {msg}")

        for name, times in (
            ("camera_times", self.camera_times),
            ("tactile_times", self.tactile_times),
            ("action_times", self.action_times),
        ):
            t = np.asarray(times)
            if t.ndim != 1 or len(t) == 0:
                fail(f"{name} must be a non-empty 1-D array, got shape {t.shape}")
            if np.any(np.diff(t) <= 0):
                fail(f"{name} must be strictly increasing")
        for name, imgs, times in (
            ("camera", self.camera, self.camera_times),
            ("tactile_left", self.tactile_left, self.tactile_times),
            ("tactile_right", self.tactile_right, self.tactile_times),
        ):
            if imgs.ndim != 4 or imgs.shape[-1] != 3:
                fail(f"{name} must have shape (T, H, W, 3), got {imgs.shape}")
            if imgs.dtype != np.uint8:
                fail(f"{name} must be uint8, got {imgs.dtype}")
            if len(imgs) != len(times):
                fail(f"{name} has {len(imgs)} frames but {len(times)} timestamps")
        if self.tactile_left.shape != self.tactile_right.shape:
            fail(
                f"tactile_left {self.tactile_left.shape} and tactile_right "
                f"{self.tactile_right.shape} differ in shape"
            )
        if np.asarray(self.audio).ndim != 1:
            fail(f"audio must be 1-D (mono waveform), got shape {np.shape(self.audio)}")
        if self.audio_rate <= 0:
            fail(f"audio_rate must be positive, got {self.audio_rate}")
        a = np.asarray(self.action)
        d = ACTION_DIMS[self.task]
        if a.shape != (len(self.action_times), d):
            fail(f"action must have shape ({len(self.action_times)}, {d}) for task {self.task!r}, "
                 f"got {a.shape}")
        if a.size and (a.min() < -1 or a.max() > 1):
            fail("action values must be in {-1, 0, 1}")
        for key, val in self.proprio.items():
            if len(val) != len(self.action_times):
                fail(f"proprio[{key!r}] has {len(val)} rows but there are "
                     f"{len(self.action_times)} action ticks")

    def labels(self) -> np.ndarray:
        """Joint class index per action tick, (K,) int64."""
        return action_to_class(self.action)

    def to_features(self) -> dict[str, Any]:
        """Dict keyed by the namespaced :data:`FEATURE_KEYS` plus metadata entries."""
        out: dict[str, Any] = {FEATURE_KEYS[k]: getattr(self, k) for k in FEATURE_KEYS}
        out.update(task=self.task, condition=self.condition, episode_id=self.episode_id,
                   audio_rate=self.audio_rate)
        for k, v in self.proprio.items():
            out[f"observation.{k}"] = v
        return out

    @classmethod
    def from_features(cls, features: Mapping[str, Any]) -> "Episode":
        """Inverse of :meth:`to_features`."""
        kwargs = {k: np.asarray(features[key]) for k, key in FEATURE_KEYS.items()}
        proprio = {
            k[len("observation."):]: np.asarray(v)
            for k, v in features.items()
            if k.startswith("observation.")
            and k not in FEATURE_KEYS.values()
            and not k.startswith("observation.images.")
        }
        return cls(task=str(features["task"]), condition=str(features["condition"]),
                   episode_id=str(features["episode_id"]),
                   audio_rate=int(features.get("audio_rate", 44100)), proprio=proprio, **kwargs)

    def replace(self, **changes: Any) -> "Episode":
        return dataclasses.replace(self, **changes)


_PACKING_CONDITIONS = ("hard_slanted", "soft_slanted", "left_flat", "back_flat")
_POURING_CONDITIONS = ("mass_60", "mass_100")


def synthetic_episode(
    task: str = "packing",
    seed: int = 0,
    duration_s: float = 6.0,
    *,
    camera_wh: tuple[int, int] = (80, 60),
    tactile_wh: tuple[int, int] = (80, 60),
    camera_hz: float = 30.0,
    tactile_hz: float = 15.0,
    audio_rate: int = 16000,
    action_hz: float = 10.0,
    n_states: int = 3,
    segment_s: float = 1.0,
    condition: str | None = None,
    with_pose: bool = True,
) -> Episode:
    """A small random-but-learnable episode for tests and benchmarks.

    A latent state s(t) in {0..n_states-1} is piecewise constant over ``segment_s`` long
    segments (random per segment); the action at each tick is a fixed per-state action
    vector (a palette shared by every seed, so one model can learn many episodes). Every
    modality shows s(t): the camera a red square whose x position encodes s, the tactile
    pads a pressed blob whose row encodes s (left) and a brightness change (right), and
    the audio a tone at 400 * 2^s Hz. Each modality alone predicts the action.
    """
    _check_task(task)
    rng = np.random.default_rng(seed)
    d = ACTION_DIMS[task]
    palette_rng = np.random.default_rng(12345 + d)
    classes = palette_rng.choice(3**d, size=n_states, replace=False)
    palette = class_to_action(classes, d)
    n_seg = int(np.ceil(duration_s / segment_s)) + 1
    seg_states = rng.integers(0, n_states, size=n_seg)

    def state(t: np.ndarray) -> np.ndarray:
        return seg_states[np.clip((t / segment_s).astype(int), 0, n_seg - 1)]

    def times(hz: float) -> np.ndarray:
        return np.arange(int(np.floor(duration_s * hz)) + 1) / hz

    ct, tt, at = times(camera_hz), times(tactile_hz), times(action_hz)
    cw, ch = camera_wh
    cam = rng.integers(40, 90, size=(len(ct), ch, cw, 3), dtype=np.uint8)
    sq = max(2, cw // (2 * n_states))
    for i, s in enumerate(state(ct)):
        x0 = int((s + 0.5) / n_states * cw) - sq // 2
        y0 = ch // 2 - sq // 2
        cam[i, y0:y0 + sq, x0:x0 + sq] = (230, 30, 30)
    tw, th = tactile_wh
    base = np.full((th, tw, 3), (120, 110, 130), np.uint8)
    left = np.repeat(base[None], len(tt), axis=0)
    right = left.copy()
    left = np.clip(left + rng.integers(-6, 7, size=left.shape), 0, 255).astype(np.uint8)
    right = np.clip(right + rng.integers(-6, 7, size=right.shape), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[0:th, 0:tw]
    for i, s in enumerate(state(tt)):
        if i == 0:
            continue  # first frame is the no-contact reference
        cy = (s + 0.5) / n_states * th
        blob = np.exp(-((yy - cy) ** 2 + (xx - tw / 2) ** 2) / (2 * (th / 8) ** 2))
        left[i] = np.clip(left[i] + 90 * blob[..., None], 0, 255).astype(np.uint8)
        right[i] = np.clip(right[i].astype(np.int16) + 25 * s, 0, 255).astype(np.uint8)
    n_audio = int(duration_s * audio_rate) + audio_rate // 2
    ta = np.arange(n_audio) / audio_rate
    freq = 400.0 * 2.0 ** state(ta)
    phase = 2 * np.pi * np.cumsum(freq) / audio_rate
    audio = (0.3 * np.sin(phase) + 0.01 * rng.standard_normal(n_audio)).astype(np.float32)
    action = palette[state(at)].astype(np.int8)
    conds = _PACKING_CONDITIONS if task == "packing" else _POURING_CONDITIONS
    proprio = {}
    if with_pose:
        pose = np.zeros((len(at), 6), np.float32)
        pose[:, :d] = np.cumsum(action, axis=0) * 5e-4
        proprio["ee_pose"] = pose
    return Episode(
        task=task, condition=condition or conds[seed % len(conds)],
        episode_id=f"synthetic_{task}_{seed}",
        camera_times=ct, camera=cam, tactile_times=tt, tactile_left=left, tactile_right=right,
        audio=audio, audio_rate=audio_rate, action_times=at, action=action, proprio=proprio,
    )
