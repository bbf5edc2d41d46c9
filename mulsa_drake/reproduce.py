"""The whole study in one call: demonstrations -> every method trained -> closed-loop
evaluation -> one report with our tables next to the paper's (``mulsa reproduce``).

``reproduce(["packing", "pouring"], "quick", "results/")`` runs, per task, in ``out``:

* ``data/<task>/`` (and ``data/real_objects/`` for Table 2): scripted-expert demonstrations
  (:func:`mulsa_drake.data.collect.collect`, the paper's 10 per packing base, 10 for pouring
  over both initial masses; ``quick``: 20 for pouring);
* ``runs/<task>/<method>/``: one behaviour-cloning run per method
  (:func:`mulsa_drake.learning.train.train`): MulSA V+A+T, V, V+A, V+T, A+T (packing only:
  the paper's Table 3 has no A+T row), Direct Concat, Du et al.;
* ``eval/<task>/<method>/``: closed-loop trials of each run's best checkpoint
  (:func:`mulsa_drake.evaluation.evaluate`; seeds disjoint from the demonstrations; pouring
  test trials with the fixed cup shifted);
* ``report.md``, ``report.json`` and ``figures/``: Table 1 / 2 / 3 with the paper's numbers
  beside ours (95 % Wilson intervals for success rates), the qualitative findings the
  paper reports checked against our numbers, bar charts, and Fig. 5 (attention per
  modality over a MulSA trial).

Presets (:data:`PRESETS`): ``quick`` (this 2-core CPU machine, well under an hour: small
conv encoders on 64 x 48 frames, few epochs, 20 pouring demonstrations, 3 trials per
packing base and 2 per initial mass, no Table 2), ``cpu``
(about 5.5 h here: the quick models, 20 packing demonstrations per base, 3 training seeds
per method, 10 trials, Table 2) and ``paper`` (the paper's model and training on a GPU, 10
trials). The report says which preset made it. ``train_seeds`` > 1 trains each method that
many times (seeds 0, 1, ...), evaluates every run on the same trials and pools them in the
tables, beside each seed's own number.

One pool of worker processes runs every stage of every task
(:func:`mulsa_drake.parallel.run_jobs`): each stage's jobs come first, and the later stages'
ready jobs (the next task's demonstrations, the trials of a method already trained) fill the
cores it leaves idle. The demonstrations' training views (frames at the methods' sizes) are
written as they are recorded, so the training processes do not decode the datasets.

Interrupted runs resume: the datasets resume episode by episode, training from its
``last`` checkpoint, and evaluations that finished are kept (``eval/.../trials.json``).
The preset is stored in ``reproduce.json``; resuming with another preset is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mulsa_drake import geometry as g
from mulsa_drake.config import PLACEMENT_JITTER_MAX, ConfigError, PlantParams, Scenario
from mulsa_drake.io import write_bytes_atomic, write_text_atomic
from mulsa_drake.parallel import JobSource, run_jobs

TASKS = ("packing", "pouring")

#: method key -> (model method, modalities), the paper's seven rows.
METHODS: dict[str, tuple[str, str]] = {
    "mulsa_vat": ("mulsa", "vat"),
    "mulsa_v": ("mulsa", "v"),
    "mulsa_va": ("mulsa", "va"),
    "mulsa_vt": ("mulsa", "vt"),
    "mulsa_at": ("mulsa", "at"),
    "direct_concat": ("direct_concat", "vat"),
    "du_lstm": ("du_lstm", "vat"),
}
LABELS = {"mulsa_vat": "MulSA (V+A+T)", "mulsa_v": "MulSA (V)", "mulsa_va": "MulSA (V+A)",
          "mulsa_vt": "MulSA (V+T)", "mulsa_at": "MulSA (A+T)", "direct_concat": "Direct Concat",
          "du_lstm": "Du et al."}
#: Rows of each table, in the paper's order.
TABLE_METHODS = {
    "packing": ("direct_concat", "du_lstm", "mulsa_v", "mulsa_va", "mulsa_vt", "mulsa_at", "mulsa_vat"),
    "pouring": ("direct_concat", "du_lstm", "mulsa_v", "mulsa_va", "mulsa_vt", "mulsa_vat"),
    "real_objects": ("direct_concat", "du_lstm", "mulsa_vat"),
}
POURING_MASSES = ("mass_60", "mass_100")

# The paper's numbers (FACTS.md): Table 1 per base, Table 2, Table 3 mean (std) per mass.
PAPER_TABLE1 = {
    "direct_concat": (0.90, 0.50, 0.00, 1.00), "du_lstm": (0.50, 0.30, 0.50, 0.60),
    "mulsa_v": (0.00, 0.00, 0.00, 1.00), "mulsa_va": (0.80, 1.00, 0.10, 0.50),
    "mulsa_vt": (0.00, 1.00, 1.00, 1.00), "mulsa_at": (0.20, 1.00, 1.00, 1.00),
    "mulsa_vat": (1.00, 1.00, 1.00, 1.00),
}
PAPER_TABLE2 = {"direct_concat": 0.60, "du_lstm": 0.30, "mulsa_vat": 0.80}
PAPER_TABLE3 = {  # (60 g mean, std), (100 g mean, std), average
    "direct_concat": ((2.24, 1.34), (2.69, 1.85), 2.46), "du_lstm": ((7.35, 3.59), (2.70, 2.19), 5.02),
    "mulsa_v": ((20.87, None), (60.87, None), 40.87), "mulsa_va": ((8.89, 0.96), (21.51, 6.33), 15.20),
    "mulsa_vt": ((2.81, 1.30), (8.35, 1.14), 5.58), "mulsa_vat": ((1.06, 0.83), (1.76, 1.16), 1.41),
}


class ReproduceError(ValueError):
    """Bad reproduce input (unknown task / preset / method, a run folder of another preset)."""


@dataclass
class ReproducePreset:
    """What one reproduction runs. ``train`` holds :func:`make_train_config` overrides."""

    name: str
    description: str
    packing_demos_per_base: int = 10
    pouring_demos: int = 10
    real_objects: bool = True  # Table 2: real-object demos, its three methods, evaluation
    packing_trials_per_base: int = 10
    pouring_trials_per_mass: int = 10
    train_quick: bool = False  # start from make_train_config's quick config
    train: dict = field(default_factory=dict)
    packing_time_limit: float | None = None  # s; evaluation trials only (None: the scenario's)
    # Packing trials: "auto" (the paper's protocol: the scripted visual alignment for A+T only)
    # or "scripted" (every method aligns with it first, then its learned policy takes over).
    packing_alignment: str = "auto"
    # Pouring trials: "auto" (the paper's protocol: each policy aims and tilts by itself) or
    # "scripted" (the expert's aiming rule moves x all trial long; the learned policy tilts).
    pouring_alignment: str = "auto"
    # Pouring demonstrations: the fixed cup re-placed within +- this many m along x per
    # demonstration (PouringParams.placement_jitter; the test trials' shift is separate).
    pouring_placement_jitter: float = 0.0
    pouring_time_limit: float | None = None
    # (W, H) px the camera renders in demonstrations and trials (None: the scenario's).
    camera_wh: tuple[int, int] | None = None
    # s, the plant's discrete time step in demonstrations and trials (None: the scenario's).
    plant_time_step: float | None = None
    # Training runs per method, seeds train.seed + 0, 1, ...: each is evaluated on the same
    # trial seeds and the tables pool their trials, so that a method's numbers are not one
    # training run's draw (session 14: one retraining moved a method by up to 0.31). Runs of
    # seed index k >= 1 live in runs/<task>/<method>_seed<k> (eval/ likewise).
    train_seeds: int = 1
    videos: int = 1  # sensor videos of the first trials of MulSA (V+A+T)
    replays: int = 1  # Meshcat HTML replays of the first trials of MulSA (V+A+T)
    # Smoke-test knobs (the tests' toy budget): cut demonstrations short and keep them even
    # though the expert did not finish.
    demo_time_limit: float | None = None
    keep_failed: bool = False

    def __post_init__(self) -> None:
        if self.packing_alignment not in ("auto", "scripted"):
            raise ReproduceError(f"packing_alignment must be 'auto' or 'scripted', got {self.packing_alignment!r}")
        if self.pouring_alignment not in ("auto", "scripted"):
            raise ReproduceError(f"pouring_alignment must be 'auto' or 'scripted', got {self.pouring_alignment!r}")
        wh = self.camera_wh
        if wh is not None and not (len(wh) == 2 and all(isinstance(v, int) and 16 <= v <= 4096 for v in wh)):
            raise ReproduceError(f"camera_wh must be None or two whole numbers of pixels in [16, 4096], got {wh!r}")
        if wh is not None:
            self.camera_wh = (int(wh[0]), int(wh[1]))
        if self.plant_time_step is not None:
            try:
                PlantParams(time_step=self.plant_time_step).validate()
            except ConfigError as e:
                raise ReproduceError(f"preset plant_time_step: {e}") from None
        if not (isinstance(self.train_seeds, int) and not isinstance(self.train_seeds, bool)
                and 1 <= self.train_seeds <= 100):
            raise ReproduceError(f"train_seeds must be a whole number in [1, 100], got {self.train_seeds!r}")
        j = self.pouring_placement_jitter
        if not (isinstance(j, (int, float)) and 0.0 <= j <= PLACEMENT_JITTER_MAX):
            raise ReproduceError(f"pouring_placement_jitter must be in [0, {PLACEMENT_JITTER_MAX:g}] m, got {j!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_QUICK_TRAIN = dict(encoder="small_cnn", epochs=8, lr=1e-3, early_stopping_patience=None, val_fraction=0.1,
                    num_threads=2, coord_conv=True)  # the quick and cpu presets' training
PRESETS: dict[str, ReproducePreset] = {
    "quick": ReproducePreset(
        name="quick",
        description=("reduced settings for a 2-core CPU: small 4-layer conv encoders instead of "
                     "ResNet-18, the camera rendered at 160 x 120 and resized to 64 x 48 frames (no crop "
                     "jitter), tactile 70 x 52 cropped to "
                     "64 x 48, D = 64, MLP (256, 256), 8 epochs, 20 pouring demonstrations (10 per "
                     "initial mass; the paper has 5), 3 closed-loop trials per packing base and 2 per "
                     "initial mass, packing trials aligned by the scripted visual alignment, the fixed "
                     "cup re-placed within +-20 mm between pouring demonstrations, no Table 2"),
        # 3 trials per base (12 per method) and 2 per initial mass (4): with 4 and 3 the study
        # took 44.5 and 45.3 min (runs 24 and 30), no margin for a machine 10 % slower (session
        # 18). A trial's seed fixes it, so these are the first 3 and 2 of those runs' trials:
        # on run 30's own trials they give the same findings, every packing average within
        # 0.08, and pouring errors within 0.6 g but for V (27.3 -> 39.3 g) and V+A+T (7.3 ->
        # 10.5 g); run 32 took 42.3 min, run 34 (session 19) 41.2 min. Within a method and base
        # the trials mostly agree (run 30: 25 of 28 bases all-or-nothing); a base's 95 % Wilson
        # interval at 3 of 3 is [0.44, 1.00]: the findings compare averages over bases or pairs
        # of bases.
        real_objects=False, packing_trials_per_base=3, pouring_trials_per_mass=2, train_quick=True,
        # With 5 pouring demonstrations per initial mass the small policies stopped 6-8 g short
        # at 60 g or never poured (V+A+T 17.9 g error at 60 g); with 10 per mass, 2.8 g.
        pouring_demos=20,
        train=dict(_QUICK_TRAIN), packing_time_limit=30.0, videos=1, replays=1,
        # The policies see 64 x 48 frames: rendered at 160 x 120 (2.5 px per frame pixel) the
        # camera costs 11 ms a frame instead of 18 (in an episode, software GL), ~9 % of a trial.
        camera_wh=(160, 120),
        # The plant keeps the scenario's 2 ms step (plant_time_step None). At 3 ms the experts
        # still succeed and a demonstration costs 10-15 % less CPU, but the held peg turns in
        # the grasp by SAP's regularised creep, which grows with the step, and that turn is
        # the flat bumps' touch cue: in run 20 (3 ms) V+A+T and A+T passed the back flat bump
        # 1 of 4 times (run 18, 2 ms: 4 and 5 of 5). One run each, but physics comes first
        # (session 14). At 4 ms the peg or cup slips out of the grasp at once.
        # The small policies' learned alignment ends 7-13 mm (median) off the pocket and decides
        # trials by their start; aligned by the heuristic (the paper's A+T protocol) the
        # methods are compared where the paper's findings lie, at the contact (docs/reproduce.md,
        # session 11).
        packing_alignment="scripted",
        # With the fixed cup in exactly one place in all 20 demonstrations the small policies
        # learned its absolute position: on a test cup shifted +9.5 mm they stopped where the
        # training cup was and 5-8 g missed it at 60 g (session 12). People re-place the cup
        # after emptying it. +-10 mm failed at the edge of its range (run 16); +-15 mm left the
        # test shifts near 10 mm thinly covered (run 24: V+A+T 13.5 g missed the cup shifted
        # +10.1 mm); +-20 mm covers every 5-15 mm shift (run 25, session 16; run 33, session 19:
        # no bead missed the cup in any trial), and since session 18 the time allows it.
        pouring_placement_jitter=0.02),
    "cpu": ReproducePreset(
        name="cpu",
        description=("the quick study with solid statistics (about 5.5 h on 2 cores): the quick preset's "
                     "models, frames and protocols, 20 demonstrations per packing base (the paper has 10), "
                     "3 training runs per method (seeds 0-2, their trials "
                     "pooled), 10 closed-loop trials per packing base and per initial mass and per run, "
                     "the fixed cup re-placed within +-20 mm between pouring demonstrations, Table 2"),
        # One training run per method decides the quick preset's ranking more than the
        # modalities do (session 14: up to 0.31 between two runs of one method); three runs
        # of quick packing, pooled, moved the methods by 0.03-0.19 (std over seeds, run 26,
        # session 16). Larger frames and encoders (128 x 96, D = 128, 20 epochs) did not
        # help (session 9), so the cpu preset spends its hours on seeds and trials.
        # With 10 demonstrations per base the decision at the flat bumps (one tick of ~180 per
        # demonstration) is fitted to the episode, not to the touch cue: V+A+T passed back flat
        # 0 of 12 times over three runs (run 26). With 20 per base (run 28, three runs each)
        # V+A+T passed it 11 of 12 times and averaged 0.85 (0.65), V+A 0.85 (0.77).
        # Time from runs 24-29's stages: packing ~2.6 h (790 s demonstrations, 3 x ~900 s
        # training, 7.5 x 760 s evaluation), pouring ~1.7 h, Table 2 ~0.2 h.
        packing_demos_per_base=20,
        real_objects=True, packing_trials_per_base=10, pouring_trials_per_mass=10, train_quick=True,
        pouring_demos=20, train=dict(_QUICK_TRAIN), packing_time_limit=30.0, videos=2, replays=2,
        camera_wh=(160, 120), packing_alignment="scripted", pouring_placement_jitter=0.02, train_seeds=3),
    "paper": ReproducePreset(
        name="paper",
        description=("the paper's configuration (for a GPU): one ResNet-18 per modality, 140 x 105 -> "
                     "128 x 96 frames, D = 256, 8 heads, MLP (1024, 1024), 60 epochs with early stopping, "
                     "10 demonstrations per condition, 10 trials per condition, Table 2"),
        train_quick=False, train=dict(class_weighting=True), videos=4, replays=4),
}


@dataclass
class MethodResult:
    task: str  # packing | pouring | real_objects
    method: str
    trials: list = field(default_factory=list)  # TrialResult dicts (+ "train_seed", pooled over seeds)
    train: dict = field(default_factory=dict)  # best epoch, accuracy, epochs, wall s (the first seed's)
    eval_dir: str = ""
    wall_time: float = 0.0
    # one entry per training seed: {"train_seed", "train", "eval_dir", "wall_time"}
    seeds: list = field(default_factory=list)


@dataclass
class ReproduceReport:
    out: str
    preset: str
    results: list = field(default_factory=list)  # MethodResult
    findings: list = field(default_factory=list)  # (text, holds: bool | None, evidence)
    stage_times: dict = field(default_factory=dict)  # stage -> s from its first job's start to its end
    stage_spans: dict = field(default_factory=dict)  # stage -> (start, end), s from the study's start
    wall_time: float = 0.0
    report_path: str = ""


# ------------------------------------------------------------------ helpers
def resolve_preset(preset: str | ReproducePreset) -> ReproducePreset:
    if isinstance(preset, ReproducePreset):
        return preset
    if preset not in PRESETS:
        raise ReproduceError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    return PRESETS[preset]


def resolve_tasks(task: str | list[str]) -> list[str]:
    tasks = list(TASKS) if task == "all" else [task] if isinstance(task, str) else list(task)
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        raise ReproduceError(f"unknown task {bad[0] if bad else task!r}; allowed: packing, pouring, all")
    return tasks


def methods_for(task: str, methods: list[str] | None) -> list[str]:
    rows = list(TABLE_METHODS[task])
    if methods is None:
        return rows
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ReproduceError(f"unknown method {bad[0]!r}; allowed: {', '.join(METHODS)}")
    return [m for m in rows if m in methods]


def train_seed(preset: ReproducePreset, k: int) -> int:
    """The training seed of a method's run of seed index ``k``: ``preset.train``'s seed + k."""
    return int(preset.train.get("seed", 0)) + k


def _seed_label(preset: ReproducePreset, k: int) -> str:
    return f" (training seed {train_seed(preset, k)})" if preset.train_seeds > 1 else ""


def seed_key(method: str, k: int) -> str:
    """The folder name of ``method``'s training run of seed index ``k`` (0: the method's name)."""
    return method if k == 0 else f"{method}_seed{k}"


def _stored_preset_check(out: Path, preset: ReproducePreset, overwrite: bool) -> None:
    """Refuse a results folder made with other settings. The ``description`` is prose (a
    reworded one, e.g. a new time estimate, must not strand a half-finished study), so only
    the settings are compared."""
    marker = out / "reproduce.json"
    want = json.loads(json.dumps(preset.to_dict()))
    if marker.is_file() and not overwrite:
        have = json.loads(marker.read_text()).get("preset") or {}
        settings = (set(have) | set(want)) - {"description"}
        diff = sorted(k for k in settings if have.get(k) != want.get(k))
        if diff:
            raise ReproduceError(f"{out} holds a reproduction with another preset (fields {diff} differ); "
                                 "use another --out or --overwrite")
    write_text_atomic(marker, json.dumps({"preset": want}, indent=1))


def _conditions(task: str) -> list[str]:
    if task == "packing":
        return list(g.PRINTED_BASES)
    if task == "real_objects":
        return ["real_objects"]
    return list(POURING_MASSES)


def _scenario(task: str, base: Scenario | None, preset: ReproducePreset) -> Scenario:
    import copy

    sc = copy.deepcopy(base) if base is not None else Scenario()
    sc.task = "pouring" if task == "pouring" else "packing"
    if preset.camera_wh is not None:
        sc.camera.width, sc.camera.height = preset.camera_wh
    if preset.plant_time_step is not None:
        sc.plant.time_step = float(preset.plant_time_step)
    return sc


def _eval_scenario(task: str, base: Scenario | None, preset: ReproducePreset) -> Scenario:
    """Evaluation scenario: the preset's time limits (pouring test trials, with the fixed
    cup shifted, are set by :func:`mulsa_drake.evaluation.scenario_for`)."""
    sc = _scenario(task, base, preset)
    if sc.task == "pouring":
        if preset.pouring_time_limit is not None:
            sc.pouring.time_limit = preset.pouring_time_limit
    elif preset.packing_time_limit is not None:
        sc.packing.time_limit = preset.packing_time_limit
    return sc.validate()


def demo_scenario(task: str, base: Scenario | None, preset: ReproducePreset) -> Scenario:
    """The demonstrations' scenario: the preset's time limit (smoke tests only) and, for
    pouring, its re-placement of the fixed cup between demonstrations."""
    sc = _scenario(task, base, preset)
    if preset.demo_time_limit is not None:
        (sc.pouring if sc.task == "pouring" else sc.packing).time_limit = preset.demo_time_limit
    if sc.task == "pouring":
        sc.pouring.placement_jitter = preset.pouring_placement_jitter
    return sc.validate()


# ------------------------------------------------------------------ stages
def collection_source(task: str, methods: list[str], out: Path, preset: ReproducePreset, base: Scenario | None,
                      progress, log):
    """The task's demonstrations (``data/<task>``) as a job source, logging when they are in."""
    from mulsa_drake.data.collect import Collection

    path = out / "data" / task
    n = preset.pouring_demos if task == "pouring" else preset.packing_demos_per_base
    conds = _conditions(task)
    per_cond = n if task != "pouring" else max(1, math.ceil(n / len(conds)))

    def done(rep) -> None:
        log(f"[{task}] demonstrations: {sum(rep.successes.values())} in {path} "
            f"({rep.new_episodes} new, expert success {rep.success_rate:.2f}, {rep.wall_time:.0f} s)")

    # Each demonstration's training view at the sizes the methods train on, written by the
    # worker that recorded it, so that no training process decodes and resizes the dataset.
    views = []
    for m in methods:
        w = _train_config(m, task, preset, False).window
        if (w.camera_resize_wh, w.tactile_resize_wh) not in views:
            views.append((w.camera_resize_wh, w.tactile_resize_wh))
    return Collection(demo_scenario(task, base, preset), conds, per_cond, path, progress=progress,
                      keep_failed=preset.keep_failed, training_views=views, name=f"{task}.collect", on_done=done)


