"""Per-frame preprocessing shared by the training loader and online inference.

Image path: resize the whole frame to ``resize_wh`` (cv2 INTER_AREA), then crop
``crop_wh`` (random offset in training, centre otherwise); model input is float in [0, 1],
channels first. Tactile path: each pad's resized frame minus the episode's first resized
frame, +0.5, clipped to [0, 1] (authors' code), both pads stacked as 6 channels.
Audio path: resample to 16 kHz, then a 64 x 50 log-mel per 0.5 s segment.

The tactile difference, resampler and log-mel come from the shared modules
(``mulsa_drake.sensors.gelsight.tactile_difference_image``, ``mulsa_drake.audio.resample``
and ``mulsa_drake.audio.log_mel_spectrogram``) when those exist; otherwise (or with
``frontend="private"``) the private equivalents below are used. Which one was used is
recorded in the checkpoint so inference can use the same one.

Private log-mel convention (torchaudio-like defaults): Hann window 25 ms (n_fft = 400 at
16 kHz, periodic window), hop 10 ms (160), power 2, HTK mel scale, 64 mels over 0..8 kHz,
no filterbank normalisation, log(x + 1e-8). To get exactly 50 frames from 0.5 s (8000
samples) each frame is centred on its 10 ms hop bin: the segment is reflect-padded by
(n_fft - hop) / 2 = 120 samples each side, giving 1 + (8000 + 240 - 400) // 160 = 50
frames centred at 5, 15, ..., 495 ms.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np
import torch

FRONTENDS = ("auto", "shared", "private")


# ---------------------------------------------------------------- images

def resize_frames(frames: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, h, w, 3) uint8 with cv2 INTER_AREA (``wh`` = (w, h))."""
    w, h = int(wh[0]), int(wh[1])
    if frames.shape[1:3] == (h, w):
        return np.ascontiguousarray(frames)
    out = np.empty((len(frames), h, w, frames.shape[-1]), np.uint8)
    for i, f in enumerate(frames):
        out[i] = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
    return out


def crop_offsets(resize_wh: tuple[int, int], crop_wh: tuple[int, int],
                 rng: np.random.Generator | None) -> tuple[int, int]:
    """(x0, y0) of the crop: uniform random with ``rng``, centre (floor) without."""
    dx, dy = resize_wh[0] - crop_wh[0], resize_wh[1] - crop_wh[1]
    if dx < 0 or dy < 0:
        raise ValueError(f"crop {crop_wh} is larger than the resized frame {resize_wh}")
    if rng is None:
        return dx // 2, dy // 2
    return int(rng.integers(0, dx + 1)), int(rng.integers(0, dy + 1))


def _private_tactile_difference(frame: np.ndarray, first_frame: np.ndarray) -> np.ndarray:
    diff = frame.astype(np.float32) / 255.0 - first_frame.astype(np.float32) / 255.0 + 0.5
    return np.clip(diff, 0.0, 1.0)


def get_tactile_difference(frontend: str = "auto") -> tuple[Callable, str]:
    """(function, resolved name) for the tactile difference image."""
    _check_frontend(frontend)
    if frontend in ("auto", "shared"):
        try:  # the Drake-free module first; mulsa_drake.sensors.gelsight re-exports it
            try:
                from mulsa_drake.sensors.gelsight_render import (  # noqa: PLC0415
                    tactile_difference_image,
                )
            except ImportError:
                from mulsa_drake.sensors.gelsight import tactile_difference_image  # noqa: PLC0415

            return tactile_difference_image, "shared"
        except ImportError:
            if frontend == "shared":
                raise ValueError("frontend='shared' but mulsa_drake.sensors.gelsight."
                                 "tactile_difference_image is not available") from None
    return _private_tactile_difference, "private"


