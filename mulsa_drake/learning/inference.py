"""Online inference: raw-observation preprocessing and a streaming 10 Hz policy.

:class:`ObservationPreprocessor` turns one tick's raw sensor data into model inputs exactly
as the training loader does (resize, centre crop, tactile difference to the episode's
first frame, log-mel of the last 0.5 s of audio at 16 kHz).

:class:`StreamingPolicy` keeps the history of one episode and, at each tick t, builds the
window (observations at t - 0.5 j, latest at or before, first one repeated before the
start) and runs the model. With ``use_cache=True`` each new observation is encoded once
and its feature kept while later windows still use it (the next 5 steps at 10 Hz with
0.5 s spacing), so a tick costs one encoder pass per modality instead of N; outputs are
identical to re-encoding the whole window (eval mode, BatchNorm uses running stats).
By default it switches the model's encoders to channels-last memory format
(:meth:`PolicyNet.set_channels_last`), which makes batch-1 CPU convolutions much faster.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import torch

from mulsa_drake.learning import preprocess
from mulsa_drake.learning.dataset import WindowConfig
from mulsa_drake.learning.models import PolicyNet, PolicyOutput


class ObservationPreprocessor:
    """Raw sensor data of one tick -> per-modality model inputs (C, H, W) float tensors.

    ``frontends`` are the resolved names recorded in a checkpoint's ``frontends`` entry
    ({"tactile": "shared"|"private", "audio": ...}); default "auto".
    """

    def __init__(self, window: WindowConfig, frontends: Mapping[str, str] | None = None) -> None:
        self.window = window
        fe = dict(frontends or {})
        self._tdiff, _ = preprocess.get_tactile_difference(fe.get("tactile", "auto"))
        self._resample, self._log_mel, _ = preprocess.get_audio_frontend(fe.get("audio", "auto"))
        self.reset()

    def reset(self) -> None:
        """Start a new episode: the next tactile frames become the difference reference."""
        self._first: tuple[np.ndarray, np.ndarray] | None = None

    def _image(self, frame: np.ndarray, resize_wh, crop_wh) -> np.ndarray:
        img = preprocess.resize_frames(np.asarray(frame)[None], resize_wh)[0]
        x0, y0 = preprocess.crop_offsets(resize_wh, crop_wh, None)
        return img[y0:y0 + crop_wh[1], x0:x0 + crop_wh[0]]

    def camera(self, frame: np.ndarray) -> torch.Tensor:
        w = self.window
        img = self._image(frame, w.camera_resize_wh, w.camera_crop_wh)
        return torch.from_numpy(img).permute(2, 0, 1).float().div_(255.0)

    def tactile(self, left: np.ndarray, right: np.ndarray) -> torch.Tensor:
        w = self.window
        rl = preprocess.resize_frames(np.asarray(left)[None], w.tactile_resize_wh)[0]
        rr = preprocess.resize_frames(np.asarray(right)[None], w.tactile_resize_wh)[0]
        if self._first is None:
            self._first = (rl, rr)
        pads = [preprocess.tactile_difference_u8(r[None], f, self._tdiff)[0]
                for r, f in zip((rl, rr), self._first, strict=True)]
        img = np.concatenate(pads, -1)
        x0, y0 = preprocess.crop_offsets(w.tactile_resize_wh, w.tactile_crop_wh, None)
        img = img[y0:y0 + w.tactile_crop_wh[1], x0:x0 + w.tactile_crop_wh[0]]
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)

    @property
    def tactile_reference(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The (left, right) resized first tactile frames of the episode (None before any)."""
        return self._first

    @tactile_reference.setter
    def tactile_reference(self, value: tuple[np.ndarray, np.ndarray] | None) -> None:
        self._first = value

    def audio(self, buffer: np.ndarray, rate: int, start_sample: int = 0,
              end_sample: int | None = None) -> torch.Tensor:
        """Log-mel (1, 64, 50) of the 0.5 s ending at the end of ``buffer``.

        ``end_sample`` (absolute index): end the window there instead; the samples of
        ``buffer`` after it are seen by the resampler only, as the loader's whole-episode
        resampling sees them (with >= ~2 ms of them the result matches the loader).

        ``buffer`` holds the microphone samples at ``rate`` from absolute sample
        ``start_sample`` of the episode (0: the whole recording so far). Only the needed tail
        is resampled, on the same output grid as resampling the whole episode (as the
        loader does), so the result matches the loader except for the last ~2 ms, where
        the offline resampler also sees samples after t. Missing audio (before t = 0) is
        silence.
        """
        w = self.window
        x = np.asarray(buffer, np.float32).reshape(-1)
        rate, to = int(rate), int(w.audio_rate)
        g = math.gcd(rate, to)
        up, down = to // g, rate // g
        margin = 2 * 64 * max(1, math.ceil(rate / to)) + 8  # > the resampler's filter support
        need_in = math.ceil(w.audio_segment_samples * rate / to) + margin
        n_end = len(x) if end_sample is None else int(end_sample) - start_sample
        if not 0 <= n_end <= len(x):
            raise ValueError(f"end_sample {end_sample} outside the buffer's samples "
                             f"[{start_sample}, {start_sample + len(x)}]")
        s = max(0, n_end - need_in)
        abs_s = start_sample + s
        abs_s -= abs_s % down  # align with the full-episode output grid
        s = max(0, abs_s - start_sample)
        abs_s = start_sample + s
        y = self._resample(x[s:], rate, to) if rate != to else x[s:]
        t_end = (start_sample + n_end) / rate
        end = int(round(t_end * to)) - (abs_s * up) // down  # local output index of t_end
        seg = preprocess.audio_segments(np.asarray(y, np.float32), np.array([end]),
                                        w.audio_segment_samples)
        mel = np.asarray(self._log_mel(seg, w.audio_rate), np.float32)
        return torch.from_numpy(mel[:, None][0])

    def __call__(self, camera=None, tactile_left=None, tactile_right=None, audio=None,
                 audio_rate: int = 44100, audio_start_sample: int = 0
                 ) -> dict[str, torch.Tensor]:
        """Model inputs {"v", "t", "a"} for the modalities given (see the methods)."""
        out = {}
        if camera is not None:
            out["v"] = self.camera(camera)
        if tactile_left is not None:
            out["t"] = self.tactile(tactile_left, tactile_right)
        if audio is not None:
            out["a"] = self.audio(audio, audio_rate, audio_start_sample)
        return out


