"""Audio front end: polyphase resampler, log-mel spectrogram, WAV I/O (numpy; torch accepted).

Log-mel convention (paper: Hann 25 ms, hop 10 ms, 64 mels, 64 x 50 per 0.5 s at 16 kHz;
authors' code: torchaudio defaults, i.e. power 2, HTK mel scale, no filterbank normalisation,
``log(x + 1e-8)``):

* periodic Hann window of ``win_length`` = 25 ms (400 samples at 16 kHz), FFT size
  ``n_fft`` = ``win_length`` (201 frequency bins), hop 10 ms (160 samples);
* framing ``"hop_centred"`` (default): the signal is reflect-padded by
  ``(n_fft - hop) // 2`` samples at the start and ``n_fft - hop - that`` at the end (120 + 120
  at 16 kHz), so frame ``i`` is centred on the hop interval ``[i hop, (i + 1) hop)``; a signal
  of ``L`` samples gives ``L // hop`` frames: 8000 samples -> exactly 50 frames, centred at
  5, 15, ..., 495 ms. ``"torchaudio"`` (``center=True``: reflect-pad ``n_fft // 2`` both sides,
  51 frames for 0.5 s) and ``"none"`` (``center=False``, 48 frames) are available for comparison
  with the authors' code. (Reflect padding needs more samples than the pad; shorter inputs are
  zero-padded instead.)
* triangular HTK mel filterbank over ``[f_min, f_max]`` = ``[0, sample_rate / 2]``, built on the
  ``n_fft // 2 + 1`` equally spaced bin frequencies ``linspace(0, sample_rate / 2)``, unnormalised
  (peak 1), as ``torchaudio.functional.melscale_fbanks(norm=None, mel_scale="htk")``;
* ``log(mel_power + eps)`` with ``eps = 1e-8``: exact silence gives ``log(1e-8)`` everywhere.

This matches ``mulsa_drake.learning.preprocess``'s private convention.

Resampling is a rational polyphase filter: Kaiser-windowed sinc with cutoff (-6 dB point)
``rolloff * min(from_rate, to_rate) / 2`` (default rolloff 0.94: 7.52 kHz for 16 kHz output)
and 48 zero crossings per side, Kaiser beta 9 (44.1 -> 16 kHz: flat within 0.1 dB to 7.2 kHz,
below -90 dB from the new Nyquist 8 kHz up), computed as one matrix product per block of
``up`` output samples (``up / down`` = the reduced rate ratio, 160 / 441); zero
signal assumed outside the input, output sample ``n`` at time ``n / to_rate`` (sample 0 stays
at t = 0), output length ``ceil(L * to_rate / from_rate)``.
"""

from __future__ import annotations

import io
import math
import wave
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from mulsa_drake.io import write_bytes_atomic

__all__ = [
    "hz_to_mel",
    "mel_to_hz",
    "mel_frequencies",
    "mel_band_edges",
    "mel_filterbank",
    "hann_window",
    "num_frames",
    "power_spectrogram",
    "log_mel_spectrogram",
    "log_mel_segments",
    "audio_observation",
    "resample",
    "write_wav",
    "read_wav",
    "LOG_EPS",
    "FRAMINGS",
]

#: epsilon of the log (authors' code): silence maps to log(LOG_EPS).
LOG_EPS = 1e-8
#: framing conventions accepted by ``log_mel_spectrogram``.
FRAMINGS = ("hop_centred", "torchaudio", "none")


def _is_torch(x: Any) -> bool:
    mod = type(x).__module__
    return mod.startswith("torch") and hasattr(x, "detach")


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float, np.integer, np.floating)) and value > 0
            and math.isfinite(float(value))):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


# ------------------------------------------------------------------------------- mel scale

def hz_to_mel(f):
    """HTK mel scale: m = 2595 log10(1 + f / 700)."""
    return 2595.0 * np.log10(1.0 + np.asarray(f, dtype=np.float64) / 700.0)


