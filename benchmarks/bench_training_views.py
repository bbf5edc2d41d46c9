"""Loading a dataset for training: decoding the zarr episodes against reading their training views.

    .venv/bin/python benchmarks/bench_training_views.py [--data results/data/pouring] [--rounds 2]

Each training process of ``mulsa reproduce`` loads the whole dataset at the methods' frame
sizes (:func:`mulsa_drake.data.training.load_training_episodes`). Decoding means one zarr chunk
per stored frame and a resize of every frame; a training view
(:func:`mulsa_drake.data.training.write_training_view`, written by the collection) is the
resized result, stored uncompressed. This benchmark loads the same dataset both ways in
fresh processes, alternating ``--rounds`` times, checks that both give identical episodes,
and prints a table of wall and CPU seconds and their ratios. Without ``--data`` it records
4 quick-preset packing demonstrations into a temporary dataset first.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(data: str, use_views: bool, wh: str) -> None:
    import hashlib

    from mulsa_drake.parallel import init_worker

    init_worker()
    from mulsa_drake.data.training import load_training_episodes

    cam, tac = json.loads(wh)
    c0, t0 = time.process_time(), time.perf_counter()
    eps = load_training_episodes(data, camera_wh=cam, tactile_wh=tac, use_views=use_views)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    h = hashlib.sha256()
    for e in eps:
        for a in (e.camera, e.tactile_left, e.tactile_right, e.audio, e.action, e.proprio["ee_pose"],
                  e.camera_times, e.tactile_times, e.action_times):
            h.update(a.tobytes())
    print(json.dumps({"wall": wall, "cpu": cpu, "episodes": len(eps), "hash": h.hexdigest()}))


def _load(data: Path, use_views: bool, wh) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", str(data), "1" if use_views else "0", json.dumps(wh)],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _record(root: Path, demos: int, wh) -> Path:
    from mulsa_drake.data.collect import collect
    from mulsa_drake.reproduce import PRESETS, _conditions, demo_scenario

    conds = _conditions("packing")
    per = max(1, demos // len(conds))
    collect(demo_scenario("packing", None, PRESETS["quick"]), conds, per, root / "packing", workers=2,
            training_views=[wh])
    return root / "packing"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2], sys.argv[3] == "1", sys.argv[4])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="a dataset (default: record 4 packing demonstrations)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    from mulsa_drake.data.store import Dataset
    from mulsa_drake.reproduce import PRESETS, _train_config

    task = "packing" if args.data is None else Dataset.open(args.data).task
    w = _train_config("mulsa_vat", task, PRESETS["quick"], False).window  # the quick preset's sizes
    wh = [list(w.camera_resize_wh), list(w.tactile_resize_wh)]
    tmp = Path(tempfile.mkdtemp(prefix="bench_views_"))
    try:
        data = args.data if args.data is not None else _record(tmp, 4, wh)
        _load(data, True, wh)  # writes the views that are missing, warms the page cache
        rows = {False: [], True: []}
        for _ in range(args.rounds):
            for views in (False, True):
                rows[views].append(_load(data, views, wh))
        hashes = {r["hash"] for rs in rows.values() for r in rs}
        best = {v: (min(r["wall"] for r in rs), min(r["cpu"] for r in rs)) for v, rs in rows.items()}
        n = rows[True][0]["episodes"]
        print(f"\n{data}: {n} episodes, frames at camera {wh[0]}, tactile {wh[1]}; least of {args.rounds} rounds\n")
        print("| load | wall s | CPU s |")
        print("|---|---|---|")
        print(f"| decode zarr + resize | {best[False][0]:.2f} | {best[False][1]:.2f} |")
        print(f"| training views | {best[True][0]:.2f} | {best[True][1]:.2f} |")
        print(f"| ratio | {best[True][0] / best[False][0]:.3f} | {best[True][1] / best[False][1]:.3f} |")
        print(f"\nidentical episodes both ways: {len(hashes) == 1}")
        if len(hashes) != 1:
            raise SystemExit("the two loads differ")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
