"""A finished study's job times replayed through two schedules: stage by stage, and one pool.

    .venv/bin/python benchmarks/bench_schedule.py results/ [--workers 2] [--load-s 0]

``mulsa reproduce`` runs every stage in one pool (:func:`mulsa_drake.parallel.run_jobs`):
a stage's jobs first, the later stages' ready jobs in the cores it leaves idle. Before
session 22 each stage ran in a pool of its own, after the previous one had ended. This
replays the jobs a finished study measured through both policies, as a discrete-event model
on ``--workers`` cores (no processes are started, so pool start-ups are not counted):

* demonstrations: each episode's recorded wall time (``wall_time`` in its attributes), in the
  collection's order (condition by condition, seeds in order);
* training: each run's ``train s`` (report.json), longest first, plus ``--load-s`` the first
  time a worker trains on a task (its dataset load; ~0 with training views, 32-42 s without);
* trials: each trial's ``duration``; a method's trials wait for its training (one pool) or
  for the whole training stage (stage by stage).

It prints each policy's makespan and idle worker-seconds in a table.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
from pathlib import Path


def study_jobs(run: Path) -> dict:
    """task -> {"collect": [s], "train": [(method, s)] longest first, "trials": {method: [s]}}."""
    from mulsa_drake.data.store import Dataset
    from mulsa_drake.reproduce import longest_first

    rep = json.loads((run / "report.json").read_text())
    tasks = {}
    for r in rep["results"]:
        tasks.setdefault(r["task"], {"results": {}})["results"][r["method"]] = r
    out = {}
    for task, d in tasks.items():
        eps = [e.attrs for e in Dataset.open(run / "data" / task).episodes()]
        conds = list(dict.fromkeys(a["condition"] for a in sorted(eps, key=lambda a: a["seed"])))
        collect = [a["wall_time"] for c in conds for a in sorted(eps, key=lambda a: a["seed"]) if a["condition"] == c]
        res = d["results"]
        train = [(m, float(res[m]["train"].get("wall_s") or 0.0)) for m in longest_first(list(res))]
        trials = {m: [float(t["duration"]) for t in res[m]["trials"]] for m in res}
        out[task] = {"collect": collect, "train": train, "trials": trials}
    return out


class _Model:
    """Discrete-event list scheduling of the study's jobs on ``workers`` cores."""

    def __init__(self, jobs: dict, workers: int, load_s: float):
        self.jobs, self.workers, self.load_s = jobs, workers, load_s

    def run(self, one_pool: bool) -> float:
        stages = []  # [task, kind, queue, running, ended, extra]
        for task, d in self.jobs.items():
            stages += [[task, "collect", list(d["collect"]), 0, False, None],
                       [task, "train", list(d["train"]), 0, False, set()],
                       [task, "eval", [], 0, False, set()]]
        loaded: set = set()
        busy: list = [None] * self.workers
        events: list = []
        seq = itertools.count()
        t = 0.0

        def ready(i: int):
            task, kind, queue, _, _, extra = stages[i]
            if not one_pool and any(not s[4] for s in stages[:i]):
                return None  # stage by stage: every earlier stage has ended
            if kind == "train" and not stages[i - 1][4]:
                return None
            if kind == "eval":
                for m in self.jobs[task]["trials"]:
                    if m in stages[i - 1][5] and m not in extra:
                        extra.add(m)
                        queue += self.jobs[task]["trials"][m]
            return queue.pop(0) if queue else None

        def close() -> None:
            for i, s in enumerate(stages):
                if s[4] or s[2] or s[3]:
                    continue
                if s[1] == "train" and not stages[i - 1][4]:
                    continue
                if s[1] == "eval" and (not stages[i - 1][4] or len(s[5]) < len(self.jobs[s[0]]["trials"])):
                    continue
                s[4] = True

        close()
        while True:
            for k in range(self.workers):
                if busy[k] is not None:
                    continue
                for i, s in enumerate(stages):
                    if s[4]:
                        continue
                    job = ready(i)
                    if job is None:
                        continue
                    if s[1] == "train":
                        m, dur = job
                        if (k, s[0]) not in loaded:
                            loaded.add((k, s[0]))
                            dur += self.load_s
                    else:
                        dur = job
                    s[3] += 1
                    busy[k] = (i, job)
                    heapq.heappush(events, (t + dur, next(seq), k))
                    break
            close()
            if not events:
                return t
            t, _, k = heapq.heappop(events)
            i, job = busy[k]
            busy[k] = None
            stages[i][3] -= 1
            if stages[i][1] == "train":
                stages[i][5].add(job[0])
            close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished `mulsa reproduce` folder")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--load-s", type=float, default=0.0, help="s of a worker's first dataset load per task")
    args = ap.parse_args()
    jobs = study_jobs(args.run)
    work = sum(sum(d["collect"]) + sum(s for _, s in d["train"]) + sum(map(sum, d["trials"].values()))
               for d in jobs.values())
    loads = args.load_s * args.workers * len(jobs)  # every worker trains on every task
    model = _Model(jobs, args.workers, args.load_s)
    rows = [(name, model.run(one)) for name, one in (("stage by stage", False), ("one pool", True))]
    print(f"\n{args.run}: {work:.0f} worker-s of jobs, {args.workers} workers, dataset load {args.load_s:g} s\n")
    print("| schedule | makespan s | idle worker-s |")
    print("|---|---|---|")
    for name, t in rows:
        print(f"| {name} | {t:.0f} | {args.workers * t - work - loads:.0f} |")
    print(f"| one pool / stage by stage | {rows[1][1] / rows[0][1]:.3f} | |")


if __name__ == "__main__":
    main()