def _train_config(method: str, task: str, preset: ReproducePreset, progress: bool, k: int = 0):
    from mulsa_drake.learning.train import make_train_config

    kind, mods = METHODS[method]
    kw = dict(preset.train)
    kw.setdefault("progress", progress)
    kw["seed"] = train_seed(preset, k)
    return make_train_config(kind, mods, quick=preset.train_quick, task="pouring" if task == "pouring" else "packing",
                             **kw)


def _finished(run: Path, epochs: int) -> dict | None:
    """The training state of a run that has finished (all epochs or stopped early), else None."""
    from mulsa_drake.learning.checkpoint import read_meta

    if not (run / "last.json").is_file() or not (run / "best.json").is_file():
        return None
    st = read_meta(run / "last").get("train_state") or {}
    if st.get("stopped_early") or int(st.get("epoch", 0)) >= epochs:
        return st
    return None


def train_stage(task: str, method: str, data: Path, out: Path, preset: ReproducePreset, progress, log,
                episodes_cache: dict, k: int = 0) -> dict:
    """Trains ``method``'s run of seed index ``k`` (``runs/<task>/<seed_key>``), or reads back
    the one that finished earlier."""
    from mulsa_drake.data.training import load_training_episodes
    from mulsa_drake.learning.train import train

    cfg = _train_config(method, task, preset, progress, k)
    run = out / "runs" / task / seed_key(method, k)
    name = LABELS[method] + _seed_label(preset, k)
    done = _finished(run, cfg.epochs)
    if done is not None:
        log(f"[{task}] {name}: trained earlier (best epoch {done.get('best_epoch')})")
        return {"best_epoch": done.get("best_epoch"), "best_metric": done.get("best_metric"),
                "epochs": done.get("epoch"), "wall_s": None, "run": str(run), "train_seed": cfg.seed}
    key = (str(data), cfg.window.camera_resize_wh, cfg.window.tactile_resize_wh)
    if key not in episodes_cache:
        episodes_cache.clear()  # one dataset in memory at a time
        episodes_cache[key] = load_training_episodes(data, camera_wh=cfg.window.camera_resize_wh,
                                                     tactile_wh=cfg.window.tactile_resize_wh,
                                                     include_failed=preset.keep_failed)
    t0 = time.perf_counter()
    res = train(cfg, episodes_cache[key], run, resume=True)
    wall = time.perf_counter() - t0
    log(f"[{task}] {name}: trained {res.epochs_run} epochs in {wall:.0f} s, best "
        f"{'validation' if cfg.val_fraction else 'train'} accuracy {res.best_metric:.3f} (epoch {res.best_epoch})")
    return {"best_epoch": res.best_epoch, "best_metric": res.best_metric, "epochs": res.epochs_run,
            "wall_s": round(wall, 1), "run": str(run), "train_seed": cfg.seed}


