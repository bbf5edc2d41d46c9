"""Contact microphone cost: synthesis speed and the simulation's real-time-factor loss.

Run: ``.venv/bin/python benchmarks/bench_microphone.py [--quick]``

Table 1, synthesis: the microphone's periodic update (contact reading + synthesis of one
10 ms block of 441 samples), called repeatedly on a fixed context with 0, 1 and 4 active
sliding contacts, and the modal bank alone; "x real time" = samples synthesised per wall
second / sample rate (one core, the caller's thread).
Table 2, RTF: a small scene (pegs striking and sliding on the base; hydroelastic, SAP) simulated
with the microphone off and on, side by side (interleaved repeats, median).

The scenes are the test scenes of ``tests/test_microphone.py``.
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

from mulsa_drake.sensors.microphone import ContactMicrophoneConfig  # noqa: E402

FS = 44100


def scene_commands(n: int):
    if n == 0:
        return [dict(x0=0.0, z0=0.2, x_ctrl=(0.0, 50.0, 0.0, 0.05),
                     z_ctrl=(0.0, 50.0, 0.0, 0.0))]
    spots = [(HARD_X - 0.02, -0.015), (HARD_X - 0.02, 0.015),
             (SPONGE_X - 0.02, -0.015), (SPONGE_X - 0.02, 0.015)]
    return [slide(5.0, x0=x, y=y) for x, y in spots[:n]]


def time_update(n_contacts: int, repeats: int) -> tuple[float, int, float]:
    """(seconds per update, active contacts seen, seconds per ModalBank.step)."""
    sim, plant, mic = build_scene(scene_commands(n_contacts),
                                  config=ContactMicrophoneConfig(), approximation="lagged")
    sim.AdvanceTo(0.3)
    ctx = mic.GetMyContextFromRoot(sim.get_context())
    results = plant.get_contact_results_output_port().Eval(
        plant.GetMyContextFromRoot(sim.get_context()))
    active = results.num_hydroelastic_contacts() + results.num_point_pair_contacts()
    ds = mic.AllocateDiscreteVariables()
    best = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats):
            ds.SetFrom(ctx.get_discrete_state())
            mic._update(ctx, ds)
        best.append((time.perf_counter() - t0) / repeats)
    # the modal bank alone, with the same kind of excitation (one scrape channel per contact)
    bank = mic.modal_bank
    rng = np.random.default_rng(0)
    dense = {(m % len(bank.slices), "scr"): rng.standard_normal(441) * 1e-5
             for m in range(min(n_contacts, 2))}
    events = {(0, "step"): [(100, 0.1)]} if n_contacts else {}
    z = np.zeros(bank.num_modes, complex) + (1e-3 if n_contacts else 0.0)
    t0 = time.perf_counter()
    for _ in range(repeats):
        bank.step(z, events, dense)
    core = (time.perf_counter() - t0) / repeats
    return min(best), active, core


def rtf(mic_on: bool, duration: float, time_step: float) -> float:
    cmds = [strike(HARD_X, 0.06, 0.01), slide(5.0, x0=SPONGE_X - 0.02)]
    sim, _, _ = build_scene(cmds, config=ContactMicrophoneConfig() if mic_on else None,
                            mic=mic_on, time_step=time_step)
    sim.Initialize()
    t0 = time.perf_counter()
    sim.AdvanceTo(duration)
    return duration / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args()
    repeats = 100 if args.quick else 400
    print("Synthesis cost (one 10 ms block = 441 samples at 44.1 kHz; single core)")
    print(f"{'active contacts':>16} {'seen':>5} {'update us':>10} {'x real time':>12} "
          f"{'bank us':>8} {'bank x RT':>10}")
    for n in (0, 1, 4):
        per, active, core = time_update(n, repeats)
        print(f"{n:>16} {active:>5} {per * 1e6:>10.1f} {0.01 / per:>12.0f} "
              f"{core * 1e6:>8.1f} {0.01 / core:>10.0f}")
    duration = 1.0 if args.quick else 3.0
    reps = 2 if args.quick else 3
    print(f"\nReal-time factor, {duration:.0f} s of a 2-peg scene (strike + slide), SAP, "
          f"median of {reps} interleaved runs")
    print(f"{'time step':>10} {'RTF off':>8} {'RTF on':>8} {'loss %':>7}")
    for h in (0.001, 0.002):
        off, on = [], []
        for _ in range(reps):
            off.append(rtf(False, duration, h))
            on.append(rtf(True, duration, h))
        m_off, m_on = statistics.median(off), statistics.median(on)
        print(f"{h * 1e3:>8.0f}ms {m_off:>8.2f} {m_on:>8.2f} {100 * (1 - m_on / m_off):>7.1f}")


if __name__ == "__main__":
    main()