def tactile_difference_u8(frames: np.ndarray, first_frame: np.ndarray,
                          fn: Callable) -> np.ndarray:
    """Difference images of (T, H, W, 3) uint8 frames as uint8 (value = 255 * diff)."""
    out = np.empty(frames.shape, np.uint8)
    for i, f in enumerate(frames):
        d = np.asarray(fn(f, first_frame))
        if d.dtype == np.uint8:
            out[i] = d
        else:
            out[i] = np.clip(np.rint(d.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return out


# ---------------------------------------------------------------- audio

def _check_frontend(frontend: str) -> None:
    if frontend not in FRONTENDS:
        raise ValueError(f"unknown frontend {frontend!r}; expected one of {FRONTENDS}")


def _private_resample(audio: np.ndarray, from_rate: int, to_rate: int,
                      half_width: int = 16) -> np.ndarray:
    """Windowed-sinc polyphase resampler (Kaiser window, beta 8.6, cut-off 0.95 Nyquist)."""
    x = np.asarray(audio, np.float64)
    if from_rate == to_rate:
        return x.astype(np.float32)
    g = math.gcd(int(from_rate), int(to_rate))
    up, down = int(to_rate) // g, int(from_rate) // g
    n_out = (len(x) * up) // down
    cutoff = 0.95 * min(1.0, to_rate / from_rate)  # relative to the input Nyquist
    reach = int(math.ceil(half_width / cutoff))
    taps = 2 * reach
    # phase table: output n sits at input position n*down/up = base + p/up
    p = np.arange(up)[:, None]
    k = np.arange(-reach + 1, reach + 1)[None, :]
    dist = k - p / up  # input sample offset minus fractional position
    win = np.kaiser(2 * taps + 1, 8.6)
    wpos = np.clip((dist / reach + 1.0) * taps, 0, 2 * taps)
    window = np.interp(wpos, np.arange(2 * taps + 1), win)
    table = cutoff * np.sinc(cutoff * dist) * window
    table /= table.sum(axis=1, keepdims=True)
    xp = np.concatenate([np.zeros(reach), x, np.zeros(reach + 1)])
    out = np.empty(n_out, np.float64)
    chunk = 1 << 15
    for s in range(0, n_out, chunk):
        n = np.arange(s, min(n_out, s + chunk))
        base = (n * down) // up
        phase = (n * down) % up
        idx = base[:, None] + k + reach
        out[s:s + len(n)] = np.einsum("ij,ij->i", xp[idx], table[phase])
    return out.astype(np.float32)


def _hz_to_mel(f):
    return 2595.0 * np.log10(1.0 + np.asarray(f, np.float64) / 700.0)


def _mel_to_hz(m):
    return 700.0 * (10.0 ** (np.asarray(m, np.float64) / 2595.0) - 1.0)


@lru_cache(maxsize=8)
def mel_filterbank(n_freqs: int, n_mels: int, sample_rate: int,
                   f_min: float = 0.0, f_max: float | None = None) -> torch.Tensor:
    """(n_freqs, n_mels) triangular HTK filterbank, no normalisation (torchaudio default)."""
    f_max = sample_rate / 2 if f_max is None else f_max
    all_freqs = np.linspace(0, sample_rate // 2, n_freqs)
    f_pts = _mel_to_hz(np.linspace(_hz_to_mel(f_min), _hz_to_mel(f_max), n_mels + 2))
    f_diff = f_pts[1:] - f_pts[:-1]
    slopes = f_pts[None, :] - all_freqs[:, None]
    down = -slopes[:, :-2] / f_diff[:-1]
    up = slopes[:, 2:] / f_diff[1:]
    fb = np.maximum(0.0, np.minimum(down, up))
    return torch.from_numpy(fb.astype(np.float32))


def _private_log_mel_batch(segments: np.ndarray, sample_rate: int = 16000,
                           n_mels: int = 64) -> np.ndarray:
    """(S, L) waveform segments -> (S, n_mels, frames) log-mel (see module docstring)."""
    n_fft = int(round(0.025 * sample_rate))
    hop = int(round(0.010 * sample_rate))
    x = torch.as_tensor(np.asarray(segments, np.float32))
    pad = (n_fft - hop) // 2
    x = torch.nn.functional.pad(x[:, None, :], (pad, pad), mode="reflect")[:, 0]
    spec = torch.stft(x, n_fft=n_fft, hop_length=hop, win_length=n_fft,
                      window=torch.hann_window(n_fft), center=False, return_complex=True)
    power = spec.real**2 + spec.imag**2  # (S, n_freqs, frames)
    fb = mel_filterbank(n_fft // 2 + 1, n_mels, sample_rate)
    mel = torch.einsum("sft,fm->smt", power, fb)
    return torch.log(mel + 1e-8).numpy()


def get_audio_frontend(frontend: str = "auto") -> tuple[Callable, Callable, str]:
    """(resample(audio, from, to), log_mel_batch(segments, rate), resolved name)."""
    _check_frontend(frontend)
    if frontend in ("auto", "shared"):
        try:
            from mulsa_drake.audio import log_mel_spectrogram, resample  # noqa: PLC0415

            def shared_batch(segments: np.ndarray, sample_rate: int = 16000,
                             n_mels: int = 64) -> np.ndarray:
                segs = np.asarray(segments, np.float32)
                if len(segs) == 0:
                    return np.zeros((0, n_mels, 50), np.float32)
                return np.asarray(log_mel_spectrogram(segs, sample_rate, n_mels=n_mels),
                                  np.float32)

            def shared_resample(audio, from_rate, to_rate):
                return np.asarray(resample(audio, from_rate, to_rate), np.float32)

            return shared_resample, shared_batch, "shared"
        except ImportError:
            if frontend == "shared":
                raise ValueError("frontend='shared' but mulsa_drake.audio.resample / "
                                 "log_mel_spectrogram are not available") from None
    return _private_resample, _private_log_mel_batch, "private"


def audio_segments(audio_16k: np.ndarray, end_samples: np.ndarray, length: int) -> np.ndarray:
    """(S, length) segments ending (exclusive) at ``end_samples``; zeros outside the signal."""
    x = np.asarray(audio_16k, np.float32)
    ends = np.asarray(end_samples, np.int64)
    out = np.zeros((len(ends), length), np.float32)
    for i, e in enumerate(ends):
        s = e - length
        lo, hi = max(s, 0), min(e, len(x))
        if hi > lo:
            out[i, lo - s:hi - s] = x[lo:hi]
    return out
