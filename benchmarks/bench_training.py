"""Training throughput and inference latency of the MulSA policy (prints a table).

1. Training samples per second (collate + forward + backward + AdamW step, batch 32) for
   the paper and quick configs, naive per-window encoding (random batches, every window's
   N frames encoded) vs frame-shared encoding (frame-sharing batches, each distinct frame
   encoded once), measured interleaved step by step in one run so both see the same
   machine load. Medians over the timed steps.
2. Single-observation inference latency on one core (torch.set_num_threads(1)) of the
   streaming policy with and without the per-frame embedding cache.
3. The weighted BatchNorm's per-sample statistics on one thread, at the quick small CNN's
   four activation shapes for a batch of distinct frames: ``torch.var_mean`` and
   ``einsum`` (before session 14) against the two-pass mean / centred square and the
   product sum that ``_WeightedBatchNormFn`` uses, interleaved, medians, with the largest
   error of the variances (against float64) relative to var + eps.

Data: synthetic episodes at the real sensor resolutions (camera 320 x 240, GelSight
400 x 300, audio 44.1 kHz). Usage::

    .venv/bin/python benchmarks/bench_training.py [--steps 3] [--configs paper,quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from mulsa_drake.learning.dataset import (
    FrameSharingBatchSampler,
    RandomBatchSampler,
    WindowDataset,
)
from mulsa_drake.learning.episode import synthetic_episode
from mulsa_drake.learning.inference import StreamingPolicy
from mulsa_drake.learning.models import (
    build_model,
    count_parameters,
    per_sample_dot,
    per_sample_mean_var,
    policy_loss,
)
from mulsa_drake.learning.train import available_cores, make_train_config, resolve_device


def cpu_pressure() -> str:
    """Linux PSI 'some avg60' (% of time runnable tasks waited for a CPU): other load."""
    try:
        with open("/proc/pressure/cpu") as f:
            return f.readline().split()[2].split("=")[1] + " %"
    except (OSError, IndexError):
        return "n/a"


def make_episodes(n: int, duration_s: float):
    return [synthetic_episode("packing", s, duration_s, camera_wh=(320, 240),
                              tactile_wh=(400, 300), camera_hz=30.0, tactile_hz=15.0,
                              audio_rate=44100) for s in range(n)]


def bench_training(name, cfg, episodes, steps, batch_size, device):
    t0 = time.perf_counter()
    ds = WindowDataset(episodes, cfg.window, cfg.model.modalities, training=True)
    cache_s = time.perf_counter() - t0
    torch.manual_seed(0)
    model = build_model(cfg.model)
    model.set_normalization(ds.normalization_stats())
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    naive_batches = iter(RandomBatchSampler(ds, batch_size, seed=0))
    shared_batches = iter(FrameSharingBatchSampler(ds, batch_size, seed=0, chunk_len=16))
    rng = np.random.default_rng(0)
    times = {"naive": [], "shared": []}
    frames = {"naive": [], "shared": []}

    def step(kind):
        idx = next(naive_batches if kind == "naive" else shared_batches)
        if len(idx) < batch_size:
            raise RuntimeError("dataset too small for the requested number of steps")
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        b = ds.collate(idx, rng).to(device)
        inputs = b.dense() if kind == "naive" else b.inputs
        out = model(inputs)
        loss, _ = policy_loss(out, b.labels, b.actions)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        n_frames = (sum(v.shape[0] * v.shape[1] for v in inputs.values()) if kind == "naive"
                    else sum(s.frames.shape[0] for s in inputs.values()))
        return time.perf_counter() - t, n_frames

    for kind in ("naive", "shared"):  # warm-up
        step(kind)
    for _ in range(steps):
        for kind in ("naive", "shared"):
            dt, nf = step(kind)
            times[kind].append(dt)
            frames[kind].append(nf)
    res = {}
    for kind in times:
        med = statistics.median(times[kind])
        res[kind] = dict(step_s=med, samples_per_s=batch_size / med,
                         frames_encoded=statistics.mean(frames[kind]))
    return dict(config=name, params=count_parameters(model), cache_build_s=cache_s,
                windows=len(ds), **res,
                speedup=res["shared"]["samples_per_s"] / res["naive"]["samples_per_s"])


def bench_latency(name, cfg, episodes, ticks):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    ds = WindowDataset(episodes[:1], cfg.window, cfg.model.modalities, training=False)
    model = build_model(cfg.model).eval()
    model.set_normalization(ds.normalization_stats())
    b = ds.collate(list(range(min(len(ds), ticks + 5))))
    # per-tick observations: the newest frame of each window
    obs = [{m: s.frames[s.index[i, -1]] for m, s in b.inputs.items()} for i in range(b.size)]
    res = {}
    for use_cache in (False, True):
        pol = StreamingPolicy(model, use_cache=use_cache)
        lat = []
        for i, o in enumerate(obs):
            t = time.perf_counter()
            pol.step(0.1 * i, o)
            lat.append(time.perf_counter() - t)
        res["cached" if use_cache else "uncached"] = statistics.median(lat[5:])  # steady state
    return dict(config=name, **res)


def _stats_before(x, gy):
    """The weighted BatchNorm's statistics as computed before session 14."""
    var_u, mean_u = torch.var_mean(x, dim=(2, 3), unbiased=False)
    return mean_u, var_u, torch.einsum("uchw,uchw->uc", gy, x)


def _stats_now(x, gy):
    return (*per_sample_mean_var(x), per_sample_dot(gy, x))