_WORKER_EPISODES: dict = {}


def _train_worker(task: str, method: str, data: str, out: str, preset: ReproducePreset, k: int) -> dict:
    one_thread = dataclasses.replace(preset, train={**preset.train, "num_threads": 1})
    return train_stage(task, method, Path(data), Path(out), one_thread, False, lambda m: None, _WORKER_EPISODES, k)


def longest_first(methods: list[str]) -> list[str]:
    """``methods`` in the order a pool should start them: the most encoders first (a run's
    time grows with its modalities: quick packing, run 14, V 70 s, pairs 132-136 s, three
    182-195 s), so that no core idles while the last long run finishes (ties: as given)."""
    return sorted(methods, key=lambda m: -len(METHODS[m][1]))


class TrainingRuns(JobSource):
    """Every method's training runs of one task (``preset.train_seeds`` each) as jobs, offered
    longest first (:func:`longest_first`) once ``collection`` has ended; each runs in a worker
    of one torch thread (small models use a core better that way than with more threads).
    Runs that finished earlier are read back, not re-run. ``done``: (method, seed index) ->
    the run's summary (best epoch and metric, epochs, wall s, run folder, train seed)."""

    def __init__(self, task: str, methods: list[str], collection, out: Path, preset: ReproducePreset, progress,
                 log):
        from tqdm import tqdm

        self.name, self.task, self.collection, self.out, self.preset, self.log = \
            f"{task}.train", task, collection, out, preset, log
        self.jobs = [(m, k) for m in longest_first(methods) for k in range(preset.train_seeds)]
        self.done: dict[tuple[str, int], dict] = {}
        self._queue: list | None = None
        self._inflight = 0
        self._bar = tqdm(total=len(self.jobs), desc=f"training ({task})", unit="run", disable=not progress,
                         dynamic_ncols=True)

    def _start(self) -> None:
        self._queue = []
        for m, k in self.jobs:
            run = self.out / "runs" / self.task / seed_key(m, k)
            st = _finished(run, _train_config(m, self.task, self.preset, False, k).epochs)
            if st is None:
                self._queue.append((m, k))
                continue
            self.done[(m, k)] = {"best_epoch": st.get("best_epoch"), "best_metric": st.get("best_metric"),
                                 "epochs": st.get("epoch"), "wall_s": None, "run": str(run),
                                 "train_seed": train_seed(self.preset, k)}
            self.log(f"[{self.task}] {LABELS[m]}{_seed_label(self.preset, k)}: trained earlier "
                     f"(best epoch {st.get('best_epoch')})")
            self._bar.update(1)

    def next_job(self):
        if not self.collection.ended:
            return None
        if self._queue is None:
            self._start()
        if not self._queue:
            return None
        m, k = self._queue.pop(0)
        self._inflight += 1
        return _train_worker, (self.task, m, str(self.collection.ds.root), str(self.out), self.preset, k), (m, k)

    def on_result(self, job, r: dict) -> None:
        m, k = job
        self._inflight -= 1
        self.done[job] = r
        self.log(f"[{self.task}] {LABELS[m]}{_seed_label(self.preset, k)}: " +
                 ("trained earlier" if r["wall_s"] is None else f"trained {r['epochs']} epochs in {r['wall_s']:.0f} s")
                 + f", best accuracy {r['best_metric']:.3f} (epoch {r['best_epoch']})")
        self._bar.update(1)

    @property
    def finished(self) -> bool:
        return self._queue is not None and not self._queue and not self._inflight

    def on_finish(self) -> None:
        self._bar.close()


