"""Parallel collection of scripted-expert demonstrations into a dataset.

``collect(base_scenario, conditions, demos_per_condition, out)`` runs the expert
in worker processes (one station per process and condition, reused across
episodes) until every condition has its number of successful demonstrations,
trying seeds 0, 1, 2, ... in order, so the dataset does not depend on the number
of workers. Each episode is written atomically by its worker; failed expert
episodes go to ``failed/`` (out of the training set) unless ``keep_failed``.
Re-running the same collection resumes: ids already present are skipped. With
``keep_failed`` every attempted episode is stored and counts as a demonstration.

``driver=<checkpoint>`` collects DAgger data instead: the trained policy drives and the
expert labels each tick (:class:`mulsa_drake.policies.ExpertLabelledPolicy`); every
rollout is kept, failed or not (its labels say how the expert would have recovered).
Pass a ``seed_offset`` away from the demonstrations' seeds and the evaluation's (100000+).
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from mulsa_drake.config import Scenario, dump_scenario, load_scenario
from mulsa_drake.data.recorder import condition_of, episode_id
from mulsa_drake.data.store import Dataset, DatasetError
from mulsa_drake.data.training import TRAINING_KEYS, training_view, write_training_view
from mulsa_drake.parallel import JobSource, run_jobs


@dataclass
class CollectionReport:
    """What a collection did (counts include episodes found from earlier runs)."""

    out: str
    successes: dict = field(default_factory=dict)  # condition -> demonstrations in the dataset
    failures: dict = field(default_factory=dict)  # condition -> failed expert attempts (kept or not)
    new_episodes: int = 0
    skipped: int = 0
    wall_time: float = 0.0
    sim_time: float = 0.0
    failed_ids: list = field(default_factory=list)

    keep_failed: bool = False

    @property
    def success_rate(self) -> float:
        """Expert successes over attempts."""
        stored, bad = sum(self.successes.values()), sum(self.failures.values())
        attempts = stored + (0 if self.keep_failed else bad)
        return (attempts - bad) / attempts if attempts else float("nan")


def scenario_for(base: Scenario, condition: str) -> Scenario:
    """The scenario of one dataset condition (a packing base, or ``mass_<g>`` for pouring)."""
    sc = copy.deepcopy(base)
    if sc.task == "packing":
        sc.packing.base = condition
    else:
        if not condition.startswith("mass_"):
            raise ValueError(f"pouring condition must be mass_<grams>, got {condition!r}")
        sc.pouring.initial_mass_g = float(condition[len("mass_"):])
    return sc.validate()


# ------------------------------------------------------------------ worker side
_LOOPS: dict = {}


def _run_one(scenario_yaml: str, seed: int, out: str, keep_failed: bool, driver: str | None = None,
             training_views: tuple = ()) -> dict:
    from mulsa_drake.data.recorder import record_episode
    from mulsa_drake.episodes import expert_for, task_for
    from mulsa_drake.station import build_station
    from mulsa_drake.tasks.common import EpisodeLoop

    loop = _LOOPS.get((scenario_yaml, driver))
    if loop is None:
        sc = load_scenario(data=scenario_yaml)
        st = build_station(sc)
        if driver is None:
            policy = expert_for(st)
        else:
            from mulsa_drake.policies import ExpertLabelledPolicy
            from mulsa_drake.policy_system import FusionPolicySystem
            from mulsa_drake.tasks.packing import ALIGN_NOISE, ALIGN_TOLERANCE

            # The labeller takes any alignment the demonstrations would (within their targets'
            # spread of the pocket's centre) and descends from there; farther off it aligns.
            labeller = expert_for(st, align_noise=0.0, align_tolerance=ALIGN_NOISE + ALIGN_TOLERANCE)
            policy = ExpertLabelledPolicy(FusionPolicySystem(driver, st), labeller)
        loop = _LOOPS[(scenario_yaml, driver)] = EpisodeLoop(st, policy, task_for(sc))
    sc = loop.station.scenario
    rec = record_episode(sc, seed, loop=loop, policy_name="expert" if driver is None else "dagger")
    if driver is not None:
        rec.attrs["driver"] = driver
    eid = episode_id(sc, seed)
    ds = Dataset.open(out)
    if rec.outcome.success or keep_failed:
        ds.write_episode(eid, rec.arrays, rec.attrs)
        if training_views and all(k in rec.arrays for k in TRAINING_KEYS):
            # From the arrays in memory: the stored ones are the same, and decoding them again
            # is what the training views spare the training processes.
            attrs = ds.episode(eid).attrs
            for camera_wh, tactile_wh in training_views:
                write_training_view(ds.root, eid, training_view(rec.arrays, camera_wh, tactile_wh), attrs,
                                    camera_wh, tactile_wh)
    else:
        ds.write_failure(eid, rec.attrs)
    return {"id": eid, "condition": condition_of(sc), "success": rec.outcome.success,
            "reason": rec.outcome.reason, "sim_time": rec.outcome.sim_time}


# ------------------------------------------------------------------ parent side
class Collection(JobSource):
    """One collection's episodes as jobs for :func:`mulsa_drake.parallel.run_jobs` (what
    :func:`collect` runs; ``mulsa reproduce`` runs it in one pool with the study's other
    stages). The arguments are :func:`collect`'s; bad ones raise ValueError here, before any
    work. Per condition it tries seeds ``seed_offset``, ``seed_offset + 1``, ... in order,
    skipping those the dataset holds, until the condition has its demonstrations (counting
    those running) or ``max_attempts_factor`` times as many attempts; a failure's seed is
    replaced by the next one. :meth:`report` gives the :class:`CollectionReport` and raises
    :class:`DatasetError` if a condition came out short."""

    def __init__(self, base: Scenario, conditions: list[str], demos_per_condition: int, out: str | Path, *,
                 keep_failed: bool = False, max_attempts_factor: int = 3, progress: bool = True,
                 seed_offset: int = 0, driver: str | Path | None = None, training_views=(),
                 name: str = "collect", on_done=None):
        if driver is not None:
            if base.task != "packing":
                raise ValueError(f"expert-labelled rollouts (driver=) exist for packing, not {base.task!r}: "
                                 "the pouring expert's reaction lag and vision noise do not make a labeller")
            from mulsa_drake.geometry import PRINTED_BASES

            bad = [c for c in conditions if c not in PRINTED_BASES]
            if bad:
                raise ValueError(f"expert-labelled rollouts (driver=) exist for the printed bases "
                                 f"{', '.join(PRINTED_BASES)}, not {bad[0]!r}")
            from mulsa_drake.learning.checkpoint import read_meta
            from mulsa_drake.policy_system import resolve_checkpoint_path

            driver = resolve_checkpoint_path(driver)
            task = (read_meta(driver).get("model_config") or {}).get("task")  # refuses a missing one
            if task != base.task:
                raise ValueError(f"driver checkpoint {driver!r} is a {task!r} policy, not {base.task!r}")
            keep_failed = True
        if demos_per_condition < 1:
            raise ValueError(f"the number of demonstrations must be >= 1, got {demos_per_condition}")
        if not conditions:
            raise ValueError("no conditions to collect")
        self.name, self.on_done = name, on_done
        self.conditions, self.n, self.max_attempts = list(conditions), demos_per_condition, \
            max_attempts_factor * demos_per_condition
        self.factor, self.keep_failed, self.driver = max_attempts_factor, keep_failed, driver
        self.training_views = tuple((None if c is None else tuple(int(v) for v in c),
                                     None if t is None else tuple(int(v) for v in t)) for c, t in training_views)
        self.scenarios = {c: scenario_for(base, c) for c in conditions}  # validates before writing anything
        self.ds = Dataset.create_or_open(out, base.task, {"created_by": "mulsa collect"})
        self.yaml_of = {c: dump_scenario(sc) for c, sc in self.scenarios.items()}
        self.next_seed = {c: seed_offset for c in conditions}
        self.attempts = {c: 0 for c in conditions}
        self.inflight = {c: 0 for c in conditions}
        self.ok = {c: 0 for c in conditions}
        self.bad = {c: 0 for c in conditions}
        self._report = CollectionReport(out=str(out), keep_failed=keep_failed)
        self._t0 = time.perf_counter()
        self._bar = _progress(demos_per_condition * len(conditions), progress)

    def _wants(self, c: str) -> bool:
        return self.ok[c] + self.inflight[c] < self.n and self.attempts[c] < self.max_attempts

    def _advance(self, c: str) -> bool:
        """Skips the seeds of condition ``c`` next in line that the dataset holds (done by an
        earlier, perhaps interrupted, run); True when ``c`` wants another episode run."""
        while self._wants(c):
            eid = episode_id(self.scenarios[c], self.next_seed[c])
            stored = self.ds.stored_success(eid)
            if stored is None:
                return True
            self.next_seed[c] += 1
            self.attempts[c] += 1
            self._report.skipped += 1
            if stored or (self.keep_failed and (self.ds.root / "episodes" / eid).is_dir()):
                self.ok[c] += 1
                self._bar.update(1)
            if not stored:
                self.bad[c] += 1
        return False

    def next_job(self):
        for c in self.conditions:
            if self._advance(c):
                seed = self.next_seed[c]
                self.next_seed[c] += 1
                self.attempts[c] += 1
                self.inflight[c] += 1
                return _run_one, (self.yaml_of[c], seed, str(self.ds.root), self.keep_failed, self.driver,
                                  self.training_views), c
        return None

    def on_result(self, c: str, r: dict) -> None:
        self.inflight[c] -= 1
        self._report.new_episodes += 1
        self._report.sim_time += r["sim_time"]
        if r["success"] or self.keep_failed:
            self.ok[c] += 1
            self._bar.update(1)
        if not r["success"]:
            self.bad[c] += 1
            self._report.failed_ids.append(f"{r['id']} ({r['reason']})")
        n_ok, n_bad = sum(self.ok.values()), sum(self.bad.values())
        self._bar.set_postfix_str(f"success {n_ok}/{n_ok + n_bad}")

    @property
    def finished(self) -> bool:
        return not any(self.inflight.values()) and not any([self._advance(c) for c in self.conditions])

    def on_finish(self) -> None:
        self._bar.close()
        self._report.successes, self._report.failures = dict(self.ok), dict(self.bad)
        self._report.wall_time = time.perf_counter() - self._t0
        if self.on_done is not None:
            self.on_done(self.report())

    def report(self) -> CollectionReport:
        """What the collection did; raises DatasetError if a condition is short."""
        short = {c: self.n - self.ok[c] for c in self.conditions if self.ok[c] < self.n}
        if short:
            raise DatasetError(f"the expert could not produce enough successful demonstrations within "
                               f"{self.factor}x attempts: missing {short}")
        return self._report


def collect(base: Scenario, conditions: list[str], demos_per_condition: int, out: str | Path, *,
            workers: int | None = None, keep_failed: bool = False, max_attempts_factor: int = 3,
            progress: bool = True, seed_offset: int = 0, driver: str | Path | None = None,
            training_views=()) -> CollectionReport:
    """Collects ``demos_per_condition`` successful expert demonstrations per condition
    (``driver``: that many expert-labelled rollouts of a checkpoint, see the module doc).
    ``training_views``: (camera (w, h), tactile (w, h)) frame sizes (None: as recorded) at which
    each stored episode's training view is written too
    (:func:`mulsa_drake.data.training.write_training_view`)."""
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    src = Collection(base, conditions, demos_per_condition, out, keep_failed=keep_failed,
                     max_attempts_factor=max_attempts_factor, progress=progress, seed_offset=seed_offset,
                     driver=driver, training_views=training_views)
    run_jobs([src], workers)
    return src.report()


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="demonstrations", unit="ep", disable=not enabled, dynamic_ncols=True)