def mel_to_hz(m):
    """Inverse of ``hz_to_mel``: f = 700 (10^(m / 2595) - 1)."""
    return 700.0 * (10.0 ** (np.asarray(m, dtype=np.float64) / 2595.0) - 1.0)


def mel_frequencies(n_mels: int = 64, f_min: float = 0.0, f_max: float = 8000.0) -> np.ndarray:
    """The ``n_mels + 2`` filter edge frequencies [Hz], equally spaced in HTK mel.

    Filter ``m`` (0-based) rises from ``edges[m]`` to a peak of 1 at ``edges[m + 1]`` and falls
    back to 0 at ``edges[m + 2]``.
    """
    if int(n_mels) != n_mels or n_mels < 1:
        raise ValueError(f"n_mels must be a positive integer, got {n_mels!r}")
    if not (0.0 <= f_min < f_max):
        raise ValueError(f"need 0 <= f_min < f_max, got f_min={f_min!r}, f_max={f_max!r}")
    return mel_to_hz(np.linspace(hz_to_mel(f_min), hz_to_mel(f_max), int(n_mels) + 2))


def mel_band_edges(n_mels: int = 64, f_min: float = 0.0, f_max: float = 8000.0) -> np.ndarray:
    """(n_mels, 3) array of (lower, centre, upper) frequency [Hz] of each mel filter."""
    e = mel_frequencies(n_mels, f_min, f_max)
    return np.stack([e[:-2], e[1:-1], e[2:]], axis=1)


@lru_cache(maxsize=32)
def _mel_filterbank_cached(n_freqs, n_mels, sample_rate, f_min, f_max):
    all_freqs = np.linspace(0.0, sample_rate / 2.0, n_freqs)
    f_pts = mel_frequencies(n_mels, f_min, f_max)
    f_diff = np.diff(f_pts)  # (n_mels + 1,)
    slopes = f_pts[None, :] - all_freqs[:, None]  # (n_freqs, n_mels + 2)
    down = -slopes[:, :-2] / f_diff[:-1]
    up = slopes[:, 2:] / f_diff[1:]
    fb = np.maximum(0.0, np.minimum(down, up))
    fb.setflags(write=False)
    return fb


def mel_filterbank(
    n_freqs: int = 201,
    n_mels: int = 64,
    sample_rate: float = 16000,
    f_min: float = 0.0,
    f_max: float | None = None,
) -> np.ndarray:
    """(n_freqs, n_mels) triangular HTK filterbank, unnormalised (torchaudio's default).

    ``n_freqs`` bins equally spaced on ``[0, sample_rate / 2]`` (``n_fft // 2 + 1``).
    """
    _check_positive("sample_rate", sample_rate)
    if int(n_freqs) != n_freqs or n_freqs < 2:
        raise ValueError(f"n_freqs must be an integer >= 2, got {n_freqs!r}")
    f_max = sample_rate / 2.0 if f_max is None else float(f_max)
    if f_max > sample_rate / 2.0 + 1e-9:
        raise ValueError(f"f_max {f_max!r} exceeds the Nyquist frequency {sample_rate / 2.0!r}")
    return _mel_filterbank_cached(int(n_freqs), int(n_mels), float(sample_rate),
                                  float(f_min), float(f_max))


@lru_cache(maxsize=16)
def _hann_cached(win_length: int, n_fft: int) -> np.ndarray:
    n = np.arange(win_length)
    w = 0.5 - 0.5 * np.cos(2.0 * np.pi * n / win_length)  # periodic Hann
    if n_fft > win_length:  # centre the window in the FFT frame (torch.stft behaviour)
        left = (n_fft - win_length) // 2
        w = np.pad(w, (left, n_fft - win_length - left))
    w.setflags(write=False)
    return w


def hann_window(win_length: int, n_fft: int | None = None) -> np.ndarray:
    """Periodic Hann window (``torch.hann_window`` default), zero-padded centrally to n_fft."""
    n_fft = win_length if n_fft is None else n_fft
    if int(win_length) != win_length or win_length < 2 or n_fft < win_length:
        raise ValueError(f"need integer win_length >= 2 and n_fft >= win_length, got "
                         f"win_length={win_length!r}, n_fft={n_fft!r}")
    return _hann_cached(int(win_length), int(n_fft))


