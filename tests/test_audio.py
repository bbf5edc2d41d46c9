"""Log-mel front end, resampler and WAV I/O (mulsa_drake.audio), checked against the formulas."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mulsa_drake import audio

SR = 16000


def tone(f, seconds=0.5, sr=SR, amp=0.5, phase=0.3):
    t = np.arange(int(round(seconds * sr))) / sr
    return amp * np.sin(2 * np.pi * f * t + phase)


def test_shape_is_64_by_50_for_half_a_second():
    x = np.random.default_rng(0).standard_normal(8000)
    assert audio.log_mel_spectrogram(x).shape == (64, 50)
    assert audio.num_frames(8000) == 50
    # the authors' torchaudio framings, for comparison
    assert audio.log_mel_spectrogram(x, framing="torchaudio").shape == (64, 51)
    assert audio.log_mel_spectrogram(x, framing="none").shape == (64, 48)
    # batch dimensions and torch tensors
    xb = np.stack([x, 2 * x, 3 * x]).reshape(3, 1, 8000)
    assert audio.log_mel_spectrogram(xb).shape == (3, 1, 64, 50)
    lt = audio.log_mel_spectrogram(torch.tensor(xb, dtype=torch.float64))
    assert isinstance(lt, torch.Tensor) and lt.shape == (3, 1, 64, 50)
    np.testing.assert_allclose(lt.numpy(), audio.log_mel_spectrogram(xb), atol=1e-9)
    assert audio.log_mel_spectrogram(x.astype(np.float32)).dtype == np.float32


def test_silence_is_exactly_the_log_floor():
    out = audio.log_mel_spectrogram(np.zeros(8000))
    assert np.all(out == np.log(1e-8))
    out_t = audio.log_mel_spectrogram(torch.zeros(2, 8000))
    assert torch.all(out_t == torch.log(torch.tensor(1e-8, dtype=torch.float32)))


def test_mel_scale_and_filterbank_formula():
    assert audio.hz_to_mel(700.0) == pytest.approx(2595 * np.log10(2))
    f = np.array([0.0, 100.0, 1000.0, 7999.0])
    np.testing.assert_allclose(audio.mel_to_hz(audio.hz_to_mel(f)), f, rtol=1e-12, atol=1e-9)
    edges = audio.mel_frequencies(64, 0.0, 8000.0)
    assert len(edges) == 66 and edges[0] == 0 and edges[-1] == pytest.approx(8000)
    np.testing.assert_allclose(np.diff(audio.hz_to_mel(edges)), audio.hz_to_mel(8000) / 65)
    fb = audio.mel_filterbank(201, 64, SR)
    assert fb.shape == (201, 64) and fb.min() >= 0 and fb.max() <= 1
    bins = np.linspace(0, 8000, 201)
    for m in (0, 10, 40, 63):  # triangle: 0 outside (lower, upper), linear in between
        lo, c, hi = audio.mel_band_edges(64)[m]
        expect = np.clip(np.minimum((bins - lo) / (c - lo), (hi - bins) / (hi - c)), 0, None)
        np.testing.assert_allclose(fb[:, m], expect, atol=1e-12)
    assert np.all(fb.sum(axis=0) > 0)  # no empty filter


@pytest.mark.parametrize("f", [150.0, 440.0, 1000.0, 2500.0, 5200.0, 7300.0])
def test_pure_tone_lands_in_the_mel_band_containing_it(f):
    mel = audio.log_mel_spectrogram(tone(f))
    m = int(np.argmax(mel.mean(axis=1)))
    lo, c, hi = audio.mel_band_edges(64)[m]
    assert lo < f < hi, (f, m, lo, c, hi)
    # the strongest band is the one whose centre is nearest (or next to it)
    centres = audio.mel_band_edges(64)[:, 1]
    assert abs(m - int(np.argmin(np.abs(centres - f)))) <= 1


def test_chirp_peak_bin_rises_monotonically():
    sr, dur, f0, f1 = SR, 2.0, 100.0, 7000.0
    t = np.arange(int(sr * dur)) / sr
    k = np.log(f1 / f0) / dur  # exponential chirp: f(t) = f0 exp(k t)
    x = np.sin(2 * np.pi * f0 * (np.exp(k * t) - 1) / k)
    peak = np.argmax(audio.log_mel_spectrogram(x, sr), axis=0)
    assert np.all(np.diff(peak[2:-2]) >= 0)  # edges excluded: reflect padding
    assert peak[2] < 8 and peak[-3] > 55


def test_frames_are_centred_on_their_hop():
    # frame k is centred on the hop interval [k hop, (k + 1) hop): a click in the middle of
    # that interval (k hop + 80) is strongest in frame k
    for k in (0, 5, 27, 49):
        x = np.zeros(8000)
        x[k * 160 + 80] = 1.0
        energy = audio.log_mel_spectrogram(x).max(axis=0)
        assert int(np.argmax(energy)) == k


def test_resampler_preserves_tones_and_removes_content_above_nyquist():
    fs_in, fs_out = 44100, 16000
    for f in (440.0, 3000.0, 7000.0):
        x = tone(f, 1.0, fs_in, amp=0.8)
        y = audio.resample(x, fs_in, fs_out)
        assert len(y) == 16000
        mid = y[1000:-1000]
        assert np.abs(mid).max() == pytest.approx(0.8, rel=6e-3)  # pass band: < 0.05 dB
        spec = np.abs(np.fft.rfft(mid * np.hanning(len(mid))))
        f_peak = np.fft.rfftfreq(len(mid), 1 / fs_out)[np.argmax(spec)]
        assert abs(f_peak - f) <= 1.0
        # sample times are preserved: y[n] = x(n / fs_out)
        t = np.arange(len(y)) / fs_out
        np.testing.assert_allclose(mid, 0.8 * np.sin(2 * np.pi * f * t + 0.3)[1000:-1000],
                                   atol=5e-3)
    for f in (8200.0, 10000.0, 15000.0):  # above the new Nyquist: attenuated > 70 dB
        y = audio.resample(tone(f, 1.0, fs_in, amp=1.0), fs_in, fs_out)
        assert np.abs(y[1000:-1000]).max() < 3e-4
    # upsampling and batch / dtype handling
    up = audio.resample(tone(1000.0, 0.5, SR), SR, 44100)
    assert len(up) == 22050 and np.abs(up[500:-500]).max() == pytest.approx(0.5, rel=2e-3)
    xb = np.zeros((2, 3, 4410), np.float32)
    assert audio.resample(xb, 44100, 16000).shape == (2, 3, 1600)
    assert audio.resample(xb, 44100, 16000).dtype == np.float32
    tt = audio.resample(torch.ones(4410), 44100, 16000)
    assert isinstance(tt, torch.Tensor) and tt.shape == (1600,)


def test_audio_observation_matches_full_pipeline():
    rng = np.random.default_rng(1)
    buf = rng.standard_normal(4 * 44100) * 0.1
    obs = audio.audio_observation(buf, 44100)
    assert obs.shape == (6, 64, 50)
    ref = audio.log_mel_segments(audio.resample(buf, 44100, 16000), 16000)
    np.testing.assert_allclose(obs, ref, atol=1e-9)


def test_wav_roundtrip_and_atomic_write(tmp_path):
    x = 0.9 * np.sin(np.linspace(0, 200, 4410))
    path = audio.write_wav(tmp_path / "sub" / "a.wav", x, 44100)
    y, rate = audio.read_wav(path)
    assert rate == 44100 and y.shape == x.shape and y.dtype == np.float32
    np.testing.assert_allclose(y, x, atol=0.5 / 32767 + 1e-7)
    assert [p.name for p in path.parent.iterdir()] == ["a.wav"]  # no temp file left
    stereo = np.stack([x, -x], axis=1)
    y2, _ = audio.read_wav(audio.write_wav(tmp_path / "s.wav", stereo, 16000))
    assert y2.shape == (4410, 2)
    clipped, _ = audio.read_wav(audio.write_wav(tmp_path / "c.wav", np.array([2.0, -3.0]), 8000))
    np.testing.assert_allclose(clipped, [1.0, -1.0])


def test_bad_arguments():
    with pytest.raises(ValueError, match="sample_rate"):
        audio.log_mel_spectrogram(np.zeros(8000), sample_rate=0)
    with pytest.raises(ValueError, match="framing 'centre'.*hop_centred"):
        audio.log_mel_spectrogram(np.zeros(8000), framing="centre")
    with pytest.raises(ValueError, match="from_rate"):
        audio.resample(np.zeros(10), -1, 16000)
    with pytest.raises(ValueError, match="to_rate must be an integer"):
        audio.resample(np.zeros(10), 44100, 16000.5)
    with pytest.raises(ValueError, match="rate"):
        audio.write_wav("/tmp/never.wav", np.zeros(3), 0)
