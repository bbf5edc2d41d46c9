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
        self.rate_hz = station.systems["gelsight_left"].config.frame_rate_hz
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


class AudioRecorder:
    """Collects the microphone's blocks during an episode (an EpisodeLoop observer at
    the microphone's block rate) into one continuous waveform.

    Every sample is taken exactly once: the recorder reads the samples that are new
    since its last call (``sample_count``) from the end of ``audio_buffer``.
    """

    def __init__(self, station):
        if "microphone" not in station.systems:
            raise ValueError("audio recording needs the contact microphone (scenario.microphone.enabled)")
        self.station = station
        cfg = station.scenario.microphone.sensor
        self.sample_rate = int(round(cfg.sample_rate))
        self.rate_hz = 1.0 / cfg.update_period
        self._blocks: list[np.ndarray] = []
        self._count = 0

    def __call__(self, root_context) -> None:
        sctx = self.station.diagram.GetMyContextFromRoot(root_context)
        count = int(self.station.diagram.GetOutputPort("microphone.sample_count").Eval(sctx)[0])
        new = count - self._count
        if new <= 0:
            return
        block = self.station.diagram.GetOutputPort("microphone.audio").Eval(sctx)
        if new != len(block):  # more than one block since the last call: take them from the ring
            block = self.station.diagram.GetOutputPort("microphone.audio_buffer").Eval(sctx)
            if new > len(block):
                raise RuntimeError(f"audio recorder fell behind: {new} new samples, buffer of {len(block)}")
        self._blocks.append(np.array(block[len(block) - new:], dtype=np.float32))
        self._count = count

    @property
    def waveform(self) -> np.ndarray:
        return np.concatenate(self._blocks) if self._blocks else np.zeros(0, np.float32)

    def write_wav(self, path) -> Path:
        from mulsa_drake.audio import write_wav

        return write_wav(path, self.waveform, self.sample_rate)

    def write_spectrogram(self, path, title: str = "") -> Path:
        return plot_log_mel(self.waveform, self.sample_rate, path, title=title)


def plot_log_mel(waveform: np.ndarray, sample_rate: int, path, title: str = "") -> Path:
    """Plots the model's log-mel front end (16 kHz, 64 mels) over a recording (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mulsa_drake.audio import log_mel_spectrogram, mel_frequencies, resample

    x16 = resample(np.asarray(waveform, np.float64), sample_rate, 16000)
    S = np.asarray(log_mel_spectrogram(x16, 16000))
    duration = len(waveform) / sample_rate
    fig, ax = plt.subplots(figsize=(10, 3.2), dpi=110)
    mels = mel_frequencies(64, 0.0, 8000.0)
    im = ax.imshow(S, origin="lower", aspect="auto", cmap="magma", extent=[0, duration, 0, 64])
    ticks = [0, 16, 32, 48, 63]
    ax.set_yticks(ticks, [f"{mels[i] / 1000:.1f}" for i in ticks])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mel band centre (kHz)")
    ax.set_title(title or "contact microphone, log-mel (64 mels, 25 ms Hann, 10 ms hop)")
    fig.colorbar(im, ax=ax, label="log power")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