# ------------------------------------------------------------------------------- STFT / mel

def _frame_params(sample_rate, window_s, hop_s, n_fft):
    _check_positive("sample_rate", sample_rate)
    _check_positive("window_s", window_s)
    _check_positive("hop_s", hop_s)
    win = int(round(window_s * sample_rate))
    hop = int(round(hop_s * sample_rate))
    if win < 2 or hop < 1:
        raise ValueError(f"window {window_s!r} s / hop {hop_s!r} s too short at "
                         f"{sample_rate!r} Hz")
    n_fft = win if n_fft is None else int(n_fft)
    if n_fft < win:
        raise ValueError(f"n_fft {n_fft!r} must be >= the window length {win} samples")
    return win, hop, n_fft


def _pads(framing: str, n_fft: int, hop: int) -> tuple[int, int]:
    if framing == "hop_centred":
        total = max(n_fft - hop, 0)
        return total // 2, total - total // 2
    if framing == "torchaudio":
        return n_fft // 2, n_fft // 2
    if framing == "none":
        return 0, 0
    raise ValueError(f"unknown framing {framing!r}; allowed: {', '.join(FRAMINGS)}")


def num_frames(num_samples: int, sample_rate: float = 16000, *, window_s: float = 0.025,
               hop_s: float = 0.010, n_fft: int | None = None,
               framing: str = "hop_centred") -> int:
    """Number of STFT frames ``log_mel_spectrogram`` returns for ``num_samples`` samples."""
    _, hop, n_fft = _frame_params(sample_rate, window_s, hop_s, n_fft)
    left, right = _pads(framing, n_fft, hop)
    padded = int(num_samples) + left + right
    return 0 if padded < n_fft else 1 + (padded - n_fft) // hop


def _np_frames(x: np.ndarray, n_fft: int, hop: int, left: int, right: int) -> np.ndarray:
    if left or right:
        L = x.shape[-1]
        mode = "reflect" if L > max(left, right) else "constant"
        x = np.pad(x, [(0, 0)] * (x.ndim - 1) + [(left, right)], mode=mode)
    if x.shape[-1] < n_fft:
        raise ValueError(f"audio of {x.shape[-1]} samples (after padding) is shorter than one "
                         f"FFT frame ({n_fft} samples)")
    frames = np.lib.stride_tricks.sliding_window_view(x, n_fft, axis=-1)
    return frames[..., ::hop, :]  # (..., frames, n_fft)


def power_spectrogram(audio, sample_rate: float = 16000, *, window_s: float = 0.025,
                      hop_s: float = 0.010, n_fft: int | None = None,
                      framing: str = "hop_centred"):
    """|STFT|^2 with a periodic Hann window: (..., L) -> (..., n_fft // 2 + 1, frames)."""
    win, hop, n_fft = _frame_params(sample_rate, window_s, hop_s, n_fft)
    left, right = _pads(framing, n_fft, hop)
    if _is_torch(audio):
        import torch  # noqa: PLC0415

        x = audio if audio.is_floating_point() else audio.float()
        if left or right:
            shape = x.shape
            x2 = x.reshape(1, -1, shape[-1])
            mode = "reflect" if shape[-1] > max(left, right) else "constant"
            x2 = torch.nn.functional.pad(x2, (left, right), mode=mode)
            x = x2.reshape(*shape[:-1], x2.shape[-1])
        if x.shape[-1] < n_fft:
            raise ValueError(f"audio of {x.shape[-1]} samples (after padding) is shorter than "
                             f"one FFT frame ({n_fft} samples)")
        frames = x.unfold(-1, n_fft, hop)  # (..., frames, n_fft)
        w = torch.tensor(np.array(hann_window(win, n_fft)), dtype=x.dtype, device=x.device)
        spec = torch.fft.rfft(frames * w, dim=-1)
        power = spec.real**2 + spec.imag**2
        return power.transpose(-1, -2)
    x = np.asarray(audio)
    if x.ndim == 0:
        raise ValueError("audio must have at least one dimension (..., samples)")
    x = x.astype(np.float64, copy=False)
    frames = _np_frames(x, n_fft, hop, left, right)
    spec = np.fft.rfft(frames * hann_window(win, n_fft), axis=-1)
    power = spec.real**2 + spec.imag**2
    return np.swapaxes(power, -1, -2)


