"""From the on-disk dataset to the learning code's in-memory :class:`Episode` objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mulsa_drake.data.store import Dataset, DatasetError
from mulsa_drake.learning.episode import Episode


def _ee_pose6(tcp_pose7: np.ndarray) -> np.ndarray:
    """(K, 7) p_WT xyz + quaternion wxyz -> (K, 6) p_WT (m) + the tool axis z_T in World
    (unit vector): the auxiliary pose target. Unlike roll-pitch-yaw it has no wrap at
    +-pi, where a downward-pointing tool's roll sits."""
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RotationMatrix

    out = np.zeros((len(tcp_pose7), 6))
    for i, p in enumerate(tcp_pose7):
        q = np.asarray(p[3:], float)
        out[i, :3] = p[:3]
        out[i, 3:] = RotationMatrix(Quaternion(q / np.linalg.norm(q))).matrix()[:, 2]
    return out


def _recorded_time_step(scenario_yaml) -> float | None:
    """plant.time_step (s) of an episode's recorded scenario (None: not recorded)."""
    import yaml

    if not scenario_yaml:
        return None
    raw = yaml.safe_load(scenario_yaml) or {}
    dt = (raw.get("plant") or {}).get("time_step") if isinstance(raw, dict) else None
    return None if dt is None else float(dt)


#: The arrays of a stored episode that training reads.
TRAINING_KEYS = ("observation.images.camera", "observation.images.camera.timestamp",
                 "observation.images.tactile_left", "observation.images.tactile_right",
                 "observation.images.tactile.timestamp", "observation.audio", "action", "action.timestamp",
                 "observation.state.tcp_pose")
#: Folder, inside a dataset, of its training views (:func:`write_training_view`).
TRAINING_VIEW_DIR = "training_views"
_VIEW_VERSION = 2  # 2: the load on the held object (packing)


def training_view(arrays, camera_wh=None, tactile_wh=None) -> dict[str, np.ndarray]:
    """What training reads of one episode, from its stored ``arrays`` (numpy or zarr arrays by
    key, :data:`TRAINING_KEYS`): frames resized to ``camera_wh`` / ``tactile_wh`` (w, h) px with
    the loader's own resize (None: as recorded), float32 audio, int8 actions, the (K, 6) pose
    target (:func:`_ee_pose6`), the (K,) load on the held object (N, where the task records
    ``privileged.force``: packing), and ``camera_source_wh``, the recorded (w, h)."""
    from mulsa_drake.learning.preprocess import resize_frames

    cam = np.asarray(arrays["observation.images.camera"][...])
    left = np.asarray(arrays["observation.images.tactile_left"][...])
    right = np.asarray(arrays["observation.images.tactile_right"][...])
    view = {"camera_source_wh": np.array([cam.shape[2], cam.shape[1]], np.int64)}
    if camera_wh is not None:
        cam = resize_frames(cam, tuple(camera_wh))
    if tactile_wh is not None:
        left, right = resize_frames(left, tuple(tactile_wh)), resize_frames(right, tuple(tactile_wh))
    view.update(camera=cam, tactile_left=left, tactile_right=right,
                camera_times=np.asarray(arrays["observation.images.camera.timestamp"][...]),
                tactile_times=np.asarray(arrays["observation.images.tactile.timestamp"][...]),
                audio=np.asarray(arrays["observation.audio"][...]).astype(np.float32),
                action_times=np.asarray(arrays["action.timestamp"][...]),
                action=np.asarray(arrays["action"][...]).astype(np.int8),
                ee_pose=_ee_pose6(np.asarray(arrays["observation.state.tcp_pose"][...])))
    if "privileged.force" in arrays:
        view["load"] = np.asarray(arrays["privileged.force"][...], np.float32).reshape(-1)
    return view


def _size_label(wh) -> str:
    return "recorded" if wh is None else f"{int(wh[0])}x{int(wh[1])}"


def training_view_path(root: str | Path, episode_id: str, camera_wh=None, tactile_wh=None) -> Path:
    """Where a dataset keeps an episode's training view at these frame sizes."""
    return (Path(root) / TRAINING_VIEW_DIR / f"camera_{_size_label(camera_wh)}_tactile_{_size_label(tactile_wh)}"
            / f"{episode_id}.npz")