class Evaluations(JobSource):
    """Every training run's closed-loop trials of one task as jobs: each run's best checkpoint
    is planned (:func:`mulsa_drake.evaluation.plan_evaluation`) as soon as ``training`` has it,
    every run on the same trial seeds, and its trials join one queue
    (:class:`mulsa_drake.evaluation.PlanTrials`). Evaluations that finished earlier are read
    back. :meth:`results` pools each method's seeds' trials, each marked with its
    ``train_seed``, with the training side from ``training``."""

    def __init__(self, task: str, methods: list[str], training: TrainingRuns, out: Path, preset: ReproducePreset,
                 base: Scenario | None, progress, log):
        from mulsa_drake.evaluation import PlanTrials

        self.name, self.task, self.methods, self.training, self.out, self.preset, self.base, self.log = \
            f"{task}.evaluate", task, methods, training, out, preset, base, log
        self.conds = _conditions(task)
        self.n = preset.pouring_trials_per_mass if task == "pouring" else preset.packing_trials_per_base
        self.jobs = [(m, k) for m in methods for k in range(preset.train_seeds)]
        self.out_of = {j: out / "eval" / task / seed_key(*j) for j in self.jobs}
        self.per_seed: dict[tuple[str, int], tuple[list, str, float]] = {}  # trials, eval dir, wall s
        self._planned: set = set()
        for j in self.jobs:
            done = self.out_of[j] / "trials.json"
            if done.is_file():
                stored = json.loads(done.read_text())
                trials = stored.get("trials", [])
                if len(trials) == self.n * len(self.conds) and {t["condition"] for t in trials} == set(self.conds):
                    log(f"[{task}] {self._name(j)}: evaluated earlier")
                    self.per_seed[j] = (trials, str(self.out_of[j]), stored.get("wall_time", 0.0))
                    self._planned.add(j)
        self._by_out: dict[str, tuple[str, int]] = {}
        self.trials = PlanTrials(progress=progress, on_report=self._reported, desc=f"trials ({task})",
                                 closed=False)

    def _name(self, j) -> str:
        return LABELS[j[0]] + _seed_label(self.preset, j[1])

    def _plan_trained(self) -> None:
        from mulsa_drake.evaluation import plan_evaluation

        for j in self.jobs:
            if j in self._planned or j not in self.training.done:
                continue
            m, k = j
            media = m == "mulsa_vat" and k == 0
            align = {"packing": self.preset.packing_alignment, "pouring": self.preset.pouring_alignment}.get(
                self.task, "auto")
            plan = plan_evaluation(self.out / "runs" / self.task / seed_key(m, k),
                                   _eval_scenario(self.task, self.base, self.preset), self.conds, self.n,
                                   self.out_of[j], videos=self.preset.videos if media else 0,
                                   replays=self.preset.replays if media else 0, alignment=align)
            self._by_out[str(plan.out)] = j
            self.trials.add(plan)
            self._planned.add(j)
        if len(self._planned) == len(self.jobs):
            self.trials.close()

    def _reported(self, rep) -> None:
        j = self._by_out[rep.out]
        self.log(f"[{self.task}] {self._name(j)}: {sum(r.success for r in rep.trials)}/{len(rep.trials)} "
                 f"successful trials (in {rep.wall_time:.0f} s)")
        self.per_seed[j] = ([dataclasses.asdict(r) for r in rep.trials], rep.out, rep.wall_time)

    def next_job(self):
        self._plan_trained()
        return self.trials.next_job()

    def on_result(self, tag, result) -> None:
        self.trials.on_result(tag, result)

    @property
    def finished(self) -> bool:
        return len(self.per_seed) == len(self.jobs)

    def on_finish(self) -> None:
        self.trials.on_finish()

    def results(self) -> dict[str, MethodResult]:
        results = {}
        for m in self.methods:
            seeds = []
            for k in range(self.preset.train_seeds):
                trials, eval_dir, wall = self.per_seed[(m, k)]
                seed = train_seed(self.preset, k)
                seeds.append({"train_seed": seed, "train": self.training.done.get((m, k), {}), "eval_dir": eval_dir,
                              "wall_time": wall, "trials": [{**t, "train_seed": seed} for t in trials]})
            results[m] = MethodResult(self.task, m, [t for s in seeds for t in s.pop("trials")],
                                      train=seeds[0]["train"], eval_dir=seeds[0]["eval_dir"],
                                      wall_time=sum(s["wall_time"] for s in seeds), seeds=seeds)
        return results