def log_mel_spectrogram(audio, sample_rate: float = 16000, *, n_mels: int = 64,
                        window_s: float = 0.025, hop_s: float = 0.010,
                        n_fft: int | None = None, f_min: float = 0.0,
                        f_max: float | None = None, eps: float = LOG_EPS,
                        framing: str = "hop_centred"):
    """Log-mel spectrogram ``log(mel(|STFT|^2) + eps)``: (..., L) -> (..., n_mels, frames).

    Accepts a numpy array (returned as numpy; float32 input stays float32, else float64) or a
    torch tensor (computed in torch on its device and dtype). With the defaults, 0.5 s at
    16 kHz (8000 samples) gives 64 x 50. See the module docstring for the conventions.
    """
    power = power_spectrogram(audio, sample_rate, window_s=window_s, hop_s=hop_s,
                              n_fft=n_fft, framing=framing)
    n_freqs = power.shape[-2]
    fb = mel_filterbank(n_freqs, n_mels, sample_rate, f_min, f_max)  # (F, M)
    if _is_torch(power):
        import torch  # noqa: PLC0415

        fbt = torch.tensor(np.array(fb), dtype=power.dtype, device=power.device)
        mel = torch.matmul(power.transpose(-1, -2), fbt).transpose(-1, -2)
        return torch.log(mel + eps)
    mel = np.swapaxes(np.swapaxes(power, -1, -2) @ fb, -1, -2)
    out = np.log(mel + eps)
    in_dtype = np.asarray(audio).dtype
    return out.astype(np.float32) if in_dtype in (np.float32, np.float16) else out


def log_mel_segments(audio, sample_rate: float = 16000, *, num_segments: int = 6,
                     segment_s: float = 0.5, **kwargs):
    """Log-mels of the last ``num_segments`` consecutive segments of ``segment_s`` seconds.

    (L,) -> (num_segments, n_mels, frames), oldest first (the model's N = 6 observations).
    Audio shorter than needed is zero-padded at the start (silence before the episode).
    """
    seg = int(round(segment_s * sample_rate))
    if seg < 1 or int(num_segments) != num_segments or num_segments < 1:
        raise ValueError(f"need segment_s > 0 and a positive integer num_segments, got "
                         f"segment_s={segment_s!r}, num_segments={num_segments!r}")
    need = seg * int(num_segments)
    if _is_torch(audio):
        import torch  # noqa: PLC0415

        x = audio.reshape(-1)
        if x.shape[0] < need:
            x = torch.nn.functional.pad(x, (need - x.shape[0], 0))
        x = x[-need:].reshape(int(num_segments), seg)
    else:
        x = np.asarray(audio).reshape(-1)
        if x.shape[0] < need:
            x = np.concatenate([np.zeros(need - x.shape[0], x.dtype), x])
        x = x[-need:].reshape(int(num_segments), seg)
    return log_mel_spectrogram(x, sample_rate, **kwargs)


def audio_observation(buffer, from_rate: float = 44100, *, to_rate: float = 16000,
                      num_segments: int = 6, segment_s: float = 0.5, **kwargs) -> np.ndarray:
    """Microphone ring buffer (chronological, ``from_rate``) -> (num_segments, 64, 50) input.

    Only the tail needed (plus the resampler's filter support) is resampled; the result is
    identical to resampling the whole buffer as long as the buffer is longer than needed.
    """
    x = np.asarray(buffer, dtype=np.float64).reshape(-1)
    _, down = _ratio(from_rate, to_rate)
    need_out = int(round(segment_s * to_rate)) * int(num_segments)
    margin = 2 * _DEFAULT_ZEROS * max(1, int(math.ceil(from_rate / to_rate))) + 8
    need_in = int(math.ceil(need_out * from_rate / to_rate)) + margin
    start = max(0, x.shape[0] - need_in)
    start -= start % down  # keep the output grid aligned with the full-buffer resampling
    y = resample(x[start:], from_rate, to_rate)  # == resample(x)[start * up // down:]
    return log_mel_segments(y, to_rate, num_segments=num_segments, segment_s=segment_s,
                            **kwargs)


