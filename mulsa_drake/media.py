"""Pictures people look at: sensor videos (OpenCV), snapshots, spectrogram plots.

All files are written atomically (temp file in the same folder, then rename).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from mulsa_drake.io import set_default_mode
from mulsa_drake.sensors.gelsight_render import pressure_heatmap, write_png


class AtomicVideoWriter:
    """An OpenCV mp4 writer that only shows the file once it is complete."""

    def __init__(self, path: str | Path, fps: float, size_wh: tuple[int, int]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.path.suffix or ".mp4",
                                   dir=self.path.parent)
        os.close(fd)
        set_default_mode(tmp)
        self._tmp = tmp
        self._size = size_wh
        self._writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size_wh)
        if not self._writer.isOpened():
            os.unlink(tmp)
            raise OSError(f"OpenCV cannot write video {self.path}")
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        if rgb.shape[1::-1] != self._size:
            raise ValueError(f"frame size {rgb.shape[1::-1]} != video size {self._size}")
        self._writer.write(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> Path:
        self._writer.release()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.release()
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)


def label(image: np.ndarray, text: str, origin=(8, 22), scale: float = 0.55) -> np.ndarray:
    """Writes ``text`` on a copy of an RGB image (white with a dark outline)."""
    out = np.ascontiguousarray(image.copy())
    cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def tactile_panel(left_image, right_image, left_pressure, right_pressure, *, t: float,
                  max_pressure_pa: float = 1.5e5) -> np.ndarray:
    """Both pads' GelSight images (top) over their pressure heat maps (bottom)."""
    top = np.concatenate([label(left_image, "left pad"), label(right_image, "right pad")], axis=1)
    heat = [pressure_heatmap(p, max_pressure_pa) for p in (left_pressure, right_pressure)]
    bottom = np.concatenate([label(heat[0], f"pressure (0-{max_pressure_pa / 1e3:.0f} kPa)"), heat[1]], axis=1)
    return label(np.concatenate([top, bottom], axis=0), f"t = {t:5.2f} s", origin=(8, top.shape[0] - 10))


class TactileRecorder:
    """Collects both pads' samples during an episode (an EpisodeLoop observer at the
    sensors' rate) and writes a video and/or a PNG snapshot of the moment the scene
    pushed hardest on the held object."""

    def __init__(self, station, video: str | Path | None = None, png: str | Path | None = None):
        if "gelsight_left" not in station.systems:
            raise ValueError("the tactile recording needs the GelSight sensors (scenario.gelsight.enabled)")
        self.station = station
        self.rate_hz = station.systems["gelsight_left"].config.update_rate_hz
        self.png = Path(png) if png else None
        self._writer = None
        self._video = Path(video) if video else None
        self._best = (-1.0, None)

    def __call__(self, root_context) -> None:
        frames = [self.station.systems[f"gelsight_{s}"].get_frame(
            self.station.systems[f"gelsight_{s}"].GetMyContextFromRoot(root_context)) for s in ("left", "right")]
        panel = tactile_panel(frames[0].image, frames[1].image, frames[0].pressure, frames[1].pressure,
                              t=root_context.get_time())
        if self._video is not None:
            if self._writer is None:
                self._writer = AtomicVideoWriter(self._video, self.rate_hz, panel.shape[1::-1])
            self._writer.write(panel)
        # Snapshot at the strongest contact of the held object with the scene.
        sctx = self.station.diagram.GetMyContextFromRoot(root_context)
        load = float(np.linalg.norm(self.station.diagram.GetOutputPort("object.force_W").Eval(sctx)))
        if self.png is not None and load > self._best[0]:
            self._best = (load, panel)

    def finish(self) -> list[Path]:
        written = []
        if self._writer is not None:
            written.append(self._writer.close())
        if self.png is not None and self._best[1] is not None:
            tmp = self.png.with_name(f".{self.png.stem}.tmp.png")
            write_png(tmp, self._best[1])
            os.replace(tmp, self.png)
            written.append(self.png)
        return written