# ------------------------------------------------------------------ the study
def reproduce(task: str | list[str] = "all", preset: str | ReproducePreset = "quick", out: str | Path = "results",
              *, methods: list[str] | None = None, workers: int | None = None, base: Scenario | None = None,
              progress: bool = True, overwrite: bool = False,
              log: Callable[[str], Any] = print) -> ReproduceReport:
    """Runs the study (see the module docstring) and writes ``out/report.md``."""
    tasks = resolve_tasks(task)
    pr = resolve_preset(preset)
    if workers is not None and workers < 1:
        raise ReproduceError(f"workers must be >= 1, got {workers}")
    for t in tasks:
        methods_for(t, methods)  # validates names before any work
    outp = Path(out)
    if outp.exists() and not outp.is_dir():
        raise ReproduceError(f"--out {str(outp)!r} exists and is not a folder")
    outp.mkdir(parents=True, exist_ok=True)
    _stored_preset_check(outp, pr, overwrite)
    report = ReproduceReport(out=str(outp), preset=pr.name)
    t_all = time.perf_counter()
    groups = []
    for t in tasks:
        groups.append(t)
        if t == "packing" and pr.real_objects:
            groups.append("real_objects")
    # One pool runs every stage of every task: a stage's jobs go first, and the next stages'
    # ready jobs (the next task's demonstrations, the trials of a method already trained) fill
    # the cores it leaves idle while it waits on its last jobs.
    sources, evaluations = [], []
    for grp in groups:
        rows = methods_for("pouring" if grp == "pouring" else grp, methods)
        coll = collection_source(grp, rows, outp, pr, base, progress, log)
        training = TrainingRuns(grp, rows, coll, outp, pr, progress, log)
        evaluations.append(Evaluations(grp, rows, training, outp, pr, base, progress, log))
        sources += [coll, training, evaluations[-1]]
    spans = run_jobs(sources, workers or os.cpu_count() or 1)
    report.stage_spans = {k: spans[k] for k in (s.name for s in sources)}
    report.stage_times = {k: round(b - a, 1) for k, (a, b) in report.stage_spans.items()}
    for ev in evaluations:
        evaluated = ev.results()
        report.results += [evaluated[m] for m in ev.methods]
    report.wall_time = time.perf_counter() - t_all
    report.findings = check_findings(report.results)
    report.report_path = str(write_report(outp, pr, report))
    log(f"report: {report.report_path} ({report.wall_time / 60:.1f} min)")
    return report


