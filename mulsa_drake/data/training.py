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


def load_training_episodes(path: str | Path, *, task: str | None = None, camera_wh=None, tactile_wh=None,
                           include_failed: bool = False) -> list[Episode]:
    """Reads a dataset's episodes as ``Episode`` objects for training.

    ``camera_wh``/``tactile_wh`` resize frames on load with the loader's own resize
    (the loader's later resize to the same size is then the identity), which keeps
    memory small. Raises DatasetError for a missing, empty or other-task dataset.
    """
    from mulsa_drake.learning.preprocess import resize_frames

    ds = Dataset.open(path)
    if task is not None and ds.task != task:
        raise DatasetError(f"dataset {str(path)!r} holds task {ds.task!r}, not {task!r}")
    episodes = []
    for rec in ds.episodes():
        if not include_failed and not rec.attrs.get("success", False):
            continue
        g = rec.group()
        needed = ("observation.images.camera", "observation.images.tactile_left", "observation.audio", "action")
        missing = [k for k in needed if k not in g]
        if missing:
            raise DatasetError(f"episode {rec.episode_id} lacks {missing}: record with the camera, GelSight "
                               "and microphone enabled to train on it")
        cam = g["observation.images.camera"][...]
        source_wh = (int(cam.shape[2]), int(cam.shape[1]))
        left, right = g["observation.images.tactile_left"][...], g["observation.images.tactile_right"][...]
        if camera_wh is not None:
            cam = resize_frames(cam, tuple(camera_wh))
        if tactile_wh is not None:
            left, right = resize_frames(left, tuple(tactile_wh)), resize_frames(right, tuple(tactile_wh))
        rate = int((rec.attrs.get("rates") or {}).get("audio_hz") or 44100)
        episodes.append(Episode(
            task=ds.task, condition=rec.attrs["condition"], episode_id=rec.episode_id,
            camera_times=g["observation.images.camera.timestamp"][...], camera=cam,
            tactile_times=g["observation.images.tactile.timestamp"][...], tactile_left=left, tactile_right=right,
            audio=g["observation.audio"][...].astype(np.float32), audio_rate=rate,
            action_times=g["action.timestamp"][...], action=g["action"][...].astype(np.int8),
            proprio={"ee_pose": _ee_pose6(g["observation.state.tcp_pose"][...])},
            camera_source_wh=source_wh, plant_time_step=_recorded_time_step(rec.attrs.get("scenario")),
        ))
    if not episodes:
        raise DatasetError(f"dataset {str(path)!r} has no successful episodes to train on")
    return episodes
