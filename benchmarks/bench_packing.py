"""Dense-packing station benchmark: camera cost, real-time factors and the expert's success rate.

    .venv/bin/python benchmarks/bench_packing.py [--seeds 25] [--bases ...] [--rtf-only] [--reps 1]

Prints three tables. First the camera's cost per frame: CPU time of one colour render
(320 x 240 by default, the Panda over the pocket at the episode start), also at 80 x 60
to split the per-frame fixed cost from the per-pixel cost. Then the real-time factor of
one expert episode (same base and seed for every row, measured side by side in this run,
one process): physics + control only, with the RGB camera at 10 Hz and at 60 Hz, and
with every sensor; RTF = simulated s per wall s, and RTF (CPU) = simulated s per CPU s
of this process (all its threads, the renderer's included: what one core gives, and not
inflated when other jobs share the machine). The camera's cost per frame in the episode
is the CPU time the camera row adds over the physics row, per frame. Then the expert's
success rate over N seeds per base (physics only: the expert does not use the sensors).
"""

from __future__ import annotations

import argparse
import os
import statistics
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


RTF_ROWS = (("physics + control only", None, False), ("camera 10 Hz", 10.0, False),
            ("camera 60 Hz", 60.0, False),
            ("all sensors (camera 10 Hz, 2 GelSight 30 Hz, microphone)", 10.0, True))


def camera_frame_ms(base: str, width: int, height: int, frames: int = 60, blocks: int = 5) -> float:
    """CPU ms of one colour render (median of `blocks` blocks of `frames` renders), with
    the scene at the episode start of seed 0 and the arm nudged between renders so that
    every evaluation renders anew."""
    from mulsa_drake.tasks.packing import PackingTask

    sc = _scenario(base, 10.0)
    sc.camera.width, sc.camera.height = width, height
    st = build_station(sc)
    ctx = st.diagram.CreateDefaultContext()
    PackingTask(sc).reset(st, ctx, 0)
    camera = st.systems["camera"].sensor
    cctx = camera.GetMyContextFromRoot(ctx)
    pctx = st.plant.GetMyMutableContextFromRoot(ctx)
    port = camera.color_image_output_port()
    port.Eval(cctx)  # first render builds the renderer's pipeline
    q = st.plant.GetPositions(pctx, st.arm)
    per = []
    for b in range(blocks):
        c0 = time.process_time()
        for i in range(frames):
            q[0] += 1e-5 if (b + i) % 2 else -1e-5
            st.plant.SetPositions(pctx, st.arm, q)
            port.Eval(cctx)
        per.append((time.process_time() - c0) / frames * 1e3)
    return statistics.median(per)


def realtime_table(base: str, seed: int, reps: int = 1) -> list[tuple]:
    """Per row: label, sim s, wall s, CPU s, camera frames (the best of `reps` runs, rows
    alternating, by CPU time)."""
    best: dict[str, tuple] = {}
    for _ in range(reps):
        for label, fps, sensors in RTF_ROWS:
            loop = _loop(_scenario(base, fps, sensors))
            t0, c0 = time.perf_counter(), time.process_time()
            out = loop.run(seed)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            frames = 0 if fps is None else int(out.sim_time * fps) + 1
            if label not in best or cpu < best[label][3]:
                best[label] = (label, out.sim_time, wall, cpu, frames)
    return [best[label] for label, _, _ in RTF_ROWS]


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
    ap.add_argument("--reps", type=int, default=1, help="runs per real-time-factor row (best kept)")
    ap.add_argument("--rtf-only", action="store_true", help="skip the success-rate table")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    print(f"\nCamera cost per frame ({args.rtf_base}, episode start of seed 0; CPU ms of this process)")
    print("| resolution | ms per frame |")
    print("| --- | --- |")
    sc = Scenario()
    for w, h in ((sc.camera.width, sc.camera.height), (80, 60)):
        print(f"| {w} x {h} | {camera_frame_ms(args.rtf_base, w, h):.2f} |", flush=True)

    print(f"\nReal-time factor, one expert episode ({args.rtf_base}, seed 0, one process)")
    print("| configuration | sim s | wall s | RTF | CPU s | RTF (CPU) | camera ms per frame in the episode |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    rows = realtime_table(args.rtf_base, 0, args.reps)
    cpu_physics = rows[0][3]
    for label, sim, wall, cpu, frames in rows:
        extra = "-"
        if frames and label.startswith("camera"):
            extra = f"{(cpu - cpu_physics) / frames * 1e3:.1f}"
        print(f"| {label} | {sim:.1f} | {wall:.1f} | {sim / wall:.2f} | {cpu:.1f} | {sim / cpu:.2f} | {extra} |",
              flush=True)
    if args.rtf_only:
        return

    print(f"\nExpert success over {args.seeds} seeds per base")
    rows = success_table(args.bases, args.seeds)
    print("| base | successes | rate | failures |")
    print("| --- | --- | --- | --- |")
    for base, ok, n, why in rows:
        print(f"| {base} | {ok}/{n} | {ok / n:.2f} | {why} |")


if __name__ == "__main__":
    main()