def _stamp(attrs: dict) -> str:
    """Identifies the stored episode a view was made of (its attributes: seed, scenario, outcome)."""
    import hashlib
    import json

    return hashlib.sha256(json.dumps(attrs, sort_keys=True, default=str).encode()).hexdigest()


def write_training_view(root: str | Path, episode_id: str, view: dict, attrs: dict, camera_wh=None,
                        tactile_wh=None) -> Path:
    """Stores ``view`` (:func:`training_view` of the episode with stored attributes ``attrs``)
    in the dataset, atomically, uncompressed: reading it back costs a fraction of decoding the
    episode's zarr chunks (one per frame) and resizing them again."""
    import io

    from mulsa_drake.io import write_bytes_atomic

    buf = io.BytesIO()
    np.savez(buf, _stamp=np.array(_stamp(attrs)), _version=np.array(_VIEW_VERSION), **view)
    return write_bytes_atomic(training_view_path(root, episode_id, camera_wh, tactile_wh), buf.getvalue())


def _read_training_view(path: Path, attrs: dict) -> dict | None:
    """The stored view, or None if it is missing, unreadable, or of another episode or version."""
    import zipfile

    try:
        with np.load(path) as z:
            if str(z["_stamp"]) != _stamp(attrs) or int(z["_version"]) != _VIEW_VERSION:
                return None
            return {k: z[k] for k in z.files if not k.startswith("_")}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def load_training_episodes(path: str | Path, *, task: str | None = None, camera_wh=None, tactile_wh=None,
                           include_failed: bool = False, use_views: bool = True) -> list[Episode]:
    """Reads a dataset's episodes as ``Episode`` objects for training.

    ``camera_wh``/``tactile_wh`` resize frames on load with the loader's own resize
    (the loader's later resize to the same size is then the identity), which keeps
    memory small. With ``use_views`` each episode comes from its stored training view at
    these sizes (:func:`write_training_view`; the collection writes them when asked, the
    first load writes the missing ones), identical to decoding and resizing it again.
    Raises DatasetError for a missing, empty or other-task dataset.
    """
    ds = Dataset.open(path)
    if task is not None and ds.task != task:
        raise DatasetError(f"dataset {str(path)!r} holds task {ds.task!r}, not {task!r}")
    episodes = []
    for rec in ds.episodes():
        if not include_failed and not rec.attrs.get("success", False):
            continue
        vpath = training_view_path(ds.root, rec.episode_id, camera_wh, tactile_wh)
        view = _read_training_view(vpath, rec.attrs) if use_views else None
        if view is None:
            g = rec.group()
            missing = [k for k in TRAINING_KEYS if k not in g]
            if missing:
                raise DatasetError(f"episode {rec.episode_id} lacks {missing}: record with the camera, GelSight "
                                   "and microphone enabled to train on it")
            view = training_view(g, camera_wh, tactile_wh)
            if use_views:
                try:
                    write_training_view(ds.root, rec.episode_id, view, rec.attrs, camera_wh, tactile_wh)
                except OSError:
                    pass  # a read-only dataset: load it the long way next time too
        rate = int((rec.attrs.get("rates") or {}).get("audio_hz") or 44100)
        proprio = {"ee_pose": view["ee_pose"]}
        if "load" in view:
            proprio["load"] = view["load"]
        episodes.append(Episode(
            task=ds.task, condition=rec.attrs["condition"], episode_id=rec.episode_id,
            camera_times=view["camera_times"], camera=view["camera"],
            tactile_times=view["tactile_times"], tactile_left=view["tactile_left"],
            tactile_right=view["tactile_right"], audio=view["audio"], audio_rate=rate,
            action_times=view["action_times"], action=view["action"], proprio=proprio,
            camera_source_wh=tuple(int(v) for v in view["camera_source_wh"]),
            plant_time_step=_recorded_time_step(rec.attrs.get("scenario")),
        ))
    if not episodes:
        raise DatasetError(f"dataset {str(path)!r} has no successful episodes to train on")
    return episodes