# ------------------------------------------------------------------------------- resampling

_DEFAULT_ZEROS = 48


def _ratio(from_rate, to_rate) -> tuple[int, int]:
    for name, r in (("from_rate", from_rate), ("to_rate", to_rate)):
        _check_positive(name, r)
        if float(r) != int(round(float(r))):
            raise ValueError(f"{name} must be an integer number of Hz, got {r!r}")
    a, b = int(round(float(from_rate))), int(round(float(to_rate)))
    g = math.gcd(a, b)
    return b // g, a // g  # (up, down)


def _kaiser(x: np.ndarray, beta: float) -> np.ndarray:
    """Kaiser window evaluated at x in [-1, 1] (0 outside)."""
    inside = np.abs(x) <= 1.0
    arg = beta * np.sqrt(np.clip(1.0 - x * x, 0.0, None))
    return np.where(inside, np.i0(arg) / np.i0(beta), 0.0)


@lru_cache(maxsize=16)
def _polyphase_table(up: int, down: int, rolloff: float, zeros: int, beta: float):
    """Taps h[phase, j] for output phases 0..up-1 and input offsets j = -J+1..J."""
    cutoff = rolloff * min(1.0, up / down)  # in units of the input Nyquist
    half_width = zeros / cutoff  # filter half-length in input samples
    J = int(math.ceil(half_width))
    offs = np.arange(-J + 1, J + 1)  # input index offset relative to floor(position)
    frac = np.arange(up) * down % up / up  # fractional input position per phase
    t = frac[:, None] - offs[None, :]  # distance (in input samples) from input tap to output
    h = cutoff * np.sinc(cutoff * t) * _kaiser(t / half_width, beta)
    h.setflags(write=False)
    return h, offs, J


@lru_cache(maxsize=16)
def _block_matrix(up: int, down: int, rolloff: float, zeros: int, beta: float):
    """Dense (down + 2J, up) matrix M: one block of ``up`` outputs = window @ M.

    Output ``n = up * b + r`` reads input samples ``down * b - J + c`` for window column ``c``.
    """
    h, offs, J = _polyphase_table(up, down, rolloff, zeros, beta)
    W = down + 2 * J
    M = np.zeros((W, up))
    r = np.arange(up)
    base = r * down // up
    cols = base[:, None] + offs[None, :] + J  # (up, taps), all in [1, W)
    M[cols, r[:, None]] = h
    M.setflags(write=False)
    return M, J


