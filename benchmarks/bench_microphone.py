"""Contact microphone cost: synthesis speed and the station's real-time-factor loss.

Run: ``.venv/bin/python benchmarks/bench_microphone.py [--quick] [--no-station] [--reps R]
[--microphone-module FILE]``

Table 1, one 10 ms block (441 samples at 44.1 kHz), one core: the microphone's periodic update
alone, called repeatedly on a fixed context of the small test scene (tests/test_microphone.py)
with 0, 1 and 4 active sliding contacts (4: two materials), best of 5 x R calls. "x RT" =
block duration / time per block. Columns: the whole update in wall-clock and thread-CPU time,
its contact reading (``_evaluate_contacts``: ContactResults, poses and velocities through the
Python bindings) and the synthesis proper (``ModalBank.step`` with the same excitation: modes,
events, scraping noise), and "in sim": the extra CPU per block when the scene is simulated with
the microphone on vs off (median of 3).

Table 2, real-time factor with the microphone off vs on, side by side in this process
(alternating runs, ABBA order, median): the small test scene and the packing station running
one full scripted-expert episode (hard slanted bump, seed 0, ~23 s simulated; camera and
GelSight off in both). "loss" = 1 - RTF_on / RTF_off from the medians; "paired" = the median
of the per-pair losses (pairs run back to back share the machine's load). On a shared machine
wall time fluctuates by several %, so thread CPU time is also given, and the microphone's own
events are timed inside one extra "on" episode ("attributed": their CPU per 10 ms block and as
a fraction of the episode's CPU without them).

``--microphone-module FILE`` benchmarks another version of ``mulsa_drake/sensors/microphone.py``
(e.g. ``git show REV:mulsa_drake/sensors/microphone.py > /tmp/old_microphone.py``) in the test
scene and in the station, for before/after tables.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_microphone  # noqa: E402
from test_microphone import HARD_X, SPONGE_X, build_scene, slide, strike  # noqa: E402

from mulsa_drake.sensors import microphone as MIC  # noqa: E402

FS = 44100
BLOCK = 0.01


def use_microphone_module(path: str) -> None:
    """Swap in another implementation of the microphone module (scene builder and station)."""
    global MIC
    spec = importlib.util.spec_from_file_location("bench_microphone_impl", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    MIC = mod
    test_microphone.AddContactMicrophone = mod.AddContactMicrophone
    import mulsa_drake.station as station  # noqa: PLC0415

    station.AddContactMicrophone = mod.AddContactMicrophone


def scene_commands(n: int):
    if n == 0:
        return [dict(x0=0.0, z0=0.2, x_ctrl=(0.0, 50.0, 0.0, 0.05),
                     z_ctrl=(0.0, 50.0, 0.0, 0.0))]
    spots = [(HARD_X - 0.02, -0.015), (HARD_X - 0.02, 0.015),
             (SPONGE_X - 0.02, -0.015), (SPONGE_X - 0.02, 0.015)]
    return [slide(2.0, x0=x, y=y) for x, y in spots[:n]]


def _best(fn, repeats: int, clock) -> float:
    best = []
    for _ in range(5):
        t0 = clock()
        for _ in range(repeats):
            fn()
        best.append((clock() - t0) / repeats)
    return min(best)


def time_update(n_contacts: int, repeats: int) -> dict:
    """Per-block costs [s] of the update (wall, CPU), its contact reading, the bank step."""
    sim, plant, mic = build_scene(scene_commands(n_contacts),
                                  config=MIC.ContactMicrophoneConfig(), approximation="lagged")
    sim.AdvanceTo(0.3)
    ctx = mic.GetMyContextFromRoot(sim.get_context())
    results = plant.get_contact_results_output_port().Eval(
        plant.GetMyContextFromRoot(sim.get_context()))
    active = results.num_hydroelastic_contacts() + results.num_point_pair_contacts()
    ds = mic.AllocateDiscreteVariables()

    def update():
        ds.SetFrom(ctx.get_discrete_state())
        mic._update(ctx, ds)

    update()
    out = {"seen": active,
           "wall": _best(update, repeats, time.perf_counter),
           "cpu": _best(update, repeats, time.thread_time)}
    V = mic.GetInputPort("body_spatial_velocities").Eval(ctx)
    # the contact reading, as in an update of ongoing contacts (known pairs, no onsets)
    try:
        known = mic._evaluate_contacts(ctx, None, V, {})
        out["contacts"] = _best(lambda: mic._evaluate_contacts(ctx, None, V, known), repeats,
                                time.thread_time)
    except TypeError:  # another version's signature
        out["contacts"] = float("nan")
    # the modal bank alone, excited as by these contacts (a scraping noise item each, a step)
    bank = mic.modal_bank
    noise = {}
    for c in range(n_contacts):
        noise.setdefault((c % len(bank.slices), "scr"), []).append((c, 1e-5, 1e-7))
    events = {(0, "step"): [(100, 0.1)]} if n_contacts else {}
    z = np.zeros(bank.num_modes, complex) + (1e-3 if n_contacts else 0.0)
    bank.step(z, events, {}, noise)
    out["bank"] = _best(lambda: bank.step(z, events, {}, noise), repeats, time.thread_time)
    # in simulation: extra CPU per block, microphone on vs off
    extra = []
    for _ in range(3):
        cost = {}
        for on in (False, True):
            sim, _, _ = build_scene(scene_commands(n_contacts), approximation="lagged", mic=on,
                                    config=MIC.ContactMicrophoneConfig() if on else None)
            sim.Initialize()
            t0 = time.thread_time()
            sim.AdvanceTo(1.0)
            cost[on] = time.thread_time() - t0
        extra.append((cost[True] - cost[False]) / (1.0 / BLOCK))
    out["in_sim"] = statistics.median(extra)
    return out


def small_scene_rtf(mic_on: bool, duration: float, time_step: float) -> tuple[float, float]:
    cmds = [strike(HARD_X, 0.002, 0.0005), slide(2.0, x0=SPONGE_X - 0.02)]
    sim, _, _ = build_scene(cmds, config=MIC.ContactMicrophoneConfig() if mic_on else None,
                            mic=mic_on, time_step=time_step)
    sim.Initialize()
    w0, c0 = time.perf_counter(), time.thread_time()
    sim.AdvanceTo(duration)
    return duration / (time.perf_counter() - w0), duration / (time.thread_time() - c0)


def _station_loop(mic_on: bool, base: str = "hard_slanted"):
    from mulsa_drake.config import Scenario  # noqa: PLC0415
    from mulsa_drake.station import build_station  # noqa: PLC0415
    from mulsa_drake.tasks import packing  # noqa: PLC0415
    from mulsa_drake.tasks.common import EpisodeLoop  # noqa: PLC0415

    scenario = Scenario()
    scenario.packing.base = base
    scenario.camera.enabled = False
    scenario.gelsight.enabled = False
    scenario.microphone.enabled = mic_on
    station = build_station(scenario.validate())
    assert ("microphone" in station.systems) == mic_on
    return EpisodeLoop(station, packing.make_expert(station), packing.PackingTask(scenario))


def station_rtf(mic_on: bool, seed: int = 0) -> tuple[float, float]:
    """(wall RTF, CPU RTF) of one full expert episode in the packing station."""
    loop = _station_loop(mic_on)
    c0 = time.thread_time()
    outcome = loop.run(seed)
    cpu = time.thread_time() - c0
    if not outcome.success:
        print(f"  (warning: the expert episode ended with {outcome.reason})")
    return outcome.sim_time / outcome.wall_time, outcome.sim_time / cpu


def station_attributed(seed: int = 0) -> tuple[float, float, float]:
    """(microphone CPU per block [s], its share of the rest of the episode's CPU, blocks)
    from one "on" episode with the microphone's event handlers timed (thread CPU)."""
    spent = [0.0]
    originals = {}
    names = ("_update", "_file_blocks")
    for name in names:
        orig = getattr(MIC.ContactMicrophone, name)
        originals[name] = orig

        def timed(self, *args, _orig=orig):
            t0 = time.thread_time()
            try:
                return _orig(self, *args)
            finally:
                spent[0] += time.thread_time() - t0

        setattr(MIC.ContactMicrophone, name, timed)
    try:
        loop = _station_loop(True)  # the handlers are bound when the system is built
        c0 = time.thread_time()
        outcome = loop.run(seed)
        cpu = time.thread_time() - c0
    finally:
        for name, orig in originals.items():
            setattr(MIC.ContactMicrophone, name, orig)
    blocks = outcome.sim_time / BLOCK
    return spent[0] / blocks, spent[0] / (cpu - spent[0]), blocks


def rtf_rows(fn, reps: int):
    """Alternating off/on runs (ABBA...): medians and the median of the per-pair losses."""
    off, on = [], []
    for r in range(reps):
        order = (False, True) if r % 2 == 0 else (True, False)
        res = {m: fn(m) for m in order}
        off.append(res[False])
        on.append(res[True])
    med = [statistics.median(x[i] for x in runs) for runs in (off, on) for i in (0, 1)]
    paired = [statistics.median(1 - b[i] / a[i] for a, b in zip(off, on, strict=True))
              for i in (0, 1)]
    return med, paired  # (wall off, cpu off, wall on, cpu on), (wall loss, cpu loss)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs")
    ap.add_argument("--no-station", action="store_true", help="skip the packing station")
    ap.add_argument("--reps", type=int, default=None,
                    help="off/on pairs per real-time-factor row (default 3, quick 1)")
    ap.add_argument("--microphone-module", metavar="FILE",
                    help="benchmark this version of mulsa_drake/sensors/microphone.py")
    args = ap.parse_args()
    if args.microphone_module:
        use_microphone_module(args.microphone_module)
        print(f"microphone module: {args.microphone_module}")
    repeats = 100 if args.quick else 400
    print("Cost of one 10 ms block (441 samples at 44.1 kHz), one core; x RT = 10 ms / time")
    print(f"{'contacts':>8} {'seen':>4} {'update wall us':>14} {'x RT':>6} {'update cpu us':>13} "
          f"{'x RT':>6} {'contacts us':>11} {'bank us':>8} {'x RT':>6} {'in sim us':>9} "
          f"{'x RT':>6}")
    for n in (0, 1, 4):
        r = time_update(n, repeats)
        print(f"{n:>8} {r['seen']:>4} {r['wall'] * 1e6:>14.1f} {BLOCK / r['wall']:>6.0f} "
              f"{r['cpu'] * 1e6:>13.1f} {BLOCK / r['cpu']:>6.0f} {r['contacts'] * 1e6:>11.1f} "
              f"{r['bank'] * 1e6:>8.1f} {BLOCK / r['bank']:>6.0f} {r['in_sim'] * 1e6:>9.1f} "
              f"{BLOCK / r['in_sim']:>6.0f}")

    reps = args.reps or (1 if args.quick else 3)
    duration = 1.0 if args.quick else 3.0
    print(f"\nReal-time factor, microphone off vs on ({reps} alternating pair(s); medians; "
          "wall clock and thread CPU)")
    print(f"{'scene':>38} {'wall off':>8} {'wall on':>7} {'loss %':>6} {'paired':>6} "
          f"{'cpu off':>7} {'cpu on':>6} {'loss %':>6} {'paired':>6}")
    rows = [(f"small scene, {h * 1e3:.0f} ms step, {duration:.0f} s",
             lambda on, h=h: small_scene_rtf(on, duration, h)) for h in (0.001, 0.002)]
    if not args.no_station:
        rows.append(("packing station, expert episode", station_rtf))
    for label, fn in rows:
        (wo, co, wn, cn), (pw, pc) = rtf_rows(fn, reps)
        print(f"{label:>38} {wo:>8.2f} {wn:>7.2f} {100 * (1 - wn / wo):>6.1f} {100 * pw:>6.1f} "
              f"{co:>7.2f} {cn:>6.2f} {100 * (1 - cn / co):>6.1f} {100 * pc:>6.1f}")
    if not args.no_station:
        per_block, share, blocks = station_attributed()
        print(f"\nstation, microphone events timed inside one episode ({blocks:.0f} blocks): "
              f"{per_block * 1e6:.0f} us CPU per 10 ms block = {100 * share:.1f} % of the rest "
              f"of the episode's CPU (the attributable RTF loss: {100 * share / (1 + share):.1f} %)")


if __name__ == "__main__":
    main()
