"""The demonstration dataset on disk: zarr, one group per episode, written atomically.

Layout (a folder; every part readable with plain ``zarr``)::

    <root>/
      dataset.json                 {"format": "mulsa_drake.dataset", "version": 1, "task": ...}
      episodes/<episode_id>/       a zarr v3 group per complete episode
        (arrays, time first; each stream carries its own timestamps)
        observation.images.camera              (Tc, H, W, 3) uint8   + .timestamp (Tc,)
        observation.images.tactile_left        (Ti, H, W, 3) uint8   + observation.images.tactile.timestamp
        observation.images.tactile_right       (Ti, H, W, 3) uint8     (at recording.tactile_image_hz)
        observation.tactile.pressure_left      (Ti, h, w) float32 Pa on the sensor's internal grid
        observation.tactile.pressure_right     (the full-resolution map is its bilinear upsampling)
        observation.tactile.markers_left       (Tt, rows, cols, 3) float32 mm, at the sensor rate
                                                                     + observation.tactile.timestamp
        observation.tactile.markers_right
        observation.tactile.wrench_left        (Tt, 6) [torque; force] in the pad frame
        observation.tactile.wrench_right
        observation.audio                      (Ta,) float32, 44.1 kHz, sample 0 at t = 0
        observation.state.joint_positions      (K, 7) at the 10 Hz ticks  + action.timestamp (K,)
        observation.state.joint_velocities     (K, 7)
        observation.state.tcp_pose             (K, 7) xyz + quaternion wxyz, in W
        observation.state.gripper              (K, 2) finger openings
        action                                 (K, d) int8 in {-1, 0, 1}: the label (the
                                                 demonstrator's own action)
        action.executed                        (K, d) int8: the action that ran (differs from
                                                 the label on the expert's DART-perturbed ticks)
        action.command                         (K, d) the Cartesian step it became (m, rad)
        privileged.<name>                      (K, ...) task state for analysis (forces, depth, ...)
        attrs: task, condition, seed, success, reason, sim_time, rates, scenario (YAML),
               drake_version, mulsa_version, policy
      failed/<episode_id>.json     attempted episodes that failed (kept out of training)

Why zarr: chunked and compressed (zstd) arrays like diffusion_policy's replay
buffer, readable from any language with a zarr library, and a directory per
episode lets us make each episode appear atomically: it is written under
``.tmp-<id>-<pid>/`` and renamed into ``episodes/`` only when complete. A process
killed at any moment leaves at most a temp folder, which readers ignore and the
next writer removes; re-running a collection skips ids that exist.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import zarr

from mulsa_drake.io import write_text_atomic

FORMAT = "mulsa_drake.dataset"
VERSION = 1


class DatasetError(ValueError):
    """A path that is not a usable dataset; the message says why."""


@dataclass
class EpisodeRecord:
    """One stored episode: its arrays (lazily read) and attributes."""

    episode_id: str
    path: Path
    attrs: dict

    def group(self):
        return zarr.open_group(str(self.path), mode="r")

    def keys(self) -> list[str]:
        return sorted(self.group().array_keys())

    def array(self, key: str) -> np.ndarray:
        g = self.group()
        if key not in g:
            raise KeyError(f"episode {self.episode_id} has no array {key!r}; it has {sorted(g.array_keys())}")
        return g[key][...]

    def arrays(self) -> dict[str, np.ndarray]:
        g = self.group()
        return {k: g[k][...] for k in g.array_keys()}


def _chunks(shape: tuple[int, ...], dtype) -> tuple[int, ...]:
    """One frame per chunk for images (>= 64 KiB a frame); else ~1 MiB of consecutive rows."""
    itemsize = np.dtype(dtype).itemsize
    row = int(np.prod(shape[1:])) * itemsize if len(shape) > 1 else itemsize
    if len(shape) >= 3 and row >= (64 << 10):
        return (1,) + tuple(shape[1:])
    n = max(1, min(shape[0] if shape[0] else 1, (1 << 20) // max(1, row)))
    return (n,) + tuple(shape[1:])


class Dataset:
    """A demonstration dataset folder (see the module docstring for the layout)."""

    def __init__(self, root: str | Path, meta: dict):
        self.root = Path(root)
        self.meta = meta

    # ------------------------------------------------------------------ opening
    @classmethod
    def create_or_open(cls, root: str | Path, task: str, extra_meta: dict | None = None) -> "Dataset":
        """Opens the dataset at ``root`` for appending, creating it if the folder is
        missing or empty. Refuses a non-empty folder that is not a dataset, and a
        dataset of another task."""
        root = Path(root)
        meta_path = root / "dataset.json"
        if root.exists() and not root.is_dir():
            raise DatasetError(f"{str(root)!r} exists and is not a folder")
        if root.is_dir() and not meta_path.exists():
            if any(root.iterdir()):
                raise DatasetError(f"{str(root)!r} is a non-empty folder that is not a mulsa_drake dataset "
                                   "(no dataset.json); choose a new or empty folder")
        if meta_path.exists():
            ds = cls.open(root)
            if ds.task != task:
                raise DatasetError(f"dataset {str(root)!r} holds task {ds.task!r}, not {task!r}")
            ds.clean_temporaries()
            return ds
        root.mkdir(parents=True, exist_ok=True)
        (root / "episodes").mkdir(exist_ok=True)
        (root / "failed").mkdir(exist_ok=True)
        meta = {"format": FORMAT, "version": VERSION, "task": task, **(extra_meta or {})}
        write_text_atomic(meta_path, json.dumps(meta, indent=2))
        return cls(root, meta)

    @classmethod
    def open(cls, root: str | Path) -> "Dataset":
        root = Path(root)
        meta_path = root / "dataset.json"
        if not meta_path.is_file():
            raise DatasetError(f"{str(root)!r} is not a mulsa_drake dataset (no dataset.json)")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{str(meta_path)!r} is not valid JSON: {e}") from None
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{str(root)!r}: unknown format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise DatasetError(f"{str(root)!r}: format version {meta.get('version')}, this code reads {VERSION}")
        return cls(root, meta)

    @property
    def task(self) -> str:
        return self.meta["task"]

    # ------------------------------------------------------------------ writing
    def clean_temporaries(self) -> None:
        """Removes half-written episodes left by a killed writer."""
        for sub in ("episodes", "failed"):
            d = self.root / sub
            if d.is_dir():
                for p in d.iterdir():
                    if p.name.startswith(".tmp-"):
                        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)

    def has(self, episode_id: str) -> bool:
        return (self.root / "episodes" / episode_id).is_dir() or (self.root / "failed" / f"{episode_id}.json").is_file()

    def stored_success(self, episode_id: str) -> bool | None:
        """True/False if the episode was attempted and stored (as episode or failure), else None."""
        if (self.root / "failed" / f"{episode_id}.json").is_file():
            return False
        path = self.root / "episodes" / episode_id
        if path.is_dir():
            return bool(zarr.open_group(str(path), mode="r").attrs.get("success", True))
        return None

    def write_episode(self, episode_id: str, arrays: dict[str, np.ndarray], attrs: dict) -> Path:
        """Writes one complete episode atomically (temp folder, then rename)."""
        _check_id(episode_id)
        final = self.root / "episodes" / episode_id
        if final.exists():
            raise DatasetError(f"episode {episode_id!r} already exists in {str(self.root)!r}")
        tmp = self.root / "episodes" / f".tmp-{episode_id}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        # zarr runs its I/O on a thread of its own; a garbage collection it triggers there
        # would finalise the caller's unreachable Drake systems (stations, renderers) off
        # their thread: a test process aborted that way once. Collect them here first.
        gc.collect()
        g = zarr.open_group(str(tmp), mode="w")
        for key, value in arrays.items():
            a = np.ascontiguousarray(value)
            arr = g.create_array(key, shape=a.shape, dtype=a.dtype, chunks=_chunks(a.shape, a.dtype))
            if a.size:
                arr[...] = a
        g.attrs.update(_jsonable(attrs))
        _fsync_tree(tmp)
        os.rename(tmp, final)
        return final

    def write_failure(self, episode_id: str, attrs: dict) -> Path:
        """Records an attempted episode that failed (kept out of the training set)."""
        _check_id(episode_id)
        return write_text_atomic(self.root / "failed" / f"{episode_id}.json", json.dumps(_jsonable(attrs), indent=2))

    # ------------------------------------------------------------------ reading
    def episode_ids(self) -> list[str]:
        d = self.root / "episodes"
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(".tmp-"))

    def failed(self) -> list[dict]:
        d = self.root / "failed"
        if not d.is_dir():
            return []
        return [json.loads(p.read_text()) for p in sorted(d.glob("*.json"))]

    def episodes(self) -> Iterator[EpisodeRecord]:
        for eid in self.episode_ids():
            yield self.episode(eid)

    def episode(self, episode_id: str | int) -> EpisodeRecord:
        ids = self.episode_ids()
        if isinstance(episode_id, int):
            if not 0 <= episode_id < len(ids):
                raise DatasetError(f"episode index {episode_id} out of range: the dataset has {len(ids)} episodes "
                                   f"(0..{len(ids) - 1})")
            episode_id = ids[episode_id]
        if episode_id not in ids:
            raise DatasetError(f"no episode {episode_id!r} in {str(self.root)!r}")
        path = self.root / "episodes" / episode_id
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
        return EpisodeRecord(episode_id, path, attrs)

    def __len__(self) -> int:
        return len(self.episode_ids())

    def content_hash(self) -> str:
        """A hash of the episode ids and their attributes (identifies training data)."""
        import hashlib

        h = hashlib.sha256()
        for rec in self.episodes():
            h.update(rec.episode_id.encode())
            h.update(json.dumps(rec.attrs, sort_keys=True).encode())
        return h.hexdigest()[:16]


def _check_id(episode_id: str) -> None:
    if not episode_id or "/" in episode_id or episode_id.startswith("."):
        raise DatasetError(f"invalid episode id {episode_id!r}")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


def _fsync_tree(path: Path) -> None:
    """Flushes every file of a freshly written episode before it is renamed in."""
    for dirpath, _, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