# ------------------------------------------------------------------ numbers
def _by(results: list[MethodResult], task: str) -> dict[str, MethodResult]:
    return {r.method: r for r in results if r.task == task}


def success_rate(res: MethodResult, conditions=None) -> float:
    ts = [t for t in res.trials if conditions is None or t["condition"] in conditions]
    return float(np.mean([t["success"] for t in ts])) if ts else float("nan")


def pouring_errors(res: MethodResult, condition=None) -> np.ndarray:
    return np.array([t["metric"]["error_g"] for t in res.trials
                     if "error_g" in t.get("metric", {}) and (condition is None or t["condition"] == condition)])


def pouring_signed(res: MethodResult, condition=None) -> np.ndarray:
    """poured - 40 g per trial (g): > 0 poured too much."""
    from mulsa_drake.evaluation import POURING_TARGET_G

    return np.array([t["metric"]["poured_g"] - POURING_TARGET_G for t in res.trials
                     if "poured_g" in t.get("metric", {}) and (condition is None or t["condition"] == condition)])


def pouring_spilled(res: MethodResult, condition=None) -> np.ndarray:
    """Grams that missed the fixed cup per trial (trials recorded before it was kept: none)."""
    return np.array([t["metric"]["spilled_g"] for t in res.trials
                     if "spilled_g" in t.get("metric", {}) and (condition is None or t["condition"] == condition)])


def by_train_seed(res: MethodResult) -> dict[int, MethodResult]:
    """``res`` split by training seed (trials without a ``train_seed``: seed 0), in seed order."""
    out: dict[int, list] = {}
    for t in res.trials:
        out.setdefault(int(t.get("train_seed", 0)), []).append(t)
    return {k: MethodResult(res.task, res.method, v) for k, v in sorted(out.items())}


def _seed_table(results: list[MethodResult], task: str) -> list[str]:
    """Each training seed's own number (packing: average success; pouring: mean error, g)
    and their mean +- std over seeds, for results pooled over several training seeds."""
    by = _by(results, task)
    split = {m: by_train_seed(by[m]) for m in TABLE_METHODS[task] if m in by}
    seeds = sorted({k for v in split.values() for k in v})
    if len(seeds) < 2:
        return []
    what = "average success rate" if task == "packing" else "mean |poured - 40 g|, g"
    lines = [f"Per training seed ({task}, {what}): the spread is what one training run's draw can move a method by", "",
             "| method | " + " | ".join(f"seed {k}" for k in seeds) + " | mean +- std over seeds |",
             "|---" * (len(seeds) + 2) + "|"]
    for m, per in split.items():
        vals = [success_rate(per[k]) if task == "packing" else float(np.mean(pouring_errors(per[k])))
                if k in per else float("nan") for k in seeds]
        lines.append(f"| {LABELS[m]} | " + " | ".join(f"{v:.2f}" for v in vals)
                     + f" | {np.nanmean(vals):.2f} +- {np.nanstd(vals):.2f} |")
    return lines + [""]


def check_findings(results: list[MethodResult]) -> list[tuple[str, bool | None, str]]:
    """The paper's qualitative findings, each checked on our numbers: (finding, holds, evidence).
    ``holds`` is None when the methods it needs were not run."""
    out = []
    pk, po = _by(results, "packing"), _by(results, "pouring")
    hs, flat = ("hard_slanted", "soft_slanted"), ("back_flat", "left_flat")
    if "mulsa_vat" in pk and len(pk) > 1:
        avg = {m: success_rate(r) for m, r in pk.items()}
        best = max(avg.values())
        rival = max((m for m in avg if m != "mulsa_vat"), key=avg.get)
        out.append(("Packing: MulSA (V+A+T) has the best average success",
                    bool(avg["mulsa_vat"] >= best),
                    f"{_fmt_rates(avg)}; {_gap(pk['mulsa_vat'], pk[rival])}"))
    if "mulsa_vat" in po and len(po) > 1:
        err = {m: float(np.mean(pouring_errors(r))) for m, r in po.items()}
        rival = min((m for m in err if m != "mulsa_vat"), key=err.get)
        out.append(("Pouring: MulSA (V+A+T) has the lowest mean weight error",
                    bool(err["mulsa_vat"] <= min(err.values())),
                    f"{_fmt_err(err)}; {_error_gap(po['mulsa_vat'], po[rival])}"))
    if "mulsa_v" in pk and len(pk) > 1:
        avg = {m: success_rate(r) for m, r in pk.items()}
        rival = min((m for m in avg if m != "mulsa_v"), key=avg.get)
        out.append(("Packing: vision only (V) has the lowest average success",
                    bool(avg["mulsa_v"] <= min(avg.values())),
                    f"{_fmt_rates(avg)}; {_gap(pk[rival], pk['mulsa_v'])}"))
    if "mulsa_v" in po:
        from mulsa_drake.evaluation import bootstrap_mean_interval

        signed = pouring_signed(po["mulsa_v"])
        mean = float(np.mean(signed)) if len(signed) else float("nan")
        lo, hi = bootstrap_mean_interval(signed)
        out.append(("Pouring: vision only (V) pours far too much (mean poured - 40 g > 10 g)",
                    bool(mean > 10.0),
                    f"V: mean poured - 40 g = {mean:+.1f} g [{lo:+.1f}, {hi:+.1f}] (95 % bootstrap)"))
    if "mulsa_vt" in pk and "mulsa_vat" in pk:
        a, b = success_rate(pk["mulsa_vt"], hs), success_rate(pk["mulsa_vat"], hs)
        per = {c: success_rate(pk["mulsa_vt"], [c]) for c in hs}
        out.append(("Packing: without audio (V+T) the hard and soft slanted bumps get confused "
                    "(V+T at least 0.25 below V+A+T on them)", bool(b - a >= 0.25),
                    f"V+T {a:.2f} ({_fmt_rates(per)}) vs V+A+T {b:.2f} on hard/soft slanted; "
                    f"{_gap(pk['mulsa_vat'], pk['mulsa_vt'], hs)}"))
    if "mulsa_va" in pk and "mulsa_vat" in pk:
        a, b = success_rate(pk["mulsa_va"], flat), success_rate(pk["mulsa_vat"], flat)
        per = {c: success_rate(pk["mulsa_va"], [c]) for c in flat}
        out.append(("Packing: without touch (V+A) the flat bumps fail (V+A at least 0.25 below V+A+T on them)",
                    bool(b - a >= 0.25), f"V+A {a:.2f} ({_fmt_rates(per)}) vs V+A+T {b:.2f} on back/left flat; "
                    f"{_gap(pk['mulsa_vat'], pk['mulsa_va'], flat)}"))
    return out


