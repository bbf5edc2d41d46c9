"""Dense-packing station benchmark: real-time factors and the expert's success rate.

    .venv/bin/python benchmarks/bench_packing.py [--seeds 25] [--bases ...]

Prints two tables. Real-time factor = simulated seconds per wall-clock second of
one expert episode (same base and seed for every row, measured side by side in
this run, one process, one core): physics + control only, then with the RGB
camera at 10 Hz and at 60 Hz, then with every sensor. Then the expert's success
rate over N seeds per base (physics only: the expert does not use the sensors).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from mulsa_drake import geometry as g  # noqa: E402
from mulsa_drake.config import Scenario  # noqa: E402
from mulsa_drake.episodes import expert_for, task_for  # noqa: E402
from mulsa_drake.station import build_station  # noqa: E402
from mulsa_drake.tasks.common import EpisodeLoop  # noqa: E402


def _scenario(base: str, camera_fps: float | None, touch_and_sound: bool = False) -> Scenario:
    sc = Scenario()
    sc.packing.base = base
    sc.camera.enabled = camera_fps is not None
    if camera_fps is not None:
        sc.camera.fps = camera_fps
    sc.gelsight.enabled = sc.microphone.enabled = touch_and_sound
    return sc.validate()


def _loop(sc: Scenario) -> EpisodeLoop:
    st = build_station(sc)
    return EpisodeLoop(st, expert_for(st), task_for(sc))


def realtime_table(base: str, seed: int) -> list[tuple[str, float, float, float]]:
    rows = []
    for label, fps, sensors in (("physics + control only", None, False), ("camera 10 Hz", 10.0, False),
                                ("camera 60 Hz", 60.0, False),
                                ("all sensors (camera 10 Hz, 2 GelSight 30 Hz, microphone)", 10.0, True)):
        loop = _loop(_scenario(base, fps, sensors))
        t0 = time.perf_counter()
        out = loop.run(seed)
        wall = time.perf_counter() - t0
        rows.append((label, out.sim_time, wall, out.sim_time / wall))
    return rows


def success_table(bases, seeds: int) -> list[tuple[str, int, int, str]]:
    rows = []
    for base in bases:
        loop = _loop(_scenario(base, None))
        ok, reasons = 0, {}
        for seed in range(1000, 1000 + seeds):
            out = loop.run(seed)
            ok += out.success
            if not out.success:
                reasons[out.reason] = reasons.get(out.reason, 0) + 1
        rows.append((base, ok, seeds, ", ".join(f"{k} x{v}" for k, v in reasons.items()) or "-"))
        print(f"  {base}: {ok}/{seeds}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=25)
    ap.add_argument("--bases", nargs="+", default=list(g.PACKING_BASES))
    ap.add_argument("--rtf-base", default="hard_slanted")
    args = ap.parse_args()

    print(f"\nReal-time factor, one expert episode ({args.rtf_base}, seed 0, one core)")
    print("| configuration | sim s | wall s | real-time factor |")
    print("| --- | --- | --- | --- |")
    for label, sim, wall, rtf in realtime_table(args.rtf_base, 0):
        print(f"| {label} | {sim:.1f} | {wall:.1f} | {rtf:.2f} |")

    print(f"\nExpert success over {args.seeds} seeds per base")
    rows = success_table(args.bases, args.seeds)
    print("| base | successes | rate | failures |")
    print("| --- | --- | --- | --- |")
    for base, ok, n, why in rows:
        print(f"| {base} | {ok}/{n} | {ok / n:.2f} | {why} |")


if __name__ == "__main__":
    main()
