"""Contact microphone cost: synthesis speed and the simulation's real-time-factor loss.

Run: ``.venv/bin/python benchmarks/bench_microphone.py [--quick] [--no-station]``

Table 1, synthesis (single core, CPU time of the calling thread, so other load on the machine
does not count): the microphone's periodic update for one 10 ms block of 441 samples
(contact reading + synthesis), called repeatedly on a fixed context with 0, 1 and 4 active
sliding contacts, and the modal bank step alone; "x RT" = samples synthesised per second of
CPU / sample rate. "in sim" is the extra CPU per block when the same scene is simulated with
the microphone on (cold caches, both update events, the plant's output ports).
Table 2, real-time factor with the microphone off and on, side by side (alternating runs,
median): the small test scene (pegs striking and sliding on the base; hydroelastic, SAP) and,
when ``mulsa_drake.station`` builds, the packing station running the scripted expert through
its first contact with the hard slanted bump (camera and GelSight off).

The small scenes are those of ``tests/test_microphone.py``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_microphone import HARD_X, SPONGE_X, build_scene, slide, strike  # noqa: E402

from mulsa_drake.sensors.microphone import AddContactMicrophone, ContactMicrophoneConfig  # noqa: E402,E501

FS = 44100
BLOCK = 0.01


def scene_commands(n: int):
    if n == 0:
        return [dict(x0=0.0, z0=0.2, x_ctrl=(0.0, 50.0, 0.0, 0.05),
                     z_ctrl=(0.0, 50.0, 0.0, 0.0))]
    spots = [(HARD_X - 0.02, -0.015), (HARD_X - 0.02, 0.015),
             (SPONGE_X - 0.02, -0.015), (SPONGE_X - 0.02, 0.015)]
    return [slide(2.0, x0=x, y=y) for x, y in spots[:n]]


def time_update(n_contacts: int, repeats: int) -> tuple[float, int, float, float]:
    """(s per update, contacts seen, s per ModalBank.step, extra s per block in simulation)."""
    sim, plant, mic = build_scene(scene_commands(n_contacts), config=ContactMicrophoneConfig(),
                                  approximation="lagged")
    sim.AdvanceTo(0.3)
    ctx = mic.GetMyContextFromRoot(sim.get_context())
    results = plant.get_contact_results_output_port().Eval(
        plant.GetMyContextFromRoot(sim.get_context()))
    active = results.num_hydroelastic_contacts() + results.num_point_pair_contacts()
    ds = mic.AllocateDiscreteVariables()
    best = []
    for _ in range(5):
        t0 = time.thread_time()
        for _ in range(repeats):
            ds.SetFrom(ctx.get_discrete_state())
            mic._update(ctx, ds)
        best.append((time.thread_time() - t0) / repeats)
    # the modal bank alone, excited as by these contacts (one scrape noise item each, a step)
    bank = mic.modal_bank
    noise = {}
    for c in range(n_contacts):
        noise.setdefault((c % len(bank.slices), "scr"), []).append((c, 1e-5, 1e-7))
    events = {(0, "step"): [(100, 0.1)]} if n_contacts else {}
    z = np.zeros(bank.num_modes, complex) + (1e-3 if n_contacts else 0.0)
    core = []
    for _ in range(5):
        t0 = time.thread_time()
        for _ in range(repeats):
            bank.step(z, events, {}, noise)
        core.append((time.thread_time() - t0) / repeats)
    # in simulation: extra CPU per block, microphone on vs off
    extra = []
    for _ in range(3):
        cost = {}
        for on in (False, True):
            sim, _, _ = build_scene(scene_commands(n_contacts), approximation="lagged", mic=on,
                                    config=ContactMicrophoneConfig() if on else None)
            sim.Initialize()
            t0 = time.thread_time()
            sim.AdvanceTo(1.0)
            cost[on] = time.thread_time() - t0
        extra.append((cost[True] - cost[False]) / (1.0 / BLOCK))
    return min(best), active, min(core), statistics.median(extra)


def small_scene_rtf(mic_on: bool, duration: float, time_step: float) -> tuple[float, float]:
    cmds = [strike(HARD_X, 0.002, 0.0005), slide(2.0, x0=SPONGE_X - 0.02)]
    sim, _, _ = build_scene(cmds, config=ContactMicrophoneConfig() if mic_on else None,
                            mic=mic_on, time_step=time_step)
    sim.Initialize()
    w0, c0 = time.perf_counter(), time.thread_time()
    sim.AdvanceTo(duration)
    return duration / (time.perf_counter() - w0), duration / (time.thread_time() - c0)


def station_rtf(mic_on: bool, duration: float) -> tuple[float, float] | None:
    """RTF of the packing station (expert, hard slanted bump) for ``duration`` s, or None."""
    try:
        from mulsa_drake import modelgen
        from mulsa_drake.config import Scenario
        from mulsa_drake.episodes import expert_for, task_for
        from mulsa_drake.station import build_station
        from mulsa_drake.tasks import packing
        from mulsa_drake.tasks.common import EpisodeLoop, native_stdout_silenced
    except Exception:  # noqa: BLE001 - the station is another module; skip if it is missing
        return None
    scenario = Scenario()
    scenario.packing.base = "hard_slanted"
    scenario.camera.enabled = False
    scenario.gelsight.enabled = False
    original = packing.add_task_systems
    wired = hasattr(scenario, "microphone")
    if wired:
        scenario.microphone.enabled = mic_on
    elif mic_on:  # the station does not wire the microphone (yet): add it to the task systems
        def add_task_systems(builder, plant, scene_graph, scene, scn, systems):
            original(builder, plant, scene_graph, scene, scn, systems)
            systems["microphone"] = AddContactMicrophone(
                builder, plant, "packing_base", scene_graph=scene_graph,
                material_lookup=modelgen.scene_materials(scn.packing.base, "peg"))
        packing.add_task_systems = add_task_systems
    try:
        station = build_station(scenario)
    finally:
        packing.add_task_systems = original
    loop = EpisodeLoop(station, expert_for(station), task_for(scenario))
    loop.context.SetTime(0.0)
    loop.diagram.SetDefaultContext(loop.context)
    loop.task.reset(station, loop.context, 0)
    if hasattr(loop.policy, "reset"):
        loop.policy.reset(loop.policy.GetMyMutableContextFromRoot(loop.context), 0)
    loop.simulator.Initialize()
    w0, c0 = time.perf_counter(), time.thread_time()
    with native_stdout_silenced():  # the diff-IK solver prints to stdout
        loop.simulator.AdvanceTo(duration)
    return duration / (time.perf_counter() - w0), duration / (time.thread_time() - c0)


def rtf_rows(fn, reps: int):
    off, on = [], []
    for _ in range(reps):
        a, b = fn(False), fn(True)
        if a is None or b is None:
            return None
        off.append(a)
        on.append(b)
    med = [statistics.median(x[i] for x in runs) for runs in (off, on) for i in (0, 1)]
    return med  # wall off, cpu off, wall on, cpu on


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs")
    ap.add_argument("--no-station", action="store_true", help="skip the packing station")
    args = ap.parse_args()
    repeats = 100 if args.quick else 400
    print("Synthesis cost per 10 ms block (441 samples at 44.1 kHz), one core, thread CPU time")
    print(f"{'contacts':>8} {'seen':>5} {'update us':>10} {'x RT':>7} {'bank us':>8} "
          f"{'x RT':>7} {'in sim us':>10} {'x RT':>7}")
    for n in (0, 1, 4):
        per, active, core, extra = time_update(n, repeats)
        print(f"{n:>8} {active:>5} {per * 1e6:>10.1f} {BLOCK / per:>7.0f} {core * 1e6:>8.1f} "
              f"{BLOCK / core:>7.0f} {extra * 1e6:>10.1f} {BLOCK / extra:>7.0f}")

    reps = 2 if args.quick else 3
    duration = 1.0 if args.quick else 3.0
    print(f"\nReal-time factor, microphone off vs on (median of {reps} alternating runs; "
          "wall clock and thread CPU)")
    print(f"{'scene':>34} {'wall off':>9} {'wall on':>8} {'loss %':>7} {'cpu off':>8} "
          f"{'cpu on':>7} {'loss %':>7}")
    rows = [(f"small scene, {h * 1e3:.0f} ms step, {duration:.0f} s",
             lambda on, h=h: small_scene_rtf(on, duration, h)) for h in (0.001, 0.002)]
    if not args.no_station:
        st = 4.0 if args.quick else 12.0
        rows.append((f"packing station (expert), 0-{st:.0f} s",
                     lambda on, st=st: station_rtf(on, st)))
    for label, fn in rows:
        med = rtf_rows(fn, 1 if "station" in label and args.quick else reps)
        if med is None:
            print(f"{label:>34}   (station not available)")
            continue
        wo, co, wn, cn = med
        print(f"{label:>34} {wo:>9.2f} {wn:>8.2f} {100 * (1 - wn / wo):>7.1f} {co:>8.2f} "
              f"{cn:>7.2f} {100 * (1 - cn / co):>7.1f}")


if __name__ == "__main__":
    main()