def _error_gap(a: MethodResult, b: MethodResult) -> str:
    """a's mean pouring error minus b's (g) with its 95 % bootstrap interval, and whether the
    trials tell the two apart (the interval excludes 0)."""
    from mulsa_drake.evaluation import bootstrap_mean_interval

    ea, eb = pouring_errors(a), pouring_errors(b)
    name = f"{LABELS.get(a.method, a.method)} - {LABELS.get(b.method, b.method)}"
    if not (len(ea) and len(eb)):
        return f"{name}: no trials"
    lo, hi = bootstrap_mean_interval(ea, eb)
    apart = "apart" if lo > 0 or hi < 0 else "not apart: the interval holds 0"
    return f"{name} = {ea.mean() - eb.mean():+.2f} g [{lo:+.2f}, {hi:+.2f}] (95 % bootstrap; {apart})"


def _gap(a: MethodResult, b: MethodResult, conditions=None) -> str:
    """a's success rate minus b's (over ``conditions``, default all) with its 95 % Newcombe
    interval, and whether the trials can tell the two apart (the interval excludes 0)."""
    from mulsa_drake.evaluation import newcombe_interval

    def count(r):
        ts = [t for t in r.trials if conditions is None or t["condition"] in conditions]
        return sum(bool(t["success"]) for t in ts), len(ts)

    (k1, n1), (k2, n2) = count(a), count(b)
    if not (n1 and n2):
        return f"{LABELS.get(a.method, a.method)} - {LABELS.get(b.method, b.method)}: no trials"
    lo, hi = newcombe_interval(k1, n1, k2, n2)
    apart = "apart" if lo > 0 or hi < 0 else "not apart: the interval holds 0"
    return (f"{LABELS.get(a.method, a.method)} - {LABELS.get(b.method, b.method)} = {k1 / n1 - k2 / n2:+.2f} "
            f"[{lo:+.2f}, {hi:+.2f}] (95 % Newcombe; {apart})")


def _fmt_rates(d: dict) -> str:
    return ", ".join(f"{LABELS.get(k, k)} {v:.2f}" for k, v in d.items())


def _fmt_err(d: dict) -> str:
    return ", ".join(f"{LABELS.get(k, k)} {v:.2f} g" for k, v in d.items())


# ------------------------------------------------------------------ report
def _rate(res: MethodResult | None, conds) -> str:
    from mulsa_drake.evaluation import wilson_interval

    if res is None:
        return "-"
    ts = [t for t in res.trials if t["condition"] in conds]
    if not ts:
        return "-"
    k, n = sum(t["success"] for t in ts), len(ts)
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]"


def _err(res: MethodResult | None, cond=None) -> str:
    if res is None:
        return "-"
    e = pouring_errors(res, cond)
    return f"{e.mean():.2f} +- {e.std():.2f}" if len(e) else "-"


def _paper_err(v) -> str:
    mean, std = v
    return f"{mean:.2f}" + ("" if std is None else f" +- {std:.2f}")


def _pooled(by: dict[str, MethodResult]) -> str:
    ns = sorted({len(r.seeds) for r in by.values() if r.seeds})
    return f", trials pooled over {'/'.join(map(str, ns))} training seeds" if ns and ns[-1] > 1 else ""


def format_tables(results: list[MethodResult]) -> str:
    lines = []
    pk = _by(results, "packing")
    if pk:
        bases = list(g.PRINTED_BASES)
        n = {len([t for t in r.trials if t["condition"] == bases[0]]) for r in pk.values()}
        lines += [f"### Table 1: packing success rate, ours [95 % Wilson interval] (paper); "
                  f"{'/'.join(map(str, sorted(n)))} trials per base{_pooled(pk)}", "",
                  "| method | " + " | ".join(bases) + " | average |", "|---" * (len(bases) + 2) + "|"]
        for m in TABLE_METHODS["packing"]:
            if m not in pk:
                continue
            paper = PAPER_TABLE1[m]
            cells = [f"{_rate(pk[m], [b])} ({p:.2f})" for b, p in zip(bases, paper, strict=True)]
            cells.append(f"{_rate(pk[m], bases)} ({np.mean(paper):.2f})")
            lines.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
        lines.append("")
        lines += _seed_table(results, "packing")
    ro = _by(results, "real_objects")
    if ro:
        lines += ["### Table 2: real-object packing success rate, ours [95 % Wilson interval] (paper)", "",
                  "| method | success |", "|---|---|"]
        for m in TABLE_METHODS["real_objects"]:
            if m in ro:
                lines.append(f"| {LABELS[m]} | {_rate(ro[m], ['real_objects'])} ({PAPER_TABLE2[m]:.2f}) |")
        lines.append("")
    po = _by(results, "pouring")
    if po:
        lines += [f"### Table 3: pouring mean |poured - 40 g| in g, ours mean +- std (paper){_pooled(po)}", "",
                  "| method | 60 g | 100 g | average |", "|---|---|---|---|"]
        for m in TABLE_METHODS["pouring"]:
            if m not in po:
                continue
            p60, p100, pavg = PAPER_TABLE3[m]
            lines.append(f"| {LABELS[m]} | {_err(po[m], 'mass_60')} ({_paper_err(p60)}) | "
                         f"{_err(po[m], 'mass_100')} ({_paper_err(p100)}) | {_err(po[m])} ({pavg:.2f}) |")
        lines.append("")
        # The paper's pouring findings are about when the pour stops (sound, touch); beads
        # that miss the (test-shifted) fixed cup are an aiming error, a vision one.
        rows = [m for m in TABLE_METHODS["pouring"] if m in po and len(pouring_spilled(po[m]))]
        if rows:
            lines += ["Where the error comes from: mean poured - 40 g (signed) and mean spilled (beads "
                      "that missed the fixed cup, counted as not poured), g", "",
                      "| method | signed 60 g | signed 100 g | spilled 60 g | spilled 100 g |", "|---|---|---|---|---|"]
            for m in rows:
                sg = [pouring_signed(po[m], c) for c in ("mass_60", "mass_100")]
                sp = [pouring_spilled(po[m], c) for c in ("mass_60", "mass_100")]
                lines.append(f"| {LABELS[m]} | " + " | ".join(f"{a.mean():+.2f}" if len(a) else "-" for a in sg)
                             + " | " + " | ".join(f"{a.mean():.2f}" if len(a) else "-" for a in sp) + " |")
            lines.append("")
        lines += _seed_table(results, "pouring")
    return "\n".join(lines)


