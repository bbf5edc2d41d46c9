"""Benchmark of the GelSight sensor: ms per frame per pad, split into stages, and the
real-time factor of a small scene with the sensor off vs on (30 Hz), measured side by side.

Usage: .venv/bin/python benchmarks/bench_gelsight.py [--quick]

Single-threaded OpenCV (cv2.setNumThreads(1)) so the numbers are per core.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
from pydrake.systems.analysis import Simulator

from mulsa_drake.sensors.gelsight import GelSightConfig
from mulsa_drake.sensors.gelsight_scenes import build_press_scene

STAGES = ("extract", "rasterise", "shading")


def _settled(scene, force_n, t=0.3):
    ctx = scene.make_context(force_n, q0=0.0)
    Simulator(scene.diagram, ctx).AdvanceTo(t)
    return ctx


def frame_timing(indenter, cfg, reps):
    scene = build_press_scene(indenter, angle_deg=30.0, config=cfg)
    ctx = _settled(scene, 5.0)
    sensor = scene.sensor
    sctx = sensor.GetMyContextFromRoot(ctx)
    contacts = sensor.pad_contacts(sctx)
    nverts = sum(len(c.vertices_S) for c in contacts if not c.is_point)
    for _ in range(20):  # warm-up
        sensor.render_timed(sctx, {})
    per = {k: [] for k in (*STAGES, "total")}
    for _ in range(reps):
        tm = {}
        t0 = time.perf_counter()
        sensor.render_timed(sctx, tm)
        per["total"].append(time.perf_counter() - t0)
        for k in STAGES:
            per[k].append(tm.get(k, 0.0))
    med = {k: statistics.median(v) * 1e3 for k, v in per.items()}
    best = min(per["total"]) * 1e3
    # No-contact frame (indenter lifted).
    ctx0 = scene.make_context(-1.0, q0=0.005)
    Simulator(scene.diagram, ctx0).AdvanceTo(0.05)
    s0 = sensor.GetMyContextFromRoot(ctx0)
    t0 = time.perf_counter()
    for _ in range(reps):
        sensor.render_timed(s0, {})
    idle = (time.perf_counter() - t0) / reps * 1e3
    return nverts, med, best, idle


def rtf(with_sensor, sim_s, cfg):
    """Real-time factor, wall seconds, and the sensor's own time per frame inside the loop
    (contact extraction + rendering, timed by wrapping the two calls of its update)."""
    scene = build_press_scene("cylinder", angle_deg=30.0, config=cfg, with_sensor=with_sensor)
    acc = [0.0, 0]
    if with_sensor:
        sensor, renderer = scene.sensor, scene.sensor.renderer
        extract, render = sensor.pad_contacts, renderer.render

        def timed_extract(context):
            t0 = time.perf_counter()
            out = extract(context)
            acc[0] += time.perf_counter() - t0
            return out

        def timed_render(*args, **kwargs):
            t0 = time.perf_counter()
            out = render(*args, **kwargs)
            acc[0] += time.perf_counter() - t0
            acc[1] += 1
            return out

        sensor.pad_contacts, renderer.render = timed_extract, timed_render
    ctx = scene.make_context(5.0, q0=0.0)
    sim = Simulator(scene.diagram, ctx)
    sim.Initialize()
    t0 = time.perf_counter()
    sim.AdvanceTo(sim_s)
    wall = time.perf_counter() - t0
    return sim_s / wall, wall, (acc[0] / acc[1] * 1e3 if acc[1] else float("nan")), acc[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    reps = 50 if args.quick else 300
    base = dict(gel_modulus_pa=6e5)  # matches the 3 mm, 3e5 Pa Drake pad of the scenes
    sizes = [
        ("400x300", GelSightConfig(**base)),
        ("640x480", GelSightConfig(image_width=640, image_height=480, pixel_size_mm=0.0375,
                                   **base)),
        ("400x300 s=1", GelSightConfig(internal_scale=1, **base)),
    ]
    print("GelSight frame cost (ms per frame per pad, median of %d; one core)" % reps)
    print(f"{'image':12s} {'contact':9s} {'verts':>5s} {'extract':>8s} {'raster':>8s} "
          f"{'shading':>8s} {'total':>8s} {'best':>7s} {'no-contact':>10s}")
    for label, cfg in sizes:
        for ind in ("cylinder", "sphere", "plate"):
            nv, med, best, idle = frame_timing(ind, cfg, reps)
            print(f"{label:12s} {ind:9s} {nv:5d} {med['extract']:8.3f} {med['rasterise']:8.3f} "
                  f"{med['shading']:8.3f} {med['total']:8.3f} {best:7.3f} {idle:10.3f}")
    sim_s = 1.0 if args.quick else 3.0
    print(f"\nReal-time factor, pad + cylinder pressed by 5 N, SAP 2 ms, {sim_s:g} s simulated")
    print(f"{'run':5s} {'sensor':8s} {'RTF':>7s} {'wall s':>8s} {'frames':>6s} "
          f"{'sensor ms/frame in loop':>24s}")
    results = {False: [], True: []}
    for rep in range(3):
        for on in (False, True):  # side by side, alternating
            r, wall, ms, n = rtf(on, sim_s, GelSightConfig(**base))
            results[on].append(r)
            print(f"{rep:5d} {'on 30Hz' if on else 'off':8s} {r:7.2f} {wall:8.3f} {n:6d} "
                  f"{ms:24.3f}")
    off, on = max(results[False]), max(results[True])
    added_ms = (1.0 / on - 1.0 / off) * 1e3
    print(f"best: off {off:.2f}, on {on:.2f} (x{on / off:.2f}); sensor adds "
          f"{added_ms:.1f} ms wall per simulated second = {added_ms / 30:.2f} ms per frame")
    print(f"numpy {np.__version__}, opencv {cv2.__version__}")


if __name__ == "__main__":
    main()