class StreamingPolicy:
    """Windowed policy over a stream of preprocessed observations (see module docstring)."""

    def __init__(self, model: PolicyNet, *, spacing_s: float = 0.5, use_cache: bool = True,
                 channels_last: bool = True, tol: float = 1e-6) -> None:
        self.model = model.eval()
        if channels_last:  # several times faster for batch-1 convolutions on CPU
            model.set_channels_last(True)
        self.n_obs = model.config.n_obs
        self.spacing_s = spacing_s
        self.use_cache = use_cache
        self.tol = tol
        self.reset()

    def reset(self) -> None:
        self._hist: dict[str, list[tuple[float, torch.Tensor]]] = {
            m: [] for m in self.model.config.modalities}
        self.encoder_calls = 0

    def get_history(self) -> dict[str, list[tuple[float, torch.Tensor]]]:
        """The per-modality history [(t, tensor)] (a copy of the lists; tensors shared)."""
        return {m: list(h) for m, h in self._hist.items()}

    def set_history(self, history: Mapping[str, list]) -> None:
        """Continue from a history of :meth:`get_history` (e.g. kept in a Drake Context)."""
        self._hist = {m: list(history.get(m, ())) for m in self.model.config.modalities}

    def _pick(self, hist: list[tuple[float, torch.Tensor]], t: float) -> list[int]:
        times = np.array([h[0] for h in hist])
        q = t - self.spacing_s * np.arange(self.n_obs - 1, -1, -1)
        idx = np.searchsorted(times, q + self.tol, side="right") - 1
        return np.clip(idx, 0, len(hist) - 1).tolist()

    def _evict(self, hist: list, t: float) -> None:
        horizon = t - self.spacing_s * (self.n_obs - 1) + self.tol
        k = 0  # keep the latest entry at or before the horizon, drop older ones
        while k + 1 < len(hist) and hist[k + 1][0] <= horizon:
            k += 1
        del hist[:k]

    @torch.no_grad()
    def step(self, t: float, obs: Mapping[str, torch.Tensor]) -> PolicyOutput:
        """Add the observations of tick ``t`` ({m: (C, H, W)}) and return the model output."""
        feats = {}
        for m, hist in self._hist.items():
            if m not in obs:
                raise ValueError(f"observation lacks modality {m!r}")
            if hist and t <= hist[-1][0]:
                raise ValueError(f"times must increase: {t} after {hist[-1][0]}")
            x = obs[m]
            if self.use_cache:
                x = self.model.encode(m, x[None])[0]
                self.encoder_calls += 1
            hist.append((float(t), x))
            self._evict(hist, t)
            sel = torch.stack([hist[i][1] for i in self._pick(hist, t)])
            if self.use_cache:
                feats[m] = sel[None]
            else:
                feats[m] = self.model.encode(m, sel)[None]
                self.encoder_calls += len(sel)
        return self.model.fuse(feats)