def _bar_figure(results: list[MethodResult], task: str, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    by = _by(results, task)
    rows = [m for m in TABLE_METHODS[task] if m in by]
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.4), dpi=110)
    x = np.arange(len(rows))
    if task == "packing":
        bases = list(g.PRINTED_BASES)
        w = 0.8 / len(bases)
        for i, b in enumerate(bases):
            ours = [success_rate(by[m], [b]) for m in rows]
            ax.bar(x + (i - 1.5) * w, ours, w, label=b)
            ax.scatter(x + (i - 1.5) * w, [PAPER_TABLE1[m][i] for m in rows], marker="_", color="k", s=60,
                       zorder=3, label="paper" if i == 0 else None)
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1.05)
    else:
        for i, cond in enumerate(POURING_MASSES):
            w = 0.38
            errs = [pouring_errors(by[m], cond) for m in rows]
            ax.bar(x + (i - 0.5) * w, [e.mean() if len(e) else np.nan for e in errs], w,
                   yerr=[e.std() if len(e) else 0 for e in errs], label=cond.replace("mass_", "") + " g", capsize=2)
            ax.scatter(x + (i - 0.5) * w, [PAPER_TABLE3[m][i][0] for m in rows], marker="_", color="k", s=60,
                       zorder=3, label="paper" if i == 0 else None)
        ax.set_ylabel("|poured - 40 g| (g)")
        ax.set_yscale("symlog", linthresh=2.0)
    ax.set_xticks(x, [LABELS[m] for m in rows], rotation=20, fontsize=8)
    ax.legend(fontsize=7, ncol=3)
    ax.set_title(f"{task}: ours (bars) and the paper (black ticks)", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def write_report(out: Path, preset: ReproducePreset, report: ReproduceReport) -> Path:
    import shutil
    from importlib.metadata import version

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    lines = ["# MulSA in simulation: the study's tables, ours next to the paper's", "",
             f"Preset **{preset.name}**: {preset.description}.",
             "" if preset.name == "paper" else
             "These are reduced settings, not the paper's: the numbers show the machinery and the "
             "qualitative trends, with wide confidence intervals.", "",
             f"Demonstrations: {preset.packing_demos_per_base} per packing base, {preset.pouring_demos} for "
             f"pouring; trials: {preset.packing_trials_per_base} per base, {preset.pouring_trials_per_mass} "
             f"per initial mass (seeds from 100000, disjoint from the demonstrations; pouring test trials "
             f"with the fixed cup shifted)"
             + (f"; between pouring demonstrations the fixed cup is re-placed within "
                f"+-{1e3 * preset.pouring_placement_jitter:g} mm" if preset.pouring_placement_jitter else "")
             + (f"; every method trained {preset.train_seeds} times (seeds "
                f"{', '.join(str(train_seed(preset, k)) for k in range(preset.train_seeds))}), each run "
                "evaluated on the same trials, the tables pooling them" if preset.train_seeds > 1 else "")
             + f". drake {version('drake')}, torch {version('torch')}.", "",
             "Packing trials: every method first aligns with the scripted visual alignment (the "
             "paper's A+T protocol), then its learned policy takes over for the contact and the "
             "insertion" + ("; Table 2's real-object trials keep the paper's protocol: each method "
                            "aligns with its own learned policy." if preset.real_objects else ".")
             if preset.packing_alignment == "scripted" else
             "Packing trials: each method aligns with its own learned policy (A+T, without vision, "
             "with the scripted visual alignment, as in the paper).", "",
             "Pouring trials: the scripted expert's aiming rule keeps the stream over the fixed cup "
             "(x), the learned policy decides the tilt: when to pour and when to stop." if
             preset.pouring_alignment == "scripted" else
             "Pouring trials: each method aims the stream and tilts the cup with its own learned policy.", "",
             format_tables(report.results), "## The paper's qualitative findings, checked", ""]
    for text, holds, evidence in report.findings:
        mark = "holds" if holds else ("not run" if holds is None else "does NOT hold")
        lines.append(f"- **{mark}**: {text}. {evidence}")
    lines += ["", "## Figures", ""]
    for task in ("packing", "pouring"):
        f = _bar_figure(report.results, task, figs / f"{task}_methods.png")
        if f is not None:
            lines.append(f"![{task}](figures/{f.name})")
    for r in report.results:
        if r.method == "mulsa_vat":
            for fig5 in sorted(Path(r.eval_dir).glob("fig5_*.png")):
                dst = figs / f"fig5_{r.task}.png"
                shutil.copyfile(fig5, dst)
                lines.append(f"![Fig. 5 {r.task}](figures/{dst.name})")
    lines += ["", "## Runs", "", "One pool of worker processes runs every stage: several methods train at once, "
              "a method's trials start as soon as its training is done, and the next stage's jobs fill the "
              "cores a stage leaves idle at its end. A method's train s is its run's own time; its eval s is "
              "the time from its first trial's start to its last one's end (methods' trials overlap).", "",
              "| task | method | train: best acc (epoch) | train s | eval s | eval folder |",
              "|---|---|---|---|---|---|"]
    for r in report.results:
        for s in r.seeds or [{"train": r.train, "eval_dir": r.eval_dir, "wall_time": r.wall_time}]:
            tr, seed = s["train"], (f", seed {s['train_seed']}" if len(r.seeds) > 1 else "")
            acc = tr.get("best_metric")
            lines.append(f"| {r.task} | {LABELS[r.method]}{seed} | "
                         f"{'-' if acc is None else f'{acc:.3f}'} ({tr.get('best_epoch')}) | "
                         f"{tr.get('wall_s') or '-'} | {s['wall_time']:.0f} | {Path(s['eval_dir']).relative_to(out)} |")
    from mulsa_drake.parallel import resolve_allocator

    lib = resolve_allocator()
    malloc = lib.name if lib is not None else "system"
    spans = ", ".join(f"{k} {a:.0f}-{b:.0f}" for k, (a, b) in report.stage_spans.items())
    lines += ["", f"Stages, s from the start (first job's start - end; they overlap): {spans}; "
              f"total {report.wall_time / 60:.1f} min (this invocation; stages resumed from an earlier run take "
              f"~0 s); worker processes' malloc: {malloc}.", ""]
    path = write_text_atomic(out / "report.md", "\n".join(lines))
    summary = {"preset": preset.to_dict(), "wall_time_s": report.wall_time, "stage_times_s": report.stage_times,
               "stage_spans_s": report.stage_spans,
               "worker_malloc": malloc,
               "findings": [{"finding": t, "holds": h, "evidence": e} for t, h, e in report.findings],
               "results": [dataclasses.asdict(r) for r in report.results]}
    write_text_atomic(out / "report.json", json.dumps(summary, indent=1, default=str))
    return path


__all__ = ["reproduce", "PRESETS", "ReproducePreset", "ReproduceReport", "MethodResult", "METHODS",
           "check_findings", "format_tables", "ReproduceError"]
