"""Ways past the two flat bumps, scripted, over many seeds: which of them need touch.

Finding 6 of the paper (without touch the flat bumps fail) needs every way that does not
tell the back shelf from the left one to fail on one of them. This benchmark runs scripted
ways on both flat bases, physics only (the scripted policy reads the privileged load), and
prints one row per base and way: trials passed, how far the tip ended off along the wrong
axis, and the failures' reasons (docs/reproduce.md, session 24). Ways, each the scripted
expert (``ScriptedPackingPolicy``) with its own random variations off:

* ``expert``: the base's own response (-x off the back shelf, -y off the left one);
* ``other_way``: the other shelf's response;
* ``push``: straight down, no reaction (the blind policy);
* ``slide_push``: the other shelf's response under a 15-22 N load instead of 1-5 N (the
  slide-and-push of run 49's V+A);
* ``-y<k> -x``: a fixed path, the same on both bases: the first k ticks after the contact
  slide -y, then -x until the peg drops (``wrong_way="-y"`` before ``avoid_front``);
* ``-x<k> -y``: likewise -x first, then -y.

``expert`` differs by base (it needs touch); ``push`` and the fixed paths are the same on
both, and finding 6 needs each of them to fail on one. The last table gives the fixed paths'
pass rates over both bases.

    .venv/bin/python benchmarks/bench_flat_escapes.py [--seeds 5] [--ticks 8 16 30] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
from collections import Counter

os.environ.setdefault("OMP_NUM_THREADS", "1")

FLAT = ("back_flat", "left_flat")
WRONG_AXIS = {"back_flat": 1, "left_flat": 0}  # the other shelf's way: y on the back one, x on the left one
_RESPONSE_OF_WAY = {"-x": "avoid_front", "-y": "avoid_right"}


def _policy(station, way: str):
    from mulsa_drake.tasks import packing

    base = station.scene.base_name
    other = packing.EXPERT_RESPONSE[packing.CONFUSABLE_BASE[base]]
    quiet = dict(noise_prob=0.0, response_noise_prob=0.0, hesitation_prob=0.0)
    if way == "expert":
        return packing.ScriptedPackingPolicy(station.scene, **quiet)
    if way == "other_way":
        return packing.ScriptedPackingPolicy(station.scene, response=other, **quiet)
    if way == "push":
        return packing.ScriptedPackingPolicy(station.scene, response="push", react=False, **quiet)
    if way == "slide_push":
        return packing.ScriptedPackingPolicy(station.scene, response=other, slide_load=(15.0, 22.0), **quiet)
    if way.startswith(("-y", "-x")):
        first, then = way.split()
        quiet.update(response_noise_prob=1.0, response_noise_ticks=int(first[2:]), wrong_way=first[:2])
        return packing.ScriptedPackingPolicy(station.scene, response=_RESPONSE_OF_WAY[then], **quiet)
    raise ValueError(f"unknown way {way!r}")


def run_way(base: str, way: str, seeds: list[int]) -> tuple[str, str, list[tuple[bool, str, float]]]:
    """(base, way, per seed (success, reason, tip offset along the wrong axis in mm))."""
    from mulsa_drake.config import Scenario
    from mulsa_drake.station import build_station
    from mulsa_drake.tasks.common import EpisodeLoop
    from mulsa_drake.tasks.packing import PackingTask

    sc = Scenario()
    sc.packing.base = base
    sc.camera.enabled = sc.gelsight.enabled = sc.microphone.enabled = False
    sc = sc.validate()
    st = build_station(sc)
    loop = EpisodeLoop(st, _policy(st, way), PackingTask(sc))
    rows = []
    for seed in seeds:
        o = loop.run(seed)
        rows.append((bool(o.success), o.reason, 1000.0 * abs(o.info["tip_offset_xy"][WRONG_AXIS[base]])))
    return base, way, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="trials per base and way (seeds 100, 101, ...)")
    ap.add_argument("--ticks", type=int, nargs="+", default=[8, 16, 30], help="first-leg ticks of the fixed paths")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.seeds < 1 or any(k < 1 for k in args.ticks):
        ap.error(f"--seeds and --ticks must be >= 1, got {args.seeds} and {args.ticks}")

    from tqdm import tqdm

    from mulsa_drake.parallel import worker_pool

    seeds = list(range(100, 100 + args.seeds))
    paths = [p for k in args.ticks for p in (f"-y{k} -x", f"-x{k} -y")]
    ways = ["expert", "other_way", "push", "slide_push", *paths]
    results = {}
    with worker_pool(args.workers) as pool:
        futures = [pool.submit(run_way, b, w, seeds) for b in FLAT for w in ways]
        for f in tqdm(futures, desc="ways", unit="way"):
            base, way, rows = f.result()
            results[base, way] = rows

    print(f"\n{len(seeds)} seeds per row ({seeds[0]}-{seeds[-1]}); wrong axis: y on back_flat, x on left_flat\n")
    print("| base | way | passed | tip off along the wrong axis, mm (min-max) | failures |")
    print("|---|---|---|---|---|")
    for b in FLAT:
        for w in ways:
            rows = results[b, w]
            off = [r[2] for r in rows]
            fails = Counter(r[1] for r in rows if not r[0])
            print(f"| {b} | {w} | {sum(r[0] for r in rows)} / {len(rows)} | {min(off):.1f}-{max(off):.1f} | "
                  f"{', '.join(f'{k} {v}' for k, v in sorted(fails.items())) or '-'} |")

    print("\nFixed paths that need no touch (the same on both bases), passed:\n")
    print("| path | back_flat | left_flat | both |")
    print("|---|---|---|---|")
    n = len(seeds)
    for p in paths:
        back, left = (sum(r[0] for r in results[b, p]) for b in FLAT)
        print(f"| {p} | {back} / {n} | {left} / {n} | {back + left} / {2 * n} |")


if __name__ == "__main__":
    main()