def bench_batchnorm_stats(frames: int, reps: int) -> list[dict]:
    """Rows per activation shape: ms of the statistics before / now (see the docstring)."""
    torch.set_num_threads(1)
    rows = []
    g = torch.Generator().manual_seed(0)
    for c, h, w in ((16, 24, 32), (32, 12, 16), (64, 6, 8), (64, 3, 4)):
        x = torch.relu(torch.randn(frames, c, h, w, generator=g)) * 2.0 + 0.1
        gy = torch.randn(frames, c, h, w, generator=g)
        times = {"before": [], "now": []}
        for _ in range(reps):
            for name, fn in (("before", _stats_before), ("now", _stats_now)):
                t0 = time.perf_counter()
                fn(x, gy)
                times[name].append(time.perf_counter() - t0)
        ref = torch.var_mean(x.double(), dim=(2, 3), unbiased=False)[0]
        # Relative to what BatchNorm divides by, var + eps (eps = 1e-5): a near-constant sample
        # has a variance near 0 whose own relative error means nothing.
        err = {k: float(((f(x, gy)[1].double() - ref).abs() / (ref + 1e-5)).max())
               for k, f in (("before", _stats_before), ("now", _stats_now))}
        rows.append({"shape": (frames, c, h, w), "before_ms": 1e3 * statistics.median(times["before"]),
                     "now_ms": 1e3 * statistics.median(times["now"]), "rel_err": err})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3, help="timed steps per mode and config")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--configs", default="paper,quick")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--duration", type=float, default=12.0, help="episode length [s]")
    ap.add_argument("--latency-ticks", type=int, default=20)
    ap.add_argument("--device", default="cpu", help="training device: cpu, cuda or auto")
    ap.add_argument("--threads", type=int, default=None, help="training threads (all cores)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    ap.add_argument("--bn-frames", type=int, default=300, help="distinct frames in the BatchNorm rows")
    ap.add_argument("--bn-only", action="store_true", help="only the BatchNorm statistics table")
    args = ap.parse_args()
    if args.bn_only:
        print_batchnorm(bench_batchnorm_stats(args.bn_frames, 20))
        return
    device = resolve_device(args.device)
    threads = args.threads or available_cores()
    p0 = cpu_pressure()
    t0 = time.perf_counter()
    episodes = make_episodes(args.episodes, args.duration)
    print(f"synthetic episodes: {args.episodes} x {args.duration:.0f} s at 320x240 / 400x300 / "
          f"44.1 kHz, built in {time.perf_counter() - t0:.1f} s")
    configs = {"paper": make_train_config("mulsa", "vat"),
               "quick": make_train_config("mulsa", "vat", quick=True)}
    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    train_rows, lat_rows = [], []
    for name in names:
        torch.set_num_threads(threads)
        train_rows.append(bench_training(name, configs[name], episodes, args.steps,
                                         args.batch_size, device))
    for name in names:
        lat_rows.append(bench_latency(name, configs[name], episodes, args.latency_ticks))
    print(f"\nCPU pressure from other processes (PSI some avg60): {p0} before, "
          f"{cpu_pressure()} after")
    print(f"\nTraining, MulSA V+A+T, batch {args.batch_size}, device {device}, "
          f"{threads} threads, median of {args.steps} interleaved steps")
    print(f"{'config':<7} {'params':>10} {'mode':<13} {'frames/batch':>12} {'step s':>8} "
          f"{'samples/s':>10} {'speed-up':>9}")
    for r in train_rows:
        for kind in ("naive", "shared"):
            k = r[kind]
            sp = f"{r['speedup']:.2f}x" if kind == "shared" else ""
            label = "per-window" if kind == "naive" else "frame-shared"
            print(f"{r['config']:<7} {r['params']:>10,} {label:<13} {k['frames_encoded']:>12.0f} "
                  f"{k['step_s']:>8.3f} {k['samples_per_s']:>10.2f} {sp:>9}")
    for r in train_rows:
        print(f"{r['config']}: loader cache for {r['windows']} windows built in "
              f"{r['cache_build_s']:.2f} s (resize, tactile difference, resample, log-mel)")
    print("\nInference, one observation per 10 Hz tick, 1 thread, median latency")
    print(f"{'config':<7} {'no cache ms':>12} {'embedding cache ms':>19} {'speed-up':>9}")
    for r in lat_rows:
        print(f"{r['config']:<7} {r['uncached'] * 1e3:>12.1f} {r['cached'] * 1e3:>19.1f} "
              f"{r['uncached'] / r['cached']:>8.2f}x")
    bn_rows = bench_batchnorm_stats(args.bn_frames, 20)
    print_batchnorm(bn_rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"training": train_rows, "latency": lat_rows, "batchnorm": bn_rows,
                       "device": str(device), "threads": threads}, f, indent=1)


def print_batchnorm(rows: list[dict]) -> None:
    print("\nWeighted BatchNorm statistics, 1 thread, median of 20 interleaved repetitions "
          "(mean, variance and sum(g x) per sample and channel)")
    print(f"{'activation (U, C, H, W)':<24} {'var_mean+einsum ms':>19} {'two-pass ms':>12} {'speed-up':>9} "
          f"{'err / (var + eps) before / now':>31}")
    for r in rows:
        e = r["rel_err"]
        print(f"{str(r['shape']):<24} {r['before_ms']:>19.2f} {r['now_ms']:>12.2f} "
              f"{r['before_ms'] / r['now_ms']:>8.2f}x {e['before']:>20.1e} / {e['now']:.1e}")


if __name__ == "__main__":
    main()
