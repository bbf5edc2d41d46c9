"""Window loader over in-memory episodes, with per-episode caches and frame-shared batches.

For each 10 Hz action tick t_k the window holds N = 6 observations per modality at times
``t_k - spacing * j`` (j = N-1 .. 0, oldest first; spacing 0.5 s, so the window spans the
last 2.5 s of frames and 3 s of audio). Each image observation is the latest frame at or
before its time; times before the episode's first frame repeat the first frame. Each
audio observation is the 0.5 s of 16 kHz waveform ending at its time (zeros before t = 0,
i.e. silence before the recording starts) as a 64 x 50 log-mel.

Modality letters: ``v`` camera (3 channels), ``t`` tactile (left and right pad difference
images, 6 channels), ``a`` audio (1 channel log-mel). Canonical order is "vat".

Every distinct frame a window may need is resized (and for tactile differenced) once per
episode and kept as uint8; each distinct audio segment's log-mel is computed once. A
window is then just a (N,) row of indices into those caches, and a batch gathers the
distinct frames once (:class:`SharedFrames`: unique frames + a (B, N) index), which is
what the model encodes. :meth:`Batch.dense` materialises the naive per-window tensors.

Augmentation (training only): one random crop offset per (batch, episode) for each image
modality and one mild colour jitter (brightness, contrast, saturation factors in
[1 - j, 1 + j]) per (batch, episode) for the camera; evaluation uses the centre crop.
Because the augmentation is per episode within a batch, frames shared by several windows
are identical in all of them, so frame-shared and naive encoding see the same pixels.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import torch

from mulsa_drake.learning import preprocess
from mulsa_drake.learning.episode import (
    ACTION_DIMS,
    CONTACT_CONDITIONS,
    CONTACT_LOAD,
    TASKS,
    Episode,
    action_to_class,
)

MODALITY_ORDER = "vat"
MODALITY_NAMES = {"v": "vision", "a": "audio", "t": "tactile"}
MODALITY_CHANNELS = {"v": 3, "a": 1, "t": 6}
#: Floor of the auxiliary pose target's std (m for p_WT, unit for z_T): a component that
#: does not vary (pouring's y) is not blown up.
POSE_STD_FLOOR = 1e-3


def parse_modalities(modalities: str) -> str:
    """Validate a modality string (subset of "vat") and return it in canonical order."""
    if not isinstance(modalities, str) or not modalities:
        raise ValueError(f"modalities must be a non-empty string of letters from 'vat' "
                         f"(v = vision, a = audio, t = tactile), got {modalities!r}")
    bad = sorted(set(modalities) - set(MODALITY_ORDER))
    if bad:
        raise ValueError(f"unknown modality letter(s) {bad} in {modalities!r}; allowed letters "
                         f"are 'v' (vision), 'a' (audio), 't' (tactile)")
    if len(set(modalities)) != len(modalities):
        raise ValueError(f"modality letters repeated in {modalities!r}")
    return "".join(m for m in MODALITY_ORDER if m in modalities)


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut from episodes and preprocessed (paper values by default).

    Attributes:
        n_obs: observations per modality per window (N).
        spacing_s: time between consecutive observations of a window [s].
        camera_resize_wh, tactile_resize_wh: (width, height) every frame is resized to [px].
        camera_crop_wh, tactile_crop_wh: (width, height) of the crop fed to the model [px].
        audio_rate: model audio sample rate [Hz].
        audio_segment_s: audio per observation [s] (0.5 s -> 64 x 50 log-mel).
        n_mels: mel bands.
        color_jitter: camera brightness/contrast/saturation factor range +-j (training).
        tactile_color_jitter: also jitter the tactile images (off: authors jitter vision only).
        frontend: "auto" (shared mulsa_drake.audio / sensors.gelsight functions if present,
            else private), "shared" or "private"; see :mod:`preprocess`.
    """

    n_obs: int = 6
    spacing_s: float = 0.5
    camera_resize_wh: tuple[int, int] = (140, 105)
    camera_crop_wh: tuple[int, int] = (128, 96)
    tactile_resize_wh: tuple[int, int] = (140, 105)
    tactile_crop_wh: tuple[int, int] = (128, 96)
    audio_rate: int = 16000
    audio_segment_s: float = 0.5
    n_mels: int = 64
    color_jitter: float = 0.1
    tactile_color_jitter: bool = False
    frontend: str = "auto"

    def __post_init__(self) -> None:
        for name in ("camera_resize_wh", "camera_crop_wh", "tactile_resize_wh", "tactile_crop_wh"):
            v = tuple(int(x) for x in getattr(self, name))
            if len(v) != 2 or min(v) <= 0:
                raise ValueError(f"{name} must be (width, height) of positive ints, got {v}")
            object.__setattr__(self, name, v)
        for img in ("camera", "tactile"):
            r, c = getattr(self, f"{img}_resize_wh"), getattr(self, f"{img}_crop_wh")
            if c[0] > r[0] or c[1] > r[1]:
                raise ValueError(f"{img}_crop_wh {c} must fit inside {img}_resize_wh {r}")
        if self.n_obs < 1:
            raise ValueError(f"n_obs must be >= 1, got {self.n_obs}")
        if self.spacing_s <= 0 or self.audio_segment_s <= 0:
            raise ValueError("spacing_s and audio_segment_s must be positive")
        if not 0 <= self.color_jitter < 1:
            raise ValueError(f"color_jitter must be in [0, 1), got {self.color_jitter}")
        if self.frontend not in preprocess.FRONTENDS:
            raise ValueError(f"frontend must be one of {preprocess.FRONTENDS}, "
                             f"got {self.frontend!r}")

    @property
    def audio_segment_samples(self) -> int:
        return int(round(self.audio_segment_s * self.audio_rate))

    @property
    def mel_frames(self) -> int:
        """Log-mel frames per segment (50 for 0.5 s with a 10 ms hop)."""
        return int(round(self.audio_segment_s / 0.010))

    def input_shape(self, modality: str) -> tuple[int, int, int]:
        """(C, H, W) of one observation of ``modality`` as fed to the model."""
        if modality == "v":
            return (3, self.camera_crop_wh[1], self.camera_crop_wh[0])
        if modality == "t":
            return (6, self.tactile_crop_wh[1], self.tactile_crop_wh[0])
        if modality == "a":
            return (1, self.n_mels, self.mel_frames)
        raise ValueError(f"unknown modality letter {modality!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WindowConfig":
        return config_from_dict(cls, d)


def config_from_dict(cls, d):
    """A config dataclass from its ``asdict`` form (lists back to tuples); unknown keys refused."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def window_times(action_times: np.ndarray, n_obs: int, spacing_s: float) -> np.ndarray:
    """(K, N) observation times per tick, oldest first: t_k - spacing * (N - 1 - i)."""
    offs = spacing_s * np.arange(n_obs - 1, -1, -1, dtype=np.float64)
    return np.asarray(action_times, np.float64)[:, None] - offs[None, :]


def latest_frame_index(frame_times: np.ndarray, query_times: np.ndarray,
                       tol: float = 1e-6) -> np.ndarray:
    """Index of the latest frame at or before each query time (first frame if before start)."""
    idx = np.searchsorted(frame_times, np.asarray(query_times) + tol, side="right") - 1
    return np.clip(idx, 0, len(frame_times) - 1)


class SharedFrames(NamedTuple):
    """Distinct frames of one modality in a batch and where each window takes them from.

    frames: (U, C, H, W) float; index: (B, N) int64 into ``frames``.
    """

    frames: torch.Tensor
    index: torch.Tensor

    def dense(self) -> torch.Tensor:
        """(B, N, C, H, W): the naive per-window tensor."""
        return self.frames[self.index]

    def to(self, device) -> "SharedFrames":
        return SharedFrames(self.frames.to(device), self.index.to(device))


@dataclass
class Batch:
    """A batch of windows. ``inputs`` maps modality letter -> :class:`SharedFrames`."""

    inputs: dict[str, SharedFrames]
    labels: torch.Tensor  # (B,) joint class index
    actions: torch.Tensor  # (B, d) int64 in {-1, 0, 1}
    episode_index: torch.Tensor  # (B,)
    tick_index: torch.Tensor  # (B,)
    pose: torch.Tensor | None = None  # (B, 6) float, if the episodes have proprio["ee_pose"]
    contact: torch.Tensor | None = None  # (B,) int64 contact condition or -1, if proprio["load"]

    @property
    def size(self) -> int:
        return len(self.labels)

    @property
    def dim_labels(self) -> torch.Tensor:
        """(B, d) per-dimension class in {0, 1, 2} (= action + 1)."""
        return self.actions + 1

    def dense(self) -> dict[str, torch.Tensor]:
        return {m: s.dense() for m, s in self.inputs.items()}

    def to(self, device) -> "Batch":
        return Batch({m: s.to(device) for m, s in self.inputs.items()}, self.labels.to(device),
                     self.actions.to(device), self.episode_index, self.tick_index,
                     None if self.pose is None else self.pose.to(device),
                     None if self.contact is None else self.contact.to(device))

    def num_unique_frames(self) -> dict[str, int]:
        return {m: int(s.frames.shape[0]) for m, s in self.inputs.items()}


@dataclass
class EpisodeCache:
    """Preprocessed per-episode data: distinct frames (uint8) and (K, N) window tables."""

    episode_id: str
    condition: str
    frames: dict[str, torch.Tensor] = field(default_factory=dict)  # m -> (U, C, H, W)
    tables: dict[str, np.ndarray] = field(default_factory=dict)  # m -> (K, N) int64
    frame_times: dict[str, np.ndarray] = field(default_factory=dict)  # m -> (U,) time of entry
    labels: np.ndarray | None = None  # (K,)
    actions: np.ndarray | None = None  # (K, d)
    pose: np.ndarray | None = None  # (K, 6)
    contact: np.ndarray | None = None  # (K,) int64: contact_targets
    tick_stride: int = 5  # ticks between consecutive observations of a window

    @property
    def num_ticks(self) -> int:
        return len(self.labels)


def build_episode_cache(ep: Episode, window: WindowConfig, modalities: str,
                        frontends: dict[str, tuple]) -> EpisodeCache:
    wt = window_times(ep.action_times, window.n_obs, window.spacing_s)
    cache = EpisodeCache(ep.episode_id, ep.condition)
    if "v" in modalities:
        idx = latest_frame_index(ep.camera_times, wt)
        uniq, inv = np.unique(idx, return_inverse=True)
        img = preprocess.resize_frames(ep.camera[uniq], window.camera_resize_wh)
        cache.frames["v"] = torch.from_numpy(img).permute(0, 3, 1, 2).contiguous()
        cache.tables["v"] = inv.reshape(idx.shape).astype(np.int64)
        cache.frame_times["v"] = np.asarray(ep.camera_times)[uniq]
    if "t" in modalities:
        fn = frontends["t"][0]
        idx = latest_frame_index(ep.tactile_times, wt)
        uniq, inv = np.unique(idx, return_inverse=True)
        pads = []
        for pad in (ep.tactile_left, ep.tactile_right):
            first = preprocess.resize_frames(pad[:1], window.tactile_resize_wh)[0]
            img = preprocess.resize_frames(pad[uniq], window.tactile_resize_wh)
            pads.append(preprocess.tactile_difference_u8(img, first, fn))
        img6 = np.concatenate(pads, axis=-1)
        cache.frames["t"] = torch.from_numpy(img6).permute(0, 3, 1, 2).contiguous()
        cache.tables["t"] = inv.reshape(idx.shape).astype(np.int64)
        cache.frame_times["t"] = np.asarray(ep.tactile_times)[uniq]
    if "a" in modalities:
        resample, log_mel_batch, _ = frontends["a"]
        audio = resample(np.asarray(ep.audio, np.float32), int(ep.audio_rate), window.audio_rate)
        ends = np.rint(wt * window.audio_rate).astype(np.int64)
        uniq, inv = np.unique(ends, return_inverse=True)
        segs = preprocess.audio_segments(audio, uniq, window.audio_segment_samples)
        mel = np.asarray(log_mel_batch(segs, window.audio_rate), np.float32)
        expected = (window.n_mels, window.mel_frames)
        if mel.shape[1:] != expected:
            raise ValueError(f"log-mel front end returned {mel.shape[1:]} per segment, "
                             f"expected {expected}")
        cache.frames["a"] = torch.from_numpy(mel[:, None]).contiguous()
        cache.tables["a"] = inv.reshape(ends.shape).astype(np.int64)
        cache.frame_times["a"] = uniq / window.audio_rate
    cache.actions = np.asarray(ep.action, np.int64)
    cache.labels = action_to_class(cache.actions)
    if "ee_pose" in ep.proprio:
        cache.pose = np.asarray(ep.proprio["ee_pose"], np.float32)
    if "load" in ep.proprio:
        cache.contact = contact_targets(ep.task, ep.condition, ep.proprio["load"])
    dt = np.median(np.diff(ep.action_times)) if len(ep.action_times) > 1 else window.spacing_s
    cache.tick_stride = max(1, int(round(window.spacing_s / dt)))
    return cache


def contact_targets(task: str, condition: str, load: np.ndarray) -> np.ndarray:
    """(K,) int64 targets of the auxiliary contact head: the index of ``condition`` in
    ``CONTACT_CONDITIONS[task]`` at ticks whose ``load`` (N, on the held object) exceeds
    ``CONTACT_LOAD``, -1 (no target) elsewhere and for a condition not in the list."""
    names = CONTACT_CONDITIONS[task]
    idx = names.index(condition) if condition in names else -1
    return np.where(np.asarray(load, np.float64).reshape(-1) > CONTACT_LOAD, idx, -1).astype(np.int64)


def keyframe_mask(actions: np.ndarray, hold: int = 5, span: int = 3) -> np.ndarray:
    """Ticks at and just after the demonstrator's decisions, (K,) bool.

    A keyframe is a tick where some action axis changes value and then keeps the new value
    for at least ``hold`` ticks (so a one-tick change, as the slide's load regulation makes,
    is not one); the keyframe and the ``span`` - 1 ticks after it are marked. In packing the
    first of these after the descent is the response to the bump (one tick of about 180), in
    pouring the stop.
    Everywhere else the action equals the previous tick's, which a policy can read off its
    own motion in the observation history (the copycat shortcut of behaviour cloning with
    histories; Wen et al., "Keyframe-Focused Visual Imitation Learning", ICML 2021).
    """
    a = np.asarray(actions)
    if a.ndim != 2:
        raise ValueError(f"actions must be (K, d), got shape {a.shape}")
    if hold < 1 or span < 1:
        raise ValueError(f"keyframe hold and span must be >= 1 tick, got hold={hold}, span={span}")
    k = len(a)
    mask = np.zeros(k, bool)
    for t in range(1, k - hold + 1):
        changed = a[t] != a[t - 1]
        held = (a[t:t + hold] == a[t]).all(0)
        if (changed & held).any():
            mask[t:t + span] = True
    return mask


def dataset_hash(episodes: Sequence[Episode]) -> str:
    """Content digest of a list of episodes (ids, shapes, times, actions, sampled pixels)."""
    h = hashlib.sha256()
    for ep in sorted(episodes, key=lambda e: e.episode_id):
        meta = dict(id=ep.episode_id, task=ep.task, cond=ep.condition, rate=ep.audio_rate,
                    cam=list(ep.camera.shape), tac=list(ep.tactile_left.shape),
                    audio=len(ep.audio))
        h.update(json.dumps(meta, sort_keys=True).encode())
        for arr in (ep.camera_times, ep.tactile_times, ep.action_times):
            h.update(np.ascontiguousarray(arr, np.float64).tobytes())
        h.update(np.ascontiguousarray(ep.action, np.int8).tobytes())
        h.update(np.ascontiguousarray(ep.camera[::25]).tobytes())
        h.update(np.ascontiguousarray(ep.tactile_left[::25]).tobytes())
        h.update(np.ascontiguousarray(ep.tactile_right[::25]).tobytes())
        h.update(np.ascontiguousarray(np.asarray(ep.audio, np.float32)[::97]).tobytes())
    return h.hexdigest()[:16]


def _color_jitter(x: torch.Tensor, b: float, c: float, s: float) -> torch.Tensor:
    """torchvision-style brightness, contrast, saturation on (U, 3, H, W) in [0, 1]."""
    x = (x * b).clamp_(0, 1)
    gray = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)
    mean = gray.mean(dim=(1, 2, 3), keepdim=True)
    x = ((x - mean) * c + mean).clamp_(0, 1)
    gray = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)
    return ((x - gray) * s + gray).clamp_(0, 1)


class WindowDataset(torch.utils.data.Dataset):
    """All (episode, tick) windows of a list of episodes of one task.

    ``dataset[i]`` returns a per-window dict (``"v"``/``"a"``/``"t"``: (N, C, H, W) float,
    ``"label"``, ``"action"``, optionally ``"pose"``) usable with a torch DataLoader; the
    fast path is :meth:`collate` with a :class:`FrameSharingBatchSampler`.
    """

    def __init__(self, episodes: Sequence[Episode], window: WindowConfig | None = None,
                 modalities: str = "vat", task: str | None = None, *, training: bool = True,
                 seed: int = 0, _caches: list[EpisodeCache] | None = None,
                 _frontends: dict | None = None, _hash: str | None = None) -> None:
        episodes = list(episodes)
        if not episodes:
            raise ValueError("empty dataset: no episodes given")
        for ep in episodes:
            if not isinstance(ep, Episode):
                raise ValueError(f"expected Episode objects, got {type(ep).__name__}")
        tasks = sorted({ep.task for ep in episodes})
        if len(tasks) > 1:
            raise ValueError(f"episodes of several tasks {tasks} in one dataset")
        if task is not None:
            if task not in TASKS:
                raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
            if tasks[0] != task:
                raise ValueError(f"dataset of the wrong task: episodes are {tasks[0]!r}, "
                                 f"expected {task!r}")
        ids = [ep.episode_id for ep in episodes]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate episode_id in dataset")
        self.task = tasks[0]
        self.action_dims = ACTION_DIMS[self.task]
        self.num_classes = 3**self.action_dims
        self.window = window or WindowConfig()
        self.modalities = parse_modalities(modalities)
        self.training = training
        self.episodes = episodes
        self._rng = np.random.default_rng(seed)
        if _frontends is None:
            fe = {}
            t_fn, t_name = preprocess.get_tactile_difference(self.window.frontend)
            fe["t"] = (t_fn, t_name)
            r, lm, a_name = preprocess.get_audio_frontend(self.window.frontend)
            fe["a"] = (r, lm, a_name)
            _frontends = fe
        self._frontends = _frontends
        if _caches is None:
            _caches = [build_episode_cache(ep, self.window, self.modalities, _frontends)
                       for ep in episodes]
        self.caches = _caches
        self._hash = _hash
        rows = [np.stack([np.full(c.num_ticks, e), np.arange(c.num_ticks)], 1)
                for e, c in enumerate(self.caches)]
        self.windows = np.concatenate(rows).astype(np.int64)

    # ------------------------------------------------------------ basics
    @property
    def frontends(self) -> dict[str, str]:
        """Resolved preprocessing front ends actually used: {"tactile": ..., "audio": ...}."""
        return {"tactile": self._frontends["t"][-1], "audio": self._frontends["a"][-1]}

    @property
    def camera_source_wh(self) -> tuple[int, int] | None:
        """(W, H) px of the recorded camera frames when every episode gives the same one
        (None: unknown or mixed)."""
        return self._shared("camera_source_wh")

    @property
    def plant_time_step(self) -> float | None:
        """s, the plant time step every episode was recorded with (None: unknown or mixed)."""
        return self._shared("plant_time_step")

    def _shared(self, name: str):
        """The episodes' common value of a recording attribute (None: unknown or mixed)."""
        values = {getattr(e, name) for e in self.episodes}
        return next(iter(values)) if len(values) == 1 else None

    @property
    def hash(self) -> str:
        if self._hash is None:
            self._hash = dataset_hash(self.episodes)
        return self._hash

    @property
    def has_pose(self) -> bool:
        return all(c.pose is not None for c in self.caches)

    @property
    def has_contact(self) -> bool:
        """Every episode has a recorded load, so the auxiliary contact head has targets."""
        return all(c.contact is not None for c in self.caches)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        b = self.collate([i], rng=self._rng if self.training else None)
        out = {m: s.dense()[0] for m, s in b.inputs.items()}
        out["label"] = b.labels[0]
        out["action"] = b.actions[0]
        if b.pose is not None:
            out["pose"] = b.pose[0]
        return out

    def subset(self, episode_indices: Sequence[int], *, training: bool | None = None,
               seed: int = 0) -> "WindowDataset":
        """Dataset over some of the episodes, sharing the caches (no recomputation)."""
        idx = list(episode_indices)
        if not idx:
            raise ValueError("empty dataset: subset of no episodes")
        return WindowDataset([self.episodes[i] for i in idx], self.window, self.modalities,
                             self.task, training=self.training if training is None else training,
                             seed=seed, _caches=[self.caches[i] for i in idx],
                             _frontends=self._frontends)

    def with_modalities(self, modalities: str) -> "WindowDataset":
        """Same episodes restricted to (or extended to) other modalities, reusing caches."""
        mods = parse_modalities(modalities)
        missing = set(mods) - set(self.modalities)
        if not missing:
            caches = [dataclasses.replace(c, frames={m: c.frames[m] for m in mods},
                                          tables={m: c.tables[m] for m in mods})
                      for c in self.caches]
            return WindowDataset(self.episodes, self.window, mods, self.task,
                                 training=self.training, _caches=caches,
                                 _frontends=self._frontends, _hash=self._hash)
        return WindowDataset(self.episodes, self.window, mods, self.task, training=self.training,
                             _frontends=self._frontends, _hash=self._hash)

    def class_counts(self) -> np.ndarray:
        counts = np.zeros(self.num_classes, np.int64)
        for c in self.caches:
            counts += np.bincount(c.labels, minlength=self.num_classes)
        return counts

    def keyframe_weights(self, weight: float, hold: int = 5, span: int = 3) -> list[np.ndarray]:
        """Per-episode (K,) float32 loss weights: ``weight`` at keyframes
        (:func:`keyframe_mask`), 1 elsewhere."""
        if weight <= 0:
            raise ValueError(f"keyframe weight must be > 0, got {weight}")
        return [np.where(keyframe_mask(c.actions, hold, span), weight, 1.0).astype(np.float32)
                for c in self.caches]

    def input_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-window input shape (N, C, H, W) for each modality."""
        return {m: (self.window.n_obs, *self.window.input_shape(m)) for m in self.modalities}

    # ------------------------------------------------------------ statistics
    def normalization_stats(self, max_frames: int = 4000) -> dict[str, dict[str, list[float]]]:
        """Per-channel mean/std of the model inputs over this dataset's cached frames.

        Images are measured in [0, 1] over the centre crop; audio over the log-mel values.
        Std is floored at 1e-2. Returns {m: {"mean": [...], "std": [...]}}, plus ``"pose"``
        (the auxiliary pose target's mean/std, std floored at :data:`POSE_STD_FLOOR`) when
        every episode has one.
        """
        stats = {}
        for m in self.modalities:
            total = sum(len(c.frames[m]) for c in self.caches)
            step = max(1, total // max_frames)
            s1 = s2 = None
            n = 0
            for c in self.caches:
                x = c.frames[m][::step]
                if m != "a":
                    x = self._crop(x, m, None).float() / 255.0
                x = x.double()
                cnt = x.shape[0] * x.shape[2] * x.shape[3]
                a1, a2 = x.sum(dim=(0, 2, 3)), (x * x).sum(dim=(0, 2, 3))
                s1 = a1 if s1 is None else s1 + a1
                s2 = a2 if s2 is None else s2 + a2
                n += cnt
            mean = s1 / n
            std = (s2 / n - mean**2).clamp_min(0).sqrt().clamp_min(1e-2)
            stats[m] = {"mean": mean.tolist(), "std": std.tolist()}
        if self.has_pose:
            pose = np.concatenate([c.pose for c in self.caches]).astype(np.float64)
            stats["pose"] = {"mean": pose.mean(0).tolist(),
                             "std": np.maximum(pose.std(0), POSE_STD_FLOOR).tolist()}
        return stats

    # ------------------------------------------------------------ batching
    def _crop(self, x: torch.Tensor, m: str, off: tuple[int, int] | None) -> torch.Tensor:
        if m == "a":
            return x
        rwh = getattr(self.window, "camera_resize_wh" if m == "v" else "tactile_resize_wh")
        cwh = getattr(self.window, "camera_crop_wh" if m == "v" else "tactile_crop_wh")
        if x.shape[-1] != rwh[0] or x.shape[-2] != rwh[1]:
            raise ValueError(f"cached frames {tuple(x.shape[-2:])} do not match resize {rwh}")
        x0, y0 = off if off is not None else preprocess.crop_offsets(rwh, cwh, None)
        return x[..., y0:y0 + cwh[1], x0:x0 + cwh[0]]

    def collate(self, indices: Sequence[int], rng: np.random.Generator | None = None) -> Batch:
        """Batch of windows ``indices`` with each distinct frame gathered once.

        ``rng`` given: training augmentation drawn from it (one crop offset per episode and
        image modality, one colour jitter per episode); ``None``: centre crop, no jitter.
        """
        idx = np.asarray(indices, np.int64)
        if idx.ndim != 1 or len(idx) == 0:
            raise ValueError("collate needs a non-empty 1-D list of window indices")
        ep, tick = self.windows[idx, 0], self.windows[idx, 1]
        pairs = list(zip(ep.tolist(), tick.tolist(), strict=True))
        eps_in_batch = np.unique(ep)
        aug = {}
        if rng is not None:
            j = self.window.color_jitter
            for e in eps_in_batch:
                offs = {}
                for m in "vt":
                    if m in self.modalities:
                        rwh = getattr(self.window, "camera_resize_wh" if m == "v" else
                                      "tactile_resize_wh")
                        cwh = getattr(self.window, "camera_crop_wh" if m == "v" else
                                      "tactile_crop_wh")
                        offs[m] = preprocess.crop_offsets(rwh, cwh, rng)
                jit = tuple(float(v) for v in rng.uniform(1 - j, 1 + j, size=3))
                aug[int(e)] = (offs, jit)
        inputs = {}
        for m in self.modalities:
            local = np.stack([self.caches[e].tables[m][k] for e, k in pairs])  # (B, N)
            n_max = max(len(self.caches[e].frames[m]) for e in eps_in_batch) + 1
            keys = ep[:, None] * n_max + local
            uniq, inv = np.unique(keys, return_inverse=True)
            parts = []
            for e in eps_in_batch:
                sel = uniq[(uniq // n_max) == e] % n_max
                x = self.caches[e].frames[m][torch.from_numpy(sel)]
                if m == "a":
                    parts.append(x)
                    continue
                offs, jit = aug.get(int(e), ({}, None))
                x = self._crop(x, m, offs.get(m)).float().div_(255.0)
                if jit is not None and self.window.color_jitter > 0:
                    if m == "v":
                        x = _color_jitter(x, *jit)
                    elif self.window.tactile_color_jitter:
                        x = torch.cat([_color_jitter(x[:, :3], *jit),
                                       _color_jitter(x[:, 3:], *jit)], 1)
                parts.append(x)
            frames = torch.cat(parts).contiguous()
            inputs[m] = SharedFrames(frames, torch.from_numpy(inv.reshape(local.shape)))
        labels = torch.from_numpy(np.array([self.caches[e].labels[k] for e, k in pairs]))
        actions = torch.from_numpy(np.stack([self.caches[e].actions[k] for e, k in pairs]))
        pose = contact = None
        if self.has_pose:
            pose = torch.from_numpy(np.stack([self.caches[e].pose[k] for e, k in pairs]))
        if self.has_contact:
            contact = torch.from_numpy(np.array([self.caches[e].contact[k] for e, k in pairs], np.int64))
        return Batch(inputs, labels, actions, torch.from_numpy(ep), torch.from_numpy(tick), pose, contact)

    def iter_batches(self, batch_size: int, *, shuffle: bool, seed: int = 0, epoch: int = 0,
                     augment: bool | None = None, frame_sharing: bool = True,
                     chunk_len: int = 16) -> Iterator[Batch]:
        """Batches for one epoch; data order and augmentation depend only on (seed, epoch)."""
        augment = self.training if augment is None else augment
        if frame_sharing:
            sampler = FrameSharingBatchSampler(self, batch_size, shuffle=shuffle, seed=seed,
                                               chunk_len=chunk_len)
        else:
            sampler = RandomBatchSampler(self, batch_size, shuffle=shuffle, seed=seed)
        sampler.set_epoch(epoch)
        aug_rng = np.random.default_rng([seed, epoch, 7]) if augment else None
        for b in sampler:
            yield self.collate(b, aug_rng)


class RandomBatchSampler:
    """Plain per-window batches: a seeded permutation of all windows (or in order)."""

    def __init__(self, dataset: WindowDataset, batch_size: int, *, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = False) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.n, self.batch_size, self.shuffle, self.seed = len(dataset), batch_size, shuffle, seed
        self.drop_last, self.epoch = drop_last, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _order(self) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.n)
        return np.random.default_rng([self.seed, self.epoch, 0]).permutation(self.n)

    def __iter__(self) -> Iterator[list[int]]:
        order = self._order()
        for s in range(0, len(order), self.batch_size):
            b = order[s:s + self.batch_size]
            if self.drop_last and len(b) < self.batch_size:
                return
            yield b.tolist()

    def __len__(self) -> int:
        return self.n // self.batch_size if self.drop_last else -(-self.n // self.batch_size)


class FrameSharingBatchSampler(RandomBatchSampler):
    """Batches made of runs of windows that share frames.

    Windows of one episode whose ticks differ by a multiple of ``tick_stride`` (5 at 10 Hz
    with 0.5 s spacing) share N-1 of their N frames, so the windows of an episode are split
    by tick residue modulo the stride into sequences; each epoch every sequence is cut into
    runs of ``chunk_len`` windows at a random phase, the runs are shuffled, concatenated and
    cut into batches. A run of L windows needs L + N - 1 distinct frames instead of L * N
    (16 windows: 21 instead of 96). Every window appears exactly once per epoch.
    """

    def __init__(self, dataset: WindowDataset, batch_size: int, *, shuffle: bool = True,
                 seed: int = 0, chunk_len: int = 16, drop_last: bool = False) -> None:
        super().__init__(dataset, batch_size, shuffle=shuffle, seed=seed, drop_last=drop_last)
        if chunk_len < 1:
            raise ValueError(f"chunk_len must be >= 1, got {chunk_len}")
        self.chunk_len = chunk_len
        self.sequences = []
        start = 0
        for c in dataset.caches:
            k = c.num_ticks
            for r in range(min(c.tick_stride, k)):
                self.sequences.append(np.arange(start + r, start + k, c.tick_stride))
            start += k

    def _order(self) -> np.ndarray:
        L = self.chunk_len
        if not self.shuffle:
            chunks = [s[i:i + L] for s in self.sequences for i in range(0, len(s), L)]
            return np.concatenate(chunks)
        rng = np.random.default_rng([self.seed, self.epoch, 0])
        chunks = []
        for s in self.sequences:
            phase = int(rng.integers(0, L))
            cuts = [0] + list(range(phase if phase else L, len(s), L)) + [len(s)]
            chunks += [s[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]
        perm = rng.permutation(len(chunks))
        return np.concatenate([chunks[i] for i in perm])


def split_by_episode(dataset: WindowDataset, val_fraction: float = 0.2, seed: int = 0
                     ) -> tuple[WindowDataset, WindowDataset | None]:
    """Seeded train/validation split by episode, stratified by condition.

    Episodes are sorted by id first, so the split does not depend on list order. Each
    condition with >= 2 episodes gives round(val_fraction * n) (at least 1) of them to
    validation. Returns (train, val); val is None when it would be empty.
    """
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    by_cond: dict[str, list[int]] = {}
    for i in sorted(range(len(dataset.episodes)), key=lambda i: dataset.episodes[i].episode_id):
        by_cond.setdefault(dataset.episodes[i].condition, []).append(i)
    rng = np.random.default_rng([seed, 11])
    val: list[int] = []
    for cond in sorted(by_cond):
        idx = by_cond[cond]
        n_val = 0
        if val_fraction > 0 and len(idx) >= 2:
            n_val = min(len(idx) - 1, max(1, int(round(val_fraction * len(idx)))))
        perm = rng.permutation(len(idx))
        val += [idx[p] for p in perm[:n_val]]
    train = sorted(set(range(len(dataset.episodes))) - set(val))
    train_ds = dataset.subset(train, training=True)
    val_ds = dataset.subset(sorted(val), training=False) if val else None
    return train_ds, val_ds
