"""Closed-loop evaluation of a trained checkpoint (the paper's protocol), in parallel.

``evaluate(checkpoint, base_scenario, conditions, trials_per_condition, out)`` runs
``trials_per_condition`` trials per condition (packing base, or pouring ``mass_<g>``) from
random starts with seeds ``seed_offset + i`` (default 100000 +: disjoint from the
collection's seeds 0, 1, ...), in spawned worker processes (one station and policy per
process and condition, reused across trials), and writes into ``out``. It is
:func:`plan_evaluation` (checks, trial list) then :func:`evaluate_plans`, which runs several
checkpoints' plans in one pool (``mulsa reproduce`` evaluates all methods that way). Files:

* ``trials.csv`` / ``trials.json``: condition, seed, success, reason, duration (wall s),
  sim_time (s) (+ the task metric, e.g. pouring's ``poured_g``, ``error_g``, ``spilled_g``);
* ``results.md``: the paper's table layout (Table 1 per base + average, Table 2 the
  real-object box; success rates with 95 % Wilson intervals), or Table 3 for pouring
  (mean +- std |poured - 40 g| per initial mass + average);
* ``traces/<id>.json``: per tick the policy's aggregated attention (v, a, t) and the
  contact force on the held object;
* ``fig5_<id>.png``: attention per modality over time for one trial (the first success,
  else the first trial), contact onset (first |object.force_W| > 1 N) and the end marked;
* ``videos/<id>.mp4`` (``videos`` trials, recorded with the dataset recorder into
  ``episodes/`` and rendered by :func:`mulsa_drake.data.inspect.render_episode_video`) and
  ``replays/<id>.html`` (``replays`` trials, Meshcat HTML): the first trials in
  round-robin order over the conditions.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mulsa_drake.config import Scenario, dump_scenario, load_scenario
from mulsa_drake.io import write_text_atomic
from mulsa_drake.parallel import JobSource, run_jobs

EVAL_SEED_OFFSET = 100000
CONTACT_THRESHOLD_N = 1.0
POURING_TARGET_G = 40.0
TABLE1_BASES = ("hard_slanted", "soft_slanted", "back_flat", "left_flat")
METHOD_NAMES = {"mulsa": "MulSA", "direct_concat": "Direct Concat", "du_lstm": "Du et al."}


class EvaluationError(ValueError):
    """Bad evaluation input (checkpoint of another task, no trials, missing task code)."""


@dataclass
class TrialResult:
    condition: str
    seed: int
    success: bool
    reason: str
    duration: float  # wall-clock s
    sim_time: float  # simulated s
    metric: dict = field(default_factory=dict)  # task metric (pouring: poured_g, error_g, spilled_g)
    files: list = field(default_factory=list)

    @property
    def trial_id(self) -> str:
        return f"{self.condition}_s{self.seed:06d}"


@dataclass
class EvaluationReport:
    out: str
    task: str
    method: str
    trials: list = field(default_factory=list)
    table: str = ""
    files: list = field(default_factory=list)
    wall_time: float = 0.0
    alignment: str = "none"  # packing: "scripted" when the heuristic visual alignment ran first


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def newcombe_interval(k1: int, n1: int, k2: int, n2: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % interval of the difference of two success rates, k1 / n1 - k2 / n2: Newcombe's
    hybrid score interval (Stat. Med. 17, 1998, method 10), built from the two Wilson intervals.
    Treats every trial as independent (trials pooled over training runs included)."""
    if n1 <= 0 or n2 <= 0:
        return float("nan"), float("nan")
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return d - math.hypot(p1 - l1, u2 - p2), d + math.hypot(u1 - p1, p2 - l2)


