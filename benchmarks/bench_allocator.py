"""glibc's malloc against the bundled tcmalloc, side by side, in the library's worker processes.

Each job runs in a fresh one-worker :func:`mulsa_drake.parallel.worker_pool`, once with
``MULSA_MALLOC=system`` and once with the bundled tcmalloc (``auto``), interleaved
``--reps`` times (the least time counts). Jobs:

* ``packing_demo``: the quick preset's packing demonstration (hard slanted, seed 3), every
  sensor recorded;
* ``pouring_demo``: its pouring demonstration (60 g, seed 3);
* ``packing_trial``: a closed-loop packing trial of the quick MulSA (V+A+T) architecture
  (random encoders, a constant "down" head: benchmarks/bench_trials.py), 12 s simulated;
* ``training``: one epoch of the quick MulSA (V+A+T) on 8 synthetic 30 s episodes at the
  quick resolutions and the recorded rates (frames 10 Hz, audio 44.1 kHz), one torch thread.

Prints wall and CPU seconds per malloc, their ratio, and whether the results (all recorded
arrays; the trial's trace; the trained weights) are bit-identical.

    .venv/bin/python benchmarks/bench_allocator.py [--jobs packing_demo training] [--reps 2]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

JOBS = ("packing_demo", "pouring_demo", "packing_trial", "training")


def _digest(arrays: dict) -> str:
    import numpy as np

    h = hashlib.sha1()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()[:12]


def _demo(task: str, condition: str):
    from mulsa_drake.data.collect import scenario_for
    from mulsa_drake.data.recorder import record_episode
    from mulsa_drake.reproduce import PRESETS, demo_scenario

    rec = record_episode(scenario_for(demo_scenario(task, None, PRESETS["quick"]), condition), seed=3)
    return _digest(rec.arrays)


def _trial():
    import json

    import torch
    from bench_trials import quick_checkpoint

    from mulsa_drake.config import Scenario
    from mulsa_drake.evaluation import _loop, plan_evaluation, run_trial

    torch.set_num_threads(1)
    sc = Scenario()
    sc.packing.time_limit, sc.packing.base = 12.0, "hard_slanted"
    sc.camera.width, sc.camera.height = 160, 120
    with tempfile.TemporaryDirectory() as tmp:
        ck = quick_checkpoint(Path(tmp) / "ck", "vat", (160, 120))
        plan = plan_evaluation(ck, sc, ["hard_slanted"], 1, Path(tmp) / "out", alignment="scripted", lean=True)
        _, trace = run_trial(_loop(plan.scenario_yaml["hard_slanted"], plan.checkpoint, plan.policy_kw, False),
                             100000)
    return hashlib.sha1(json.dumps(trace, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _training():
    from safetensors.numpy import load_file

    from mulsa_drake.learning.episode import synthetic_episode
    from mulsa_drake.learning.train import make_train_config, train
    from mulsa_drake.reproduce import PRESETS

    quick = PRESETS["quick"]
    kw = {**quick.train, "num_threads": 1, "epochs": 1, "progress": False}
    cfg = make_train_config("mulsa", "vat", quick=True, task="packing", **kw)
    eps = [synthetic_episode("packing", i, 30.0, camera_wh=cfg.window.camera_resize_wh,
                             tactile_wh=cfg.window.tactile_resize_wh, camera_hz=10.0, tactile_hz=10.0,
                             audio_rate=44100) for i in range(8)]  # the recorded rates
    with tempfile.TemporaryDirectory() as tmp:
        train(cfg, eps, Path(tmp) / "run", resume=False)
        return _digest(load_file(str(Path(tmp) / "run" / "last.safetensors")))


def _job(name: str) -> tuple[float, float, str, str | None]:
    """Runs one job in this (worker) process: wall s, CPU s, result digest, malloc loaded."""
    from mulsa_drake.parallel import loaded_allocator

    run = {"packing_demo": lambda: _demo("packing", "hard_slanted"),
           "pouring_demo": lambda: _demo("pouring", "mass_60"),
           "packing_trial": _trial, "training": _training}[name]
    t0, c0 = time.perf_counter(), time.process_time()
    digest = run()
    return time.perf_counter() - t0, time.process_time() - c0, digest, loaded_allocator()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", nargs="+", default=list(JOBS), choices=JOBS)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    from mulsa_drake.parallel import BUNDLED_ALLOCATOR, worker_pool

    if not BUNDLED_ALLOCATOR.is_file():
        sys.exit(f"no bundled tcmalloc at {BUNDLED_ALLOCATOR}: run scripts/bootstrap.sh")
    os.environ.pop("LD_PRELOAD", None)
    best: dict = {}
    digests: dict = {}
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {args.reps} interleaved reps, "
          "the least counts", flush=True)
    for _ in range(args.reps):
        for job in args.jobs:
            for malloc in ("system", "auto"):
                os.environ["MULSA_MALLOC"] = malloc
                with worker_pool(1) as pool:
                    wall, cpu, digest, loaded = pool.submit(_job, job).result()
                assert (loaded is None) == (malloc == "system"), (malloc, loaded)
                w, c = best.get((job, malloc), (float("inf"), float("inf")))
                best[(job, malloc)] = (min(w, wall), min(c, cpu))
                digests.setdefault(job, set()).add(digest)
    print("| job | system malloc wall / CPU s | tcmalloc wall / CPU s | tcmalloc / system (CPU) | bit-identical |")
    print("| --- | --- | --- | --- | --- |")
    for job in args.jobs:
        (ws, cs), (wt, ct) = best[(job, "system")], best[(job, "auto")]
        print(f"| {job} | {ws:.1f} / {cs:.1f} | {wt:.1f} / {ct:.1f} | {ct / cs:.2f} | "
              f"{'yes' if len(digests[job]) == 1 else 'NO: ' + ', '.join(sorted(digests[job]))} |")


if __name__ == "__main__":
    main()
