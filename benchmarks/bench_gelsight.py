"""Benchmark of the GelSight sensor: ms per frame per pad, split into stages (small pad scenes
and the packing station's own grasp), the real-time factor of a small scene with the sensor off
vs on (30 Hz), and the packing station's real-time factor over one scripted-expert episode with
both GelSight sensors at 30 Hz vs disabled (same base and seed, camera and microphone off in
both, runs alternating in one process).

Usage: .venv/bin/python benchmarks/bench_gelsight.py [--quick] [--skip-small] [--base B]

Single-threaded OpenCV (cv2.setNumThreads(1)) so the numbers are per core. The load average
is printed: on a shared machine, compare only numbers from the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from mulsa_drake.sensors.gelsight import GelSightConfig  # noqa: E402
from mulsa_drake.sensors.gelsight_scenes import build_press_scene  # noqa: E402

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
    med, best = _stage_stats(sensor, sctx, reps)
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


def _stage_stats(sensor, sctx, reps):
    """Median stage times and total (ms, wall clock), the median CPU time of this thread
    ('cpu', ms: not inflated when other jobs preempt the process) and the best total (ms) of
    `reps` full frames (image and pressure map included) from the current inputs."""
    for _ in range(20):  # warm-up
        sensor.render_timed(sctx, {})
    per = {k: [] for k in (*STAGES, "total", "cpu")}
    for _ in range(reps):
        tm = {}
        t0, c0 = time.perf_counter(), time.thread_time()
        sensor.render_timed(sctx, tm)
        per["cpu"].append(time.thread_time() - c0)
        per["total"].append(time.perf_counter() - t0)
        for k in STAGES:
            per[k].append(tm.get(k, 0.0))
    return {k: statistics.median(v) * 1e3 for k, v in per.items()}, min(per["total"]) * 1e3


def _station_scenario(base: str, gelsight: bool, gel_shear: bool = False):
    from mulsa_drake.config import Scenario

    sc = Scenario()
    sc.packing.base = base
    sc.camera.enabled = False
    sc.microphone.enabled = False
    sc.gelsight.enabled = gelsight
    sc.robot.gel_shear.enabled = gel_shear
    return sc.validate()


def station_frame_timing(base, reps):
    """Stage costs of one pad in the packing station: the peg held in the grasp (0.5 s after
    the episode start), i.e. the contact the pads render for most of every episode."""
    from mulsa_drake.station import build_station
    from mulsa_drake.tasks.packing import PackingTask

    st = build_station(_station_scenario(base, True))
    ctx = st.diagram.CreateDefaultContext()
    PackingTask(st.scenario).reset(st, ctx, 0)
    Simulator(st.diagram, ctx).AdvanceTo(0.5)
    sensor = st.systems["gelsight_left"]
    sctx = sensor.GetMyContextFromRoot(ctx)
    nverts = sum(len(c.vertices_S) for c in sensor.pad_contacts(sctx) if not c.is_point)
    med, best = _stage_stats(sensor, sctx, reps)
    return nverts, med, best


def _timed_sensors(station):
    """Wraps each GelSight sensor's contact extraction and rendering to accumulate their CPU
    time (this thread's, so time-slicing by other jobs is not counted); returns the
    accumulator [seconds, frames]."""
    acc = [0.0, 0]
    for side in ("left", "right"):
        sensor = station.systems.get(f"gelsight_{side}")
        if sensor is None:
            continue
        extract, render = sensor.pad_contacts, sensor.renderer.render

        def timed_extract(context, _f=extract):
            t0 = time.thread_time()
            out = _f(context)
            acc[0] += time.thread_time() - t0
            return out

        def timed_render(*a, _f=render, **kw):
            t0 = time.thread_time()
            out = _f(*a, **kw)
            acc[0] += time.thread_time() - t0
            acc[1] += 1
            return out

        sensor.pad_contacts, sensor.renderer.render = timed_extract, timed_render
    return acc


def _read_every_sample(loop, station, acc):
    """Simulator monitor that reads each new sample of both pads (image, pressure map,
    markers, as a 30 Hz recorder would); the reading time is added to the sensor time."""
    from pydrake.systems.framework import EventStatus

    sensors = [station.systems[f"gelsight_{s}"] for s in ("left", "right")]
    last = {}

    def monitor(root_context):
        for sensor in sensors:
            frame = sensor.get_frame(sensor.GetMyContextFromRoot(root_context))
            if last.get(id(sensor)) != frame.sample_index:
                last[id(sensor)] = frame.sample_index
                t0 = time.thread_time()
                _ = frame.image, frame.pressure, frame.markers
                acc[0] += time.thread_time() - t0
        return EventStatus.Succeeded()

    loop.simulator.set_monitor(monitor)


def station_episode(base, seed, gelsight, read=False, gel_shear=False):
    """One scripted-expert episode: (outcome, wall s, CPU s, sensor CPU s, pad-frames).
    `read`: every sample's image, pressure map and markers are read (see _read_every_sample);
    otherwise nothing reads the tactile outputs (the expert does not). `gel_shear`: the gels'
    shear compliance on (robot.gel_shear)."""
    from mulsa_drake.episodes import expert_for, task_for
    from mulsa_drake.station import build_station
    from mulsa_drake.tasks.common import EpisodeLoop

    sc = _station_scenario(base, gelsight, gel_shear)
    st = build_station(sc)
    acc = _timed_sensors(st)
    loop = EpisodeLoop(st, expert_for(st), task_for(sc))
    if gelsight and read:
        _read_every_sample(loop, st, acc)
    t0, c0 = time.perf_counter(), time.process_time()
    out = loop.run(seed)
    return out, time.perf_counter() - t0, time.process_time() - c0, acc[0], acc[1]


def station_rtf_table(base, seed, reps):
    print(f"\nPacking station, one scripted-expert episode ({base}, seed {seed}), camera and "
          "microphone off; GelSight off / both pads at 30 Hz, alternating. RTF = simulated s "
          "per wall s; RTF(CPU) = simulated s per CPU s of this process (not inflated when "
          "other jobs share the cores)")
    print("| run | GelSight | outcome | sim s | wall s | RTF | CPU s | RTF (CPU) | pad-frames "
          "| sensor CPU s | sensor ms per pad-frame |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    modes = {"off": (False, False, False), "30 Hz, not read": (True, False, False),
             "30 Hz, every sample read": (True, True, False),
             "30 Hz, not read, gel shear on": (True, False, True)}
    best = {(m, k): 0.0 for m in modes for k in ("wall", "cpu")}
    for rep in range(reps):
        for mode, (on, read, shear) in modes.items():
            out, wall, cpu, sens, n = station_episode(base, seed, on, read, shear)
            rtf, rtf_cpu = out.sim_time / wall, out.sim_time / cpu
            best[(mode, "wall")] = max(best[(mode, "wall")], rtf)
            best[(mode, "cpu")] = max(best[(mode, "cpu")], rtf_cpu)
            per = f"{sens / n * 1e3:.2f}" if n else "-"
            print(f"| {rep} | {mode} | {out.reason} | {out.sim_time:.1f} | "
                  f"{wall:.1f} | {rtf:.2f} | {cpu:.1f} | {rtf_cpu:.2f} | {n} | {sens:.2f} | "
                  f"{per} |", flush=True)
    for k in ("wall", "cpu"):
        off = best[("off", k)]
        losses = ", ".join(f"{m} {best[(m, k)]:.2f} (loss {100 * (1 - best[(m, k)] / off):.1f} %)"
                           for m in modes if m != "off")
        print(f"best RTF ({k}): off {off:.2f}; {losses}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--skip-small", action="store_true",
                    help="only the packing-station rows and the station real-time factor")
    ap.add_argument("--base", default="hard_slanted", help="packing base of the station runs")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    reps = 50 if args.quick else 300
    if args.skip_small:
        _header(reps)
        _station_rows(args.base, reps)
        station_rtf_table(args.base, 0, 1 if args.quick else 2)
        print(f"numpy {np.__version__}, opencv {cv2.__version__}")
        return
    base = dict(gel_modulus_pa=6e5)  # matches the 3 mm, 3e5 Pa Drake pad of the scenes
    sizes = [
        ("400x300", GelSightConfig(**base)),
        ("640x480", GelSightConfig(image_width=640, image_height=480, pixel_size_mm=0.0375,
                                   **base)),
        ("400x300 s=1", GelSightConfig(internal_scale=1, **base)),
    ]
    _header(reps)
    for label, cfg in sizes:
        for ind in ("cylinder", "sphere", "plate"):
            nv, med, best, idle = frame_timing(ind, cfg, reps)
            print(f"{label:12s} {ind:9s} {nv:5d} {med['extract']:8.3f} {med['rasterise']:8.3f} "
                  f"{med['shading']:8.3f} {med['total']:8.3f} {med['cpu']:8.3f} {best:7.3f} "
                  f"{idle:10.3f}")
    _station_rows(args.base, reps)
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
    station_rtf_table(args.base, 0, 1 if args.quick else 2)
    print(f"numpy {np.__version__}, opencv {cv2.__version__}")


def _header(reps):
    print("GelSight frame cost (ms per full frame per pad, median of %d; one core; shading "
          "includes the image and the full-resolution pressure map)" % reps)
    print(f"{'image':12s} {'contact':9s} {'verts':>5s} {'extract':>8s} {'raster':>8s} "
          f"{'shading':>8s} {'total':>8s} {'CPU':>8s} {'best':>7s} {'no-contact':>10s}")


def _station_rows(base, reps):
    nv, med, best = station_frame_timing(base, reps)
    print(f"{'400x300':12s} {'station':9s} {nv:5d} {med['extract']:8.3f} {med['rasterise']:8.3f} "
          f"{med['shading']:8.3f} {med['total']:8.3f} {med['cpu']:8.3f} {best:7.3f} {'-':>10s}"
          "   (peg in the Panda's grasp, 20 N)")


if __name__ == "__main__":
    main()