def bootstrap_mean_interval(a, b=None, *, resamples: int = 10000, seed: int = 0,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval (seeded, so deterministic) of mean(a), or of
    mean(a) - mean(b) with each sample resampled on its own: for pouring errors (g), whose
    few trials per method need no normality assumption. Empty input: (nan, nan)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    a = np.asarray(a, float)
    b = None if b is None else np.asarray(b, float)
    if a.size == 0 or (b is not None and b.size == 0):
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    stat = a[rng.integers(0, a.size, (resamples, a.size))].mean(axis=1)
    if b is not None:
        stat = stat - b[rng.integers(0, b.size, (resamples, b.size))].mean(axis=1)
    lo, hi = np.quantile(stat, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def method_label(meta: dict) -> str:
    cfg = meta["model_config"]
    name = METHOD_NAMES.get(cfg["method"], cfg["method"])
    mods = cfg["modalities"]
    if cfg["method"] == "mulsa" or mods != "vat":
        name += " (" + "+".join(m.upper() for m in mods) + ")"
    return name


def check_task_supported(task: str) -> None:
    """Raise EvaluationError naming what is missing when a task cannot run closed loop."""
    if task == "packing":
        return
    if task != "pouring":
        raise EvaluationError(f"unknown task {task!r}; allowed: packing, pouring")
    import importlib.util

    if importlib.util.find_spec("mulsa_drake.tasks.pouring") is None:
        raise EvaluationError("pouring evaluation needs mulsa_drake/tasks/pouring.py (PouringTask), "
                              "which does not exist yet")
    from mulsa_drake import episodes, station

    missing = []
    try:
        station._task_module("pouring")
    except ValueError:
        missing.append("a pouring scene in mulsa_drake.station.build_station (_task_module)")
    sc = Scenario()
    sc.task = "pouring"
    try:
        episodes.task_for(sc)
    except Exception:  # noqa: BLE001 - any failure means episodes.task_for lacks pouring
        missing.append("PouringTask in mulsa_drake.episodes.task_for")
    if missing:
        raise EvaluationError("pouring evaluation needs " + " and ".join(missing) + " (not there yet)")


def scenario_for(base: Scenario, condition: str) -> Scenario:
    """The scenario of one evaluation condition. Pouring trials are test trials: the fixed
    cup is shifted from its training position (``PouringParams.test_shift_range``)."""
    from mulsa_drake.data.collect import scenario_for as _sf

    sc = _sf(base, condition)
    if sc.task == "pouring":
        sc.pouring.test_trial = True
    return sc


def lean_scenario(sc: Scenario, modalities: str) -> Scenario:
    """``sc`` with only the sensors a policy of ``modalities`` reads, and the GelSight computing
    only the frames the policy reads (``frame_stride``: update_rate_hz / policy_rate_hz when
    whole). The sensors observe the plant and never act on it, so a trial's physics, the
    policy's inputs and its outcome are the same as with every sensor at its full rate
    (tests/test_policy_loop.py checks it); media trials keep them all for the sensor videos."""
    import copy

    sc = copy.deepcopy(sc)
    sc.camera.enabled = sc.camera.enabled and "v" in modalities
    sc.microphone.enabled = sc.microphone.enabled and "a" in modalities
    sc.gelsight.enabled = sc.gelsight.enabled and "t" in modalities
    ratio = sc.gelsight.sensor.update_rate_hz / sc.policy_rate_hz
    if sc.gelsight.enabled and round(ratio) >= 1 and abs(ratio - round(ratio)) < 1e-9:
        sc.gelsight.sensor.frame_stride = int(round(ratio))
        # Lean trials record nothing (media trials run every sensor), so the recording rate
        # simply follows the frames (it must divide their rate).
        sc.recording.tactile_image_hz = sc.gelsight.sensor.frame_rate_hz
    return sc.validate()


# ------------------------------------------------------------------ one trial
def run_trial(loop, seed: int, *, record=None, record_meshcat: bool = False):
    """One closed-loop trial on a prebuilt EpisodeLoop: (Outcome, trace dict).

    The trace holds per policy tick the tick time, the attention output of the policy (if
    it has one) and |object.force_W| (if the station exports it). ``record``: an
    EpisodeRecorder whose observers and tick callback are added.
    """
    st, pol = loop.station, loop.policy
    d = st.diagram
    has_force = d.HasOutputPort("object.force_W")
    has_attention = pol.HasOutputPort("attention")
    trace = {"time": [], "attention": [], "force": [], "attention_time": []}

    def on_tick(root):
        if record is not None:
            record.on_tick(root)
        trace["time"].append(root.get_time())
        if has_force:
            f = d.GetOutputPort("object.force_W").Eval(d.GetMyContextFromRoot(root))
            trace["force"].append(float(np.linalg.norm(f)))
        if has_attention:
            pc = pol.GetMyContextFromRoot(root)
            trace["attention"].append([float(v) for v in pol.GetOutputPort("attention").Eval(pc)])
            trace["attention_time"].append(float(pol.memory(pc).last_tick) if hasattr(pol, "memory")
                                           else root.get_time())

    observers = record.observers() if record is not None else ()
    outcome = loop.run(seed, on_tick=on_tick, observers=observers, record_meshcat=record_meshcat)
    return outcome, trace


def contact_onset(trace: dict, threshold: float = CONTACT_THRESHOLD_N) -> float | None:
    for t, f in zip(trace.get("time", ()), trace.get("force", ()), strict=False):
        if f > threshold:
            return float(t)
    return None


def task_metric(task: str, outcome) -> dict:
    if task != "pouring":
        return {}
    info = outcome.info
    poured = info.get("poured_g")
    if poured is None:
        return {}
    out = {"poured_g": float(poured), "error_g": abs(float(poured) - POURING_TARGET_G)}
    # What missed the fixed cup (an aiming error: the stream did not follow the shifted cup),
    # apart from when the pour stopped (timing: poured_g - 40 g with nothing spilled).
    if info.get("spilled_g") is not None:
        out["spilled_g"] = float(info["spilled_g"])
    return out


# ------------------------------------------------------------------ worker side
_LOOPS: dict = {}
# A worker keeps the stations of its latest few (checkpoint, condition) pairs: one pool runs
# the trials of several checkpoints in turn (evaluate_plans), each needing its own station.
_MAX_LOOPS = 6


def _loop(scenario_yaml: str, checkpoint: str, policy_kw: dict, meshcat: bool):
    key = (scenario_yaml, checkpoint, json.dumps(policy_kw, sort_keys=True), meshcat)
    loop = _LOOPS.get(key)
    if loop is None:
        while len(_LOOPS) >= _MAX_LOOPS:
            _LOOPS.pop(next(iter(_LOOPS)))
        from mulsa_drake.episodes import start_meshcat, task_for
        from mulsa_drake.policy_system import FusionPolicySystem
        from mulsa_drake.station import build_station
        from mulsa_drake.tasks.common import EpisodeLoop

        sc = load_scenario(data=scenario_yaml)
        st = build_station(sc, meshcat=start_meshcat() if meshcat else None)
        loop = _LOOPS[key] = EpisodeLoop(st, FusionPolicySystem(checkpoint, st, **policy_kw), task_for(sc))
    return loop


def _run_one(scenario_yaml: str, checkpoint: str, policy_kw: dict, seed: int, out: str,
             video: bool, replay: bool) -> dict:
    from mulsa_drake.data.recorder import EpisodeRecorder, condition_of, episode_attrs

    loop = _loop(scenario_yaml, checkpoint, policy_kw, replay)
    sc = loop.station.scenario
    cond = condition_of(sc)
    tid = f"{cond}_s{seed:06d}"
    rec = EpisodeRecorder(loop) if video else None
    wall0 = time.perf_counter()
    outcome, trace = run_trial(loop, seed, record=rec, record_meshcat=replay)
    wall = time.perf_counter() - wall0
    files = []
    outp = Path(out)
    if replay:
        files.append(str(write_text_atomic(outp / "replays" / f"{tid}.html", loop.station.meshcat.StaticHtml())))
    if rec is not None:
        from mulsa_drake.data.inspect import render_episode_video
        from mulsa_drake.data.store import Dataset

        ds = Dataset.open(outp / "episodes")
        attrs = episode_attrs(sc, seed, outcome, "fusion_policy")
        attrs["checkpoint"] = checkpoint
        ds.write_episode(tid, rec.arrays(), json.loads(json.dumps(attrs, default=_jsonable)))
        files.append(str(render_episode_video(ds.episode(tid), outp / "videos" / f"{tid}.mp4")))
    trace["onset"] = contact_onset(trace)
    trace["end"] = float(outcome.sim_time)
    trace["success"] = bool(outcome.success)
    trace["reason"] = outcome.reason
    write_text_atomic(outp / "traces" / f"{tid}.json", json.dumps(trace))
    res = TrialResult(cond, seed, bool(outcome.success), outcome.reason, round(wall, 3),
                      round(float(outcome.sim_time), 3), task_metric(sc.task, outcome), files)
    return asdict(res)


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


# ------------------------------------------------------------------ parent side
@dataclass
class EvaluationPlan:
    """One checkpoint's trials, validated and ready to run (:func:`plan_evaluation`)."""

    checkpoint: str  # the resolved checkpoint file
    meta: dict
    task: str
    method: str
    conditions: list
    jobs: list  # (condition, seed, record a video, record a replay), in submission order
    # condition -> the trial scenario as YAML (what a worker rebuilds): with only the sensors
    # the policy reads (lean_scenario); media_scenario_yaml: every sensor, for media trials.
    scenario_yaml: dict
    media_scenario_yaml: dict
    policy_kw: dict
    out: Path


def plan_evaluation(checkpoint, base: Scenario, conditions: list[str], trials_per_condition: int, out, *,
                    seed_offset: int = EVAL_SEED_OFFSET, videos: int = 0, replays: int = 0,
                    use_cache: bool = True, alignment: str = "auto", lean: bool = True) -> EvaluationPlan:
    """Checks the input (bad values raise :class:`EvaluationError` before any worker starts),
    creates ``out`` and lists the trials (see the module docstring). ``lean``: trials without
    media run only the sensors the policy reads (:func:`lean_scenario`)."""
    from mulsa_drake.learning.checkpoint import load_checkpoint, read_meta
    from mulsa_drake.policy_system import resolve_alignment, resolve_checkpoint_path

    if trials_per_condition < 1:
        raise EvaluationError(f"trials per condition must be >= 1, got {trials_per_condition}")
    if not conditions:
        raise EvaluationError("no conditions to evaluate")
    if videos < 0 or replays < 0:
        raise EvaluationError("--videos and --replays must be >= 0")
    check_task_supported(base.task)
    ck = resolve_checkpoint_path(checkpoint)
    meta = read_meta(ck)
    if meta.get("task") != base.task:
        raise EvaluationError(f"checkpoint {str(checkpoint)!r} is a {meta.get('task')!r} policy, "
                              f"not {base.task!r}")
    if meta.get("window_config") is None:
        raise EvaluationError(f"checkpoint {str(checkpoint)!r} has no window_config")
    try:
        alignment = resolve_alignment(alignment, base.task, meta["model_config"]["modalities"])
    except ValueError as e:
        raise EvaluationError(str(e)) from None
    scenarios = {c: scenario_for(base, c) for c in conditions}
    mods = meta["model_config"]["modalities"]
    src = meta.get("camera_source_wh")
    if src is not None and "v" in mods:
        # The camera renders the frames the policy learned on (a frame rendered small and one
        # rendered large, then both resized to the model's input, differ in their aliasing).
        for sc in scenarios.values():
            sc.camera.width, sc.camera.height = int(src[0]), int(src[1])
    dt = meta.get("plant_time_step")
    if dt is not None:
        # The trials run the physics the demonstrations were recorded with.
        for sc in scenarios.values():
            sc.plant.time_step = float(dt)
    # Build one policy here first: a bad checkpoint / station pairing fails before any worker.
    load_checkpoint(ck)
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    if videos:
        from mulsa_drake.data.store import Dataset

        Dataset.create_or_open(outp / "episodes", base.task, {"created_by": "mulsa evaluate"})
    jobs = []  # round robin over conditions: media go to the first trials of each condition
    for i in range(trials_per_condition):
        for c in conditions:
            n = len(jobs)
            jobs.append((c, seed_offset + i, n < videos, n < replays))
    return EvaluationPlan(checkpoint=str(ck), meta=meta, task=base.task, method=method_label(meta),
                          conditions=list(conditions), jobs=jobs,
                          scenario_yaml={c: dump_scenario(lean_scenario(sc, mods) if lean else sc)
                                         for c, sc in scenarios.items()},
                          media_scenario_yaml={c: dump_scenario(sc) for c, sc in scenarios.items()},
                          policy_kw={"use_cache": use_cache, "alignment": alignment}, out=outp)


class PlanTrials(JobSource):
    """The trials of several checkpoints' plans as jobs for :func:`mulsa_drake.parallel.run_jobs`
    (what :func:`evaluate_plans` runs; ``mulsa reproduce`` adds each method's plan as soon as
    its training is done). The trials are offered plan by plan, in the order the plans were
    added; a plan's files are written as soon as its last trial is in (``on_report`` is then
    called with its report). A plan's ``wall_time`` is the time from its first trial's start
    to its last one's end. Without ``closed``, the source also waits for :meth:`add` and
    :meth:`close`."""

    def __init__(self, plans: list[EvaluationPlan] = (), *, progress: bool = True,
                 on_report: Callable[[EvaluationReport], Any] | None = None, desc: str = "trials",
                 name: str = "evaluate", closed: bool = True):
        from tqdm import tqdm

        self.name, self.on_report, self.closed = name, on_report, closed
        self.plans: list[EvaluationPlan] = []
        self.results: list[list[TrialResult]] = []
        self.reports: list[EvaluationReport | None] = []
        self._queue: list[tuple[int, tuple]] = []
        self._t_start: dict[int, float] = {}
        self._bar = tqdm(total=0, desc=desc, unit="trial", disable=not progress, dynamic_ncols=True)
        for plan in plans:
            self.add(plan)

    def add(self, plan: EvaluationPlan) -> None:
        """Queues ``plan``'s trials after those added before."""
        k = len(self.plans)
        self.plans.append(plan)
        self.results.append([])
        self.reports.append(None)
        self._queue += [(k, job) for job in plan.jobs]
        self._bar.total += len(plan.jobs)
        self._bar.refresh()

    def close(self) -> None:
        """No plan comes after those added."""
        self.closed = True

    def next_job(self):
        if not self._queue:
            return None
        k, (c, seed, v, r) = self._queue.pop(0)
        plan = self.plans[k]
        self._t_start.setdefault(k, time.perf_counter())
        return _run_one, ((plan.media_scenario_yaml if v or r else plan.scenario_yaml)[c], plan.checkpoint,
                          plan.policy_kw, seed, str(plan.out), v, r), k

    def on_result(self, k: int, result: dict) -> None:
        self.results[k].append(TrialResult(**result))
        self._bar.update(1)
        ok = sum(r.success for rs in self.results for r in rs)
        self._bar.set_postfix_str(f"success {ok}/{sum(len(rs) for rs in self.results)}")
        if len(self.results[k]) == len(self.plans[k].jobs):
            self.reports[k] = _finish(self.plans[k], self.results[k], time.perf_counter() - self._t_start[k])
            if self.on_report is not None:
                self.on_report(self.reports[k])

    @property
    def finished(self) -> bool:
        return self.closed and all(r is not None or not p.jobs for r, p in zip(self.reports, self.plans, strict=True))

    def on_finish(self) -> None:
        self._bar.close()


def evaluate_plans(plans: list[EvaluationPlan], *, workers: int | None = None, progress: bool = True,
                   on_report: Callable[[EvaluationReport], Any] | None = None,
                   desc: str = "trials") -> list[EvaluationReport]:
    """Runs the plans' trials in one pool of worker processes and writes each plan's files as
    soon as its last trial is in (:class:`PlanTrials`; ``on_report`` is then called with its
    report).

    The trials are queued plan by plan, so the pool starts once and a worker moves on to the
    next checkpoint while the previous one's last trials finish (no idle core at each
    checkpoint's end)."""
    n = sum(len(p.jobs) for p in plans)
    if not n:
        return []
    src = PlanTrials(plans, progress=progress, on_report=on_report, desc=desc)
    run_jobs([src], max(1, min(workers or os.cpu_count() or 1, n)))
    return src.reports


def _finish(plan: EvaluationPlan, results: list[TrialResult], wall_time: float) -> EvaluationReport:
    order = {c: i for i, c in enumerate(plan.conditions)}
    results = sorted(results, key=lambda r: (order[r.condition], r.seed))
    report = EvaluationReport(out=str(plan.out), task=plan.task, method=plan.method, trials=results,
                              wall_time=wall_time, alignment=plan.policy_kw["alignment"])
    report.table = format_table(plan.task, plan.method, results, plan.conditions)
    report.files = write_results(plan.out, report, plan.meta)
    return report


def evaluate(checkpoint, base: Scenario, conditions: list[str], trials_per_condition: int, out, *,
             workers: int | None = None, seed_offset: int = EVAL_SEED_OFFSET, videos: int = 0,
             replays: int = 0, progress: bool = True, use_cache: bool = True,
             alignment: str = "auto") -> EvaluationReport:
    """Runs the evaluation and writes its files (see the module docstring)."""
    plan = plan_evaluation(checkpoint, base, conditions, trials_per_condition, out, seed_offset=seed_offset,
                           videos=videos, replays=replays, use_cache=use_cache, alignment=alignment)
    return evaluate_plans([plan], workers=workers, progress=progress)[0]


def write_results(outp: Path, report: EvaluationReport, meta: dict) -> list[str]:
    rows = [asdict(r) for r in report.trials]
    files = []
    fields = ["condition", "seed", "success", "reason", "duration", "sim_time"]
    extra = sorted({k for r in rows for k in r["metric"]})
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(fields + extra)
    for r in rows:
        w.writerow([r[k] for k in fields] + [r["metric"].get(k, "") for k in extra])
    files.append(write_text_atomic(outp / "trials.csv", buf.getvalue()))
    summary = {"task": report.task, "method": report.method, "checkpoint_config": meta["model_config"],
               "alignment": report.alignment, "trials": rows, "wall_time": report.wall_time}
    files.append(write_text_atomic(outp / "trials.json", json.dumps(summary, indent=1)))
    files.append(write_text_atomic(outp / "results.md", report.table))
    fig_trial = next((r for r in report.trials if r.success), report.trials[0] if report.trials else None)
    if fig_trial is not None:
        tr = json.loads((outp / "traces" / f"{fig_trial.trial_id}.json").read_text())
        files.append(plot_attention(tr, outp / f"fig5_{fig_trial.trial_id}.png",
                                    title=f"{report.method}: {fig_trial.condition} seed {fig_trial.seed} "
                                          f"({fig_trial.reason})"))
    return [str(f) for f in files]


def _rate_cell(rs: list[TrialResult]) -> str:
    if not rs:
        return "-"
    k, n = sum(r.success for r in rs), len(rs)
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]"


def format_table(task: str, method: str, results: list[TrialResult], conditions: list[str]) -> str:
    """Markdown tables in the paper's layout (see the module docstring)."""
    by = {c: [r for r in results if r.condition == c] for c in conditions}
    n_trials = {c: len(v) for c, v in by.items()}
    lines = []
    if task == "packing":
        bases = [b for b in conditions if b != "real_objects"]
        if bases:
            head = bases + ["average"]
            lines += ["Table 1: packing success rate (95 % Wilson interval), "
                      + ", ".join(f"{b} n={n_trials[b]}" for b in bases), "",
                      "| method | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|",
                      f"| {method} | " + " | ".join(_rate_cell(by[b]) for b in bases)
                      + f" | {_rate_cell([r for b in bases for r in by[b]])} |", ""]
        if "real_objects" in conditions:
            lines += [f"Table 2: real-object packing success rate (n={n_trials['real_objects']})", "",
                      "| method | success |", "|---|---|", f"| {method} | {_rate_cell(by['real_objects'])} |", ""]
    else:
        def cell(rs):
            e = [r.metric["error_g"] for r in rs if "error_g" in r.metric]
            return f"{np.mean(e):.2f} +- {np.std(e):.2f}" if e else "-"

        head = conditions + ["average"]
        lines += [f"Table 3: pouring mean |poured - {POURING_TARGET_G:g} g| (g), mean +- std", "",
                  "| method | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|",
                  f"| {method} | " + " | ".join(cell(by[c]) for c in conditions)
                  + f" | {cell(results)} |", ""]
    reasons = {}
    for r in results:
        reasons.setdefault(r.condition, {}).setdefault(r.reason, 0)
        reasons[r.condition][r.reason] += 1
    lines += ["Outcomes: " + "; ".join(f"{c}: " + ", ".join(f"{k} {v}" for k, v in d.items())
                                       for c, d in reasons.items()), ""]
    return "\n".join(lines)


def plot_attention(trace: dict, path, title: str = "") -> Path:
    """Fig. 5: aggregated attention per modality over time, contact onset and the end."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mulsa_drake.io import write_bytes_atomic

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    t = np.asarray(trace.get("attention_time") or [], float)
    att = np.asarray(trace.get("attention") or np.zeros((0, 3)), float).reshape(-1, 3)
    for i, (name, colour) in enumerate((("vision", "tab:blue"), ("audio", "tab:orange"), ("touch", "tab:green"))):
        if len(t):
            ax.plot(t, att[:, i], label=name, color=colour)
    if trace.get("onset") is not None:
        ax.axvline(trace["onset"], color="k", ls="--", lw=1, label=f"contact (> {CONTACT_THRESHOLD_N:g} N)")
    end = trace.get("end")
    if end is not None:
        ax.axvline(end, color="tab:red", ls=":", lw=1.2,
                   label="inserted" if trace.get("reason") == "inserted" else f"end ({trace.get('reason')})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("attention score")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def default_conditions(task: str) -> list[str]:
    return list(TABLE1_BASES) if task == "packing" else ["mass_60", "mass_100"]


__all__ = ["evaluate", "run_trial", "wilson_interval", "format_table", "plot_attention", "EvaluationError",
           "TrialResult", "EvaluationReport", "EVAL_SEED_OFFSET"]
