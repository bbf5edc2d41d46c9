"""Demonstrations with numpy on and off transparent huge pages, side by side.

    .venv/bin/python benchmarks/bench_huge_pages.py [--task packing] [--demos 4] [--rounds 2]

numpy madvises huge pages for its arrays of >= 4 MiB (a demonstration's stacked camera
and tactile frames, 40-160 MB a stream). The worker pools turn that off
(:func:`mulsa_drake.parallel.no_numpy_huge_pages`). This benchmark records the same
quick-preset demonstrations (recording and zarr write included) with huge pages on and
off, alternating the two arms ``--rounds`` times. Each arm runs ``--workers`` processes
at once, like the collection pool. It prints the wall time of each arm per round and
the ratio of the arms' totals.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(task: str, seeds: list[int], huge: bool, out: str) -> None:
    from mulsa_drake.parallel import init_worker, no_numpy_huge_pages

    init_worker()
    no_numpy_huge_pages(off=not huge)
    from mulsa_drake.config import dump_scenario
    from mulsa_drake.data.collect import _run_one, scenario_for
    from mulsa_drake.data.store import Dataset
    from mulsa_drake.reproduce import PRESETS, _conditions, demo_scenario

    sc = demo_scenario(task, None, PRESETS["quick"])
    conds = _conditions(task)
    Dataset.create_or_open(out, sc.task, {"created_by": "bench_huge_pages"})
    times = []
    for i, seed in enumerate(seeds):
        y = dump_scenario(scenario_for(sc, conds[i % len(conds)]))
        t0 = time.perf_counter()
        r = _run_one(y, seed, out, True)
        times.append((time.perf_counter() - t0, r["sim_time"]))
    print(json.dumps(times))


def _arm(task: str, demos: int, workers: int, huge: bool, root: Path, tag: str) -> tuple[float, float, float]:
    """(wall s of the arm, summed demo wall s, summed sim s)."""
    per = [list(range(w, demos, workers)) for w in range(workers)]
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, __file__, "--child", task, ",".join(map(str, s)),
                               "1" if huge else "0", str(root / f"{tag}_w{w}")],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for w, s in enumerate(per) if s]
    outs = [p.communicate()[0] for p in procs]
    wall = time.perf_counter() - t0
    if any(p.returncode for p in procs):
        raise SystemExit(f"a child failed: {[p.returncode for p in procs]}")
    rows = [tuple(x) for o in outs for x in json.loads(o.strip().splitlines()[-1])]
    return wall, sum(r[0] for r in rows), sum(r[1] for r in rows)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        task, seeds, huge, out = sys.argv[2:6]
        _child(task, [int(s) for s in seeds.split(",")], huge == "1", out)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=("packing", "pouring"), default="packing")
    ap.add_argument("--demos", type=int, default=4, help="demonstrations per arm and round")
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_huge_pages_"))
    rows, total = [], {True: 0.0, False: 0.0}
    for r in range(args.rounds):
        for huge in (True, False) if r % 2 == 0 else (False, True):
            wall, demo_s, sim_s = _arm(args.task, args.demos, args.workers, huge, root, f"r{r}_{int(huge)}")
            total[huge] += wall
            rows.append((r, "on" if huge else "off", wall, demo_s / args.demos, sim_s / args.demos))
    print(f"{args.task}: {args.demos} demonstrations per arm and round, {args.workers} processes at once")
    print(f"{'round':>5}  {'huge pages':>10}  {'arm wall s':>10}  {'s / demo (1 proc)':>17}  {'sim s / demo':>12}")
    for r, arm, wall, per_demo, sim in rows:
        print(f"{r:>5}  {arm:>10}  {wall:>10.1f}  {per_demo:>17.1f}  {sim:>12.1f}")
    print(f"total wall, off / on: {total[False]:.1f} / {total[True]:.1f} s = {total[False] / total[True]:.3f}")


if __name__ == "__main__":
    main()
