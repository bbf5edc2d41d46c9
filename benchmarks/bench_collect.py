"""Demonstration collection benchmark: throughput and bytes per episode-second.

    .venv/bin/python benchmarks/bench_collect.py [--demos-per-base 10] [--pouring-demos 10]

Collects the paper's demonstration set (10 per packing base, 10 pouring) with all
cores, and a one-core run of one episode per packing base for the per-core rate
(both measured in this run), then prints:
  * episodes per minute with 1 worker and with all workers, and the wall time of
    the whole set (target: the 40 + 10 demonstrations in under 10 minutes on 2 cores);
  * stored bytes per episode-second for every stream of the dataset.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from mulsa_drake import geometry as g
from mulsa_drake.config import Scenario
from mulsa_drake.data.collect import collect
from mulsa_drake.data.store import Dataset


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def bytes_per_second(ds: Dataset) -> dict[str, float]:
    sizes, seconds = defaultdict(int), 0.0
    for rec in ds.episodes():
        seconds += rec.attrs["sim_time"]
        for p in rec.path.iterdir():
            if p.is_dir():
                sizes[p.name] += _du(p)
    return {k: v / seconds for k, v in sorted(sizes.items())} if seconds else {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos-per-base", type=int, default=10)
    ap.add_argument("--pouring-demos", type=int, default=10)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--keep", type=Path, default=None, help="keep the datasets here")
    args = ap.parse_args()
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench_collect_"))
    rows = []
    # One core, one episode per base: the per-core rate.
    t0 = time.perf_counter()
    r1 = collect(Scenario(), list(g.PRINTED_BASES), 1, root / "one_core", workers=1, progress=False)
    rows.append(("packing, 1 worker", r1.new_episodes, time.perf_counter() - t0, r1.sim_time))
    # All cores, the paper's set.
    t0 = time.perf_counter()
    rp = collect(Scenario(), list(g.PRINTED_BASES), args.demos_per_base, root / "packing", workers=args.workers)
    rows.append((f"packing, {args.workers} workers", rp.new_episodes, time.perf_counter() - t0, rp.sim_time))
    if args.pouring_demos:
        sc = Scenario()
        sc.task = "pouring"
        t0 = time.perf_counter()
        rq = collect(sc, ["mass_60", "mass_100"], args.pouring_demos // 2, root / "pouring", workers=args.workers)
        rows.append((f"pouring, {args.workers} workers", rq.new_episodes, time.perf_counter() - t0, rq.sim_time))
    print("\n| run | episodes | wall s | episodes / min | sim s / wall s |")
    print("| --- | --- | --- | --- | --- |")
    for name, n, wall, sim in rows:
        print(f"| {name} | {n} | {wall:.0f} | {60 * n / wall:.2f} | {sim / wall:.2f} |")
    total = sum(w for name, _, w, _ in rows if "workers" in name)
    print(f"\nfull demonstration set ({4 * args.demos_per_base} packing + {args.pouring_demos} pouring): "
          f"{total / 60:.1f} min with {args.workers} workers")
    print("\n| stream (packing) | bytes per episode-second |")
    print("| --- | --- |")
    for k, v in bytes_per_second(Dataset.open(root / "packing")).items():
        print(f"| {k} | {v:,.0f} |")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
