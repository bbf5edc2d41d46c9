"""FusionPolicySystem step latency with and without the per-frame embedding cache.

One 10 Hz step = what the policy system's update does: preprocess the tick's raw sensor
data at the station's sizes (camera 320 x 240 RGBA, two GelSight 400 x 300 RGB, the 4 s
microphone buffer at 44.1 kHz) with ObservationPreprocessor and run StreamingPolicy
(torch.inference_mode, channels-last), on one thread. Random weights (latency does not
depend on them). Prints median / p90 ms per step after a warm-up of 6 ticks.

    .venv/bin/python benchmarks/bench_policy.py [--ticks 40] [--configs paper quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mulsa_drake.learning.dataset import WindowConfig
from mulsa_drake.learning.inference import ObservationPreprocessor, StreamingPolicy
from mulsa_drake.learning.models import ModelConfig, build_model
from mulsa_drake.learning.testing import TINY_MODEL, TINY_WINDOW

CONFIGS = {
    "paper": ({}, {}),
    "quick": (dict(camera_resize_wh=(64, 48), camera_crop_wh=(64, 48), tactile_resize_wh=(70, 52),
                   tactile_crop_wh=(64, 48)), dict(feature_dim=64, mlp_hidden=(256, 256))),
    "tiny": (TINY_WINDOW, TINY_MODEL),
    # the reproduce presets (mulsa_drake.reproduce.PRESETS): small conv encoders
    "repro-quick": (dict(camera_resize_wh=(64, 48), camera_crop_wh=(64, 48), tactile_resize_wh=(70, 52),
                         tactile_crop_wh=(64, 48)),
                    dict(feature_dim=64, mlp_hidden=(256, 256), encoder="small_cnn", coord_conv=True)),
    "repro-cpu": ({}, dict(feature_dim=128, mlp_hidden=(512, 512), encoder="small_cnn", coord_conv=True)),
}


def bench(name: str, use_cache: bool, ticks: int, method: str = "mulsa") -> tuple[float, float, float]:
    wkw, mkw = CONFIGS[name]
    window = WindowConfig(**wkw)
    model = build_model(ModelConfig.for_window(window, method=method, modalities="vat", **mkw),
                        load_pretrained=False)
    pre = ObservationPreprocessor(window)
    pol = StreamingPolicy(model, use_cache=use_cache)
    rng = np.random.default_rng(0)
    cam = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    left = rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)
    audio = rng.normal(0, 0.1, 176400).astype(np.float32)
    times, pre_times = [], []
    for k in range(ticks + 6):
        t0 = time.perf_counter()
        obs = pre(camera=cam, tactile_left=left, tactile_right=right, audio=audio, audio_rate=44100,
                  audio_start_sample=k * 4410)
        t1 = time.perf_counter()
        with torch.inference_mode():
            pol.step(k * 0.1, obs)
        t2 = time.perf_counter()
        if k >= 6:
            times.append(t2 - t0)
            pre_times.append(t1 - t0)
    ms = np.asarray(times) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 90)), float(np.median(pre_times) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=40)
    ap.add_argument("--configs", nargs="+", default=["paper", "quick", "repro-quick", "repro-cpu"],
                    choices=sorted(CONFIGS))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.ticks} ticks")
    print(f"{'config':8s} {'cache':6s} {'median ms':>10s} {'p90 ms':>8s} {'preproc ms':>11s}")
    for name in args.configs:
        for use_cache in (True, False):  # interleaved per config
            med, p90, pre = bench(name, use_cache, args.ticks)
            print(f"{name:8s} {'on' if use_cache else 'off':6s} {med:10.1f} {p90:8.1f} {pre:11.1f}")


if __name__ == "__main__":
    main()