def resample(audio, from_rate: float, to_rate: float, *, rolloff: float = 0.94,
             num_zeros: int = _DEFAULT_ZEROS, kaiser_beta: float = 9.0):
    """Resample (..., L) from ``from_rate`` to ``to_rate`` (integer Hz) with an anti-alias filter.

    Polyphase windowed-sinc (see the module docstring). numpy in, numpy out (float32 stays
    float32, otherwise float64); a torch tensor is resampled in numpy and returned as a tensor.
    """
    if _is_torch(audio):
        import torch  # noqa: PLC0415

        arr = audio.detach().cpu().numpy()
        out = resample(arr, from_rate, to_rate, rolloff=rolloff, num_zeros=num_zeros,
                       kaiser_beta=kaiser_beta)
        return torch.from_numpy(np.ascontiguousarray(out)).to(audio.device)
    if not 0.0 < rolloff <= 1.0:
        raise ValueError(f"rolloff must be in (0, 1], got {rolloff!r}")
    if int(num_zeros) != num_zeros or num_zeros < 1:
        raise ValueError(f"num_zeros must be a positive integer, got {num_zeros!r}")
    up, down = _ratio(from_rate, to_rate)
    x = np.asarray(audio)
    if x.ndim == 0:
        raise ValueError("audio must have at least one dimension (..., samples)")
    out_dtype = np.float32 if x.dtype == np.float32 else np.float64
    if up == down:
        return x.astype(out_dtype, copy=True)
    lead = x.shape[:-1]
    L = x.shape[-1]
    x2 = x.reshape(-1, L).astype(np.float64, copy=False)
    params = (up, down, float(rolloff), int(num_zeros), float(kaiser_beta))
    n_out = -(-L * up // down)
    h, offs, J = _polyphase_table(*params)
    if up * (down + 2 * J) <= 4_000_000:  # blocked matrix product (BLAS), the common case
        M, J = _block_matrix(*params)
        n_blocks = -(-n_out // up)
        W = M.shape[0]
        need = down * (n_blocks - 1) + W
        xp = np.pad(x2, ((0, 0), (J, max(0, need - L - J))))
        win = np.lib.stride_tricks.sliding_window_view(xp, W, axis=-1)[:, : down * n_blocks : down]
        y = (win @ M).reshape(x2.shape[0], -1)[:, :n_out]
    else:  # very large up factor: gather the taps per output sample
        xp = np.pad(x2, ((0, 0), (J, J + 1)))
        y = np.empty((x2.shape[0], n_out), dtype=np.float64)
        chunk = max(1, (1 << 20) // (len(offs) * max(1, x2.shape[0])))
        for s in range(0, n_out, chunk):
            n = np.arange(s, min(n_out, s + chunk))
            idx = (n * down // up)[:, None] + offs[None, :] + J
            y[:, s : s + len(n)] = np.einsum("bnj,nj->bn", xp[:, idx], h[n % up])
    return y.reshape(*lead, n_out).astype(out_dtype, copy=False)


# ------------------------------------------------------------------------------- WAV I/O

def write_wav(path, audio, rate: int) -> Path:
    """Write 16-bit PCM WAV atomically (temp file in the same folder, then rename).

    ``audio`` is float in [-1, 1] (clipped, scaled by 32767, rounded), shape (L,) mono or
    (L, channels); an array of dtype int16 is written as is. Returns the path.
    """
    _check_positive("rate", rate)
    if int(rate) != rate:
        raise ValueError(f"rate must be an integer number of Hz, got {rate!r}")
    x = audio.detach().cpu().numpy() if _is_torch(audio) else np.asarray(audio)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"audio must be (samples,) or (samples, channels), got {x.shape}")
    if x.dtype == np.int16:
        pcm = x
    else:
        xf = np.nan_to_num(x.astype(np.float64), nan=0.0)
        pcm = np.round(np.clip(xf, -1.0, 1.0) * 32767.0).astype(np.int16)
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as w:
        w.setnchannels(pcm.shape[1])
        w.setsampwidth(2)
        w.setframerate(int(rate))
        w.writeframes(np.ascontiguousarray(pcm.astype("<i2")).tobytes())
    return write_bytes_atomic(path, buffer.getvalue())


def read_wav(path) -> tuple[np.ndarray, int]:
    """Read a 16-bit PCM WAV: (float32 audio, shape (L,) or (L, C), rate).

    Samples are scaled by 1 / 32767 (the inverse of ``write_wav``) and clipped to [-1, 1].
    """
    with wave.open(str(path), "rb") as w:
        if w.getsampwidth() != 2:
            raise ValueError(f"{path}: only 16-bit PCM is supported, got "
                             f"{8 * w.getsampwidth()}-bit")
        ch, rate, n = w.getnchannels(), w.getframerate(), w.getnframes()
        data = np.frombuffer(w.readframes(n), dtype="<i2").astype(np.float32) / 32767.0
        np.clip(data, -1.0, 1.0, out=data)
    data = data.reshape(-1, ch)
    return (data[:, 0] if ch == 1 else data), rate
