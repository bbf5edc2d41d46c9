"""Pouring benchmark: real-time factor of one episode, and the expert's error over seeds.

    .venv/bin/python benchmarks/bench_pouring.py [--seeds 20] [--workers 1] [--rtf-only | --error-only]

Prints two tables. (1) Real-time factor (simulated s per wall-clock s, and per CPU s of
this process, since the machine may be shared) of one scripted-expert episode (100 g,
seed 0): physics + control only, then with all sensors (camera 320x240 at 10 Hz, both
GelSight pads at 30 Hz, the microphone at 44.1 kHz with the bead sound). Target >= 2.
Unless --no-before, the same two rows first as before the diff-IK velocity hold (the QP
re-solved at every plant step; station.build_station(hold_ik_velocity=False)), side by
side in the same run. The current station's two rows run twice: with the native thread pools
as they load (OpenBLAS and OpenMP, one thread per core) and limited to one thread each (what
the library's worker processes use, mulsa_drake.parallel), side by side.
(2) The expert's |poured - 40 g| over N test trials (fixed cup shifted) per initial mass:
mean +- std, max, spill, success rate. Target mean <= 1.5 g (the paper's MulSA: 1.41 g).
The expert does not use the camera, so (2) runs without it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

import numpy as np
from threadpoolctl import threadpool_limits

from mulsa_drake.config import Scenario
from mulsa_drake.episodes import expert_for, task_for
from mulsa_drake.station import build_station
from mulsa_drake.tasks.common import EpisodeLoop


def _scenario(m0: float, *, sensors: bool, camera: bool, test_trial: bool = True,
              time_step: float | None = None) -> Scenario:
    sc = Scenario()
    sc.task = "pouring"
    sc.pouring.initial_mass_g = m0
    sc.pouring.test_trial = test_trial
    sc.camera.enabled = camera
    sc.camera.fps = 10.0
    sc.gelsight.enabled = sensors
    sc.microphone.enabled = sensors
    if time_step is not None:
        sc.plant.time_step = time_step
    return sc.validate()


def _loop(sc: Scenario, hold_ik_velocity: bool = True) -> EpisodeLoop:
    st = build_station(sc, hold_ik_velocity=hold_ik_velocity)
    return EpisodeLoop(st, expert_for(st), task_for(sc))


SENSORS = "all sensors (camera 10 Hz, tactile 30 Hz, audio 44.1 kHz)"


def realtime_table(seed: int, time_steps, before: bool = True) -> list[tuple]:
    """Rows (label, sim s, wall s, RTF wall, RTF CPU, error g). ``before``: first the station
    as it was before the diff-IK velocity hold (the QP re-solved at every plant step), side
    by side with the current one in this run."""
    configs = []
    if before:
        configs += [("before: physics + control only (diff-IK QP at every plant step)", False, None, False, False),
                    (f"before: {SENSORS}", True, None, False, False)]
    configs += [("physics + control only", False, None, True, False), (SENSORS, True, None, True, False),
                ("physics + control only, one native thread", False, None, True, True),
                (f"{SENSORS}, one native thread", True, None, True, True)]
    configs += [(f"all sensors, plant time_step {dt * 1e3:g} ms", True, dt, True, False) for dt in time_steps]
    rows = []
    for label, sensors, dt, hold, one_thread in configs:
        sc = _scenario(100.0, sensors=sensors, camera=sensors, test_trial=False, time_step=dt)
        loop = _loop(sc, hold)
        limits = threadpool_limits(limits=1) if one_thread else contextlib.nullcontext()
        with limits:
            c0, t0 = time.process_time(), time.perf_counter()
            out = loop.run(seed)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append((label, out.sim_time, wall, out.sim_time / wall, out.sim_time / cpu, out.info["error_g"]))
        print(f"  {label}: {out.sim_time:.1f} s in {wall:.1f} s ({cpu:.1f} s CPU)", flush=True)
    return rows


def _episodes(args):
    m0, seeds = args
    loop = _loop(_scenario(m0, sensors=True, camera=False))
    out = []
    for s in seeds:
        o = loop.run(s)
        out.append((m0, s, o.reason, float(o.info["poured_g"]), float(o.info["error_g"]),
                    float(o.info["spilled_g"]), o.success, o.sim_time))
    return out


def error_table(seeds: int, workers: int) -> list[tuple]:
    jobs = []
    for m0 in (60.0, 100.0):
        chunks = np.array_split(np.arange(2000, 2000 + seeds), max(1, workers))
        jobs += [(m0, [int(s) for s in c]) for c in chunks if len(c)]
    if workers > 1:
        import multiprocessing as mp

        from mulsa_drake.parallel import init_worker

        with mp.get_context("spawn").Pool(workers, initializer=init_worker) as pool:
            results = [r for chunk in pool.map(_episodes, jobs) for r in chunk]
    else:
        results = [r for job in jobs for r in _episodes(job)]
    rows = []
    for m0 in (60.0, 100.0):
        rs = [r for r in results if r[0] == m0]
        err = np.array([r[4] for r in rs])
        rows.append((m0, len(rs), err.mean(), err.std(), err.max(), sum(r[5] for r in rs), sum(r[6] for r in rs),
                     np.mean([r[7] for r in rs])))
        for r in rs:
            if r[2] not in ("poured",):
                print(f"  {m0:g} g seed {r[1]}: {r[2]} (poured {r[3]:.2f} g)")
    err = np.array([r[4] for r in results])
    rows.append(("both", len(results), err.mean(), err.std(), err.max(), sum(r[5] for r in results),
                 sum(r[6] for r in results), np.mean([r[7] for r in results])))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="test trials per initial mass (default 20)")
    ap.add_argument("--workers", type=int, default=1, help="processes for the error table (default 1)")
    ap.add_argument("--time-steps", type=float, nargs="*", default=[],
                    help="extra plant time steps (s) for the all-sensor row of the real-time table")
    ap.add_argument("--no-before", action="store_true",
                    help="leave out the 'before' rows (diff-IK QP at every plant step)")
    ap.add_argument("--rtf-only", action="store_true")
    ap.add_argument("--error-only", action="store_true")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    if not args.error_only:
        print(f"\nReal-time factor, one expert episode (100 g, seed 0, one core; load average {load:.1f})")
        rows = realtime_table(0, args.time_steps, before=not args.no_before)
        print("| configuration | sim s | wall s | real-time factor (wall) | real-time factor (CPU) | error g |")
        print("| --- | --- | --- | --- | --- | --- |")
        for label, sim, wall, rtf, rtf_cpu, err in rows:
            print(f"| {label} | {sim:.1f} | {wall:.1f} | {rtf:.2f} | {rtf_cpu:.2f} | {err:.2f} |")
    if not args.rtf_only:
        print(f"\nExpert |poured - 40 g| over {args.seeds} test trials per initial mass (fixed cup shifted)")
        rows = error_table(args.seeds, args.workers)
        print("| initial mass | trials | mean error g | std g | max g | spilled g | success (<= 2 g) | sim s |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for m0, n, mean, std, mx, spill, ok, sim in rows:
            name = f"{m0:g} g" if isinstance(m0, float) else m0
            print(f"| {name} | {n} | {mean:.2f} | {std:.2f} | {mx:.2f} | {spill:.2f} | {ok}/{n} | {sim:.1f} |")


if __name__ == "__main__":
    main()
