"""The ``mulsa`` command line: a thin layer over the library.

    mulsa run packing --base hard_slanted --seed 3 [--meshcat] [--replay out.html] [--json]
    mulsa run pouring --initial-mass 100 --seed 2 [--test-trial] [--audio out.wav] [--json]

Errors in the input (unknown base, negative seed, malformed YAML) print one line
naming the bad value and the allowed ones, and exit with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from mulsa_drake import geometry as g


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _int_at_least(minimum: int, what: str):
    """An argparse type: an integer >= minimum, with a message naming the bad value."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{what}, got {value}")
        return value

    return parse


_seed = _int_at_least(0, "seed must be a non-negative integer")
_positive_int = _int_at_least(1, "expected a positive integer")


def _out_path(text: str) -> Path:
    p = Path(text)
    if p.exists() and p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file name")
    return p


def _add_run_parser(sub) -> None:
    run = sub.add_parser(
        "run", help="run one scripted-expert episode of a task",
        description="Run one scripted-expert episode in the simulator and print its outcome.",
    )
    tasks = run.add_subparsers(dest="task", metavar="TASK", required=True)
    pk = tasks.add_parser(
        "packing", help="dense packing: insert the peg past the bump",
        description="Dense packing: the Panda inserts the peg past the base's bump.",
    )
    pk.add_argument("--base", default="hard_slanted", choices=g.PRINTED_BASES + ("real_objects",),
                    help="which base (default: hard_slanted)")
    po = tasks.add_parser(
        "pouring", help="pouring: pour 40 g of beads into the cup on the scale",
        description="Pouring: the Panda pours 1 mm beads from the cup it holds into the cup on the scale "
                    "and stops at the target; prints the poured mass, the error and the spill.",
    )
    po.add_argument("--initial-mass", type=float, default=None, metavar="G",
                    help="grams of beads in the held cup at the start (paper: 60 or 100; default 100)")
    po.add_argument("--target", type=float, default=None, metavar="G", help="grams to pour (default 40)")
    po.add_argument("--test-trial", action="store_true",
                    help="shift the fixed cup from its training position (pouring.test_shift_range)")
    for p in (pk, po):
        p.add_argument("--seed", type=_seed, default=0, help="episode seed (start pose, expert variation)")
        p.add_argument("--scenario", type=Path, default=None,
                       help="scenario YAML (see diagrams/); command-line flags override it")
        p.add_argument("--no-camera", action="store_true", help="run without the RGB camera (faster)")
        p.add_argument("--meshcat", action="store_true",
                       help="serve a live Meshcat view (open the printed URL); runs at real time")
        p.add_argument("--replay", type=_out_path, default=None,
                       help="write a self-contained Meshcat HTML replay of the episode")
        p.add_argument("--tactile-video", type=_out_path, default=None, metavar="OUT.mp4",
                       help="write both GelSight pads' images and pressure heat maps as a 30 fps video")
        p.add_argument("--tactile-png", type=_out_path, default=None, metavar="OUT.png",
                       help="write a PNG snapshot of the pads at the strongest contact")
        p.add_argument("--audio", type=_out_path, default=None, metavar="OUT.wav",
                       help="write the contact microphone's track (44.1 kHz, 16-bit WAV)")
        p.add_argument("--spectrogram", type=_out_path, default=None, metavar="OUT.png",
                       help="plot the log-mel spectrogram of the episode's sound (time axis in s)")
        p.add_argument("--json", action="store_true", help="print exactly one JSON object with the outcome")


def _add_collect_parser(sub) -> None:
    col = sub.add_parser(
        "collect", help="collect scripted-expert demonstrations into a dataset",
        description="Run the scripted expert in parallel workers and record every stream "
                    "(camera, both GelSight pads, microphone, proprioception, actions) into a "
                    "zarr dataset. Interrupted runs resume where they stopped.",
    )
    tasks = col.add_subparsers(dest="task", metavar="TASK", required=True)
    pk = tasks.add_parser("packing", help="dense packing demonstrations",
                          description="Collect dense-packing demonstrations (default: the four printed bases).")
    pk.add_argument("--demos-per-base", type=_positive_int, default=10,
                    help="successful demonstrations per base (default 10, as the paper)")
    pk.add_argument("--bases", nargs="+", default=list(g.PRINTED_BASES),
                    choices=list(g.PACKING_BASES), metavar="BASE",
                    help=f"bases to collect (default: the four printed ones; choose from {', '.join(g.PACKING_BASES)})")
    pk.add_argument("--driver", type=Path, default=None, metavar="CHECKPOINT",
                    help="DAgger data: this trained policy (run folder or checkpoint) drives and the expert "
                         "labels every tick; every rollout is kept, failed or not")
    pk.add_argument("--seed-offset", type=_seed, default=0,
                    help="first seed per base (default 0; give DAgger rollouts seeds away from the "
                         "demonstrations' and the evaluation's, e.g. 50000)")
    po = tasks.add_parser("pouring", help="pouring demonstrations",
                          description="Collect pouring demonstrations over the two initial masses (60 g, 100 g).")
    po.add_argument("--demos", type=_positive_int, default=10,
                    help="successful demonstrations in all, split evenly over 60 g and 100 g (default 10)")
    for p in (pk, po):
        p.add_argument("--out", type=Path, required=True, help="dataset folder (created, or resumed)")
        p.add_argument("--workers", type=_positive_int, default=None, help="worker processes (default: cores)")
        p.add_argument("--keep-failed", action="store_true",
                       help="keep failed expert episodes in the dataset, counted as demonstrations "
                            "(default: only successes count; failures are listed in failed/)")
        p.add_argument("--scenario", type=Path, default=None, help="scenario YAML (see diagrams/)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_dataset_parser(sub) -> None:
    ds = sub.add_parser("dataset", help="inspect a demonstration dataset",
                        description="Summarise a dataset or render one episode.")
    cmds = ds.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    info = cmds.add_parser("info", help="episodes per condition, durations, success rate, action histogram")
    info.add_argument("path", type=Path)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    view = cmds.add_parser("view", help="video of one episode: camera | tactile | log-mel, action overlay")
    view.add_argument("path", type=Path)
    view.add_argument("--episode", default="0", help="episode index (0-based) or id")
    view.add_argument("--out", type=_out_path, default=None, metavar="OUT.mp4", help="video to write")
    view.add_argument("--wav", type=_out_path, default=None, metavar="OUT.wav", help="export the audio")


def _add_train_parser(sub) -> None:
    tr = sub.add_parser(
        "train", help="train a fusion policy (MulSA, baselines, ablations) on a dataset",
        description="Behaviour cloning on recorded demonstrations: AdamW, cosine schedule, early stopping "
                    "on validation accuracy; per-epoch metrics CSV and plot; atomic checkpoints "
                    "(safetensors + JSON) every epoch.",
    )
    tr.add_argument("--data", type=Path, required=True, help="dataset folder (from mulsa collect)")
    tr.add_argument("--method", default="mulsa", help="mulsa | direct_concat | du_lstm (default mulsa)")
    tr.add_argument("--modalities", default="vat", help="letters of v (vision), a (audio), t (touch); default vat")
    tr.add_argument("--out", type=Path, required=True, help="run folder for checkpoints and metrics")
    tr.add_argument("--task", choices=["packing", "pouring"], default=None,
                    help="refuse a dataset of another task")
    tr.add_argument("--quick", action="store_true", help="small images and features, few epochs (minutes on a CPU)")
    tr.add_argument("--epochs", type=_positive_int, default=None, help="override the number of epochs")
    tr.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoint")
    tr.add_argument("--overwrite", action="store_true", help="start over in an existing run folder")
    tr.add_argument("--include-failed", action="store_true", help="also train on episodes whose task failed")


def _add_teleop_parser(sub) -> None:
    tp = sub.add_parser(
        "teleop", help="record demonstrations by keyboard in Meshcat, like the paper's humans",
        description="Drive the Panda with the keyboard in the Meshcat page (W/S A/D Q/E; pouring A/D and "
                    "Q/E; Space pauses, Enter ends and saves, Escape ends and discards). Episodes are "
                    "recorded in the same format as the expert's.",
    )
    tasks = tp.add_subparsers(dest="task", metavar="TASK", required=True)
    pk = tasks.add_parser("packing", help="teleoperate dense packing")
    pk.add_argument("--base", default="hard_slanted", choices=g.PACKING_BASES)
    po = tasks.add_parser("pouring", help="teleoperate pouring")
    po.add_argument("--initial-mass", type=float, default=60.0, help="grams of beads in the held cup")
    for p in (pk, po):
        p.add_argument("--out", type=Path, required=True, help="dataset folder (created or appended to)")
        p.add_argument("--episodes", type=_positive_int, default=1, help="episodes to record (default 1)")
        p.add_argument("--seed", type=_seed, default=None, help="start-pose seed (default: the next unused)")
        p.add_argument("--scenario", type=Path, default=None, help="scenario YAML (see diagrams/)")
        p.add_argument("--no-panels", dest="panels", action="store_false",
                       help="no live sensor panels (camera, GelSight, spectrogram) in the Meshcat scene")


def _add_evaluate_parser(sub) -> None:
    ev = sub.add_parser(
        "evaluate", help="closed-loop trials of a trained checkpoint; the paper's result tables",
        description="Run a trained policy closed loop from random starts (seeds disjoint from training) in "
                    "parallel workers; write per-trial CSV/JSON, the paper's tables with 95 %% Wilson "
                    "intervals, the Fig. 5 attention plot, and optional videos and Meshcat replays.",
    )
    ev.add_argument("--task", choices=["packing", "pouring"], required=True)
    ev.add_argument("--checkpoint", type=Path, required=True, help="run folder (uses best) or checkpoint path")
    ev.add_argument("--trials-per-base", type=int, default=10, metavar="N",
                    help="trials per base / initial mass (default 10, as the paper)")
    ev.add_argument("--bases", nargs="+", default=None, metavar="COND",
                    help="packing bases (default: the four printed ones) or pouring mass_60 / mass_100")
    ev.add_argument("--workers", type=_positive_int, default=None, help="worker processes (default: cores)")
    ev.add_argument("--out", type=Path, default=None, help="results folder (default results/<task>_<run>)")
    ev.add_argument("--videos", type=int, default=0, metavar="K", help="sensor videos of the first K trials")
    ev.add_argument("--replays", type=int, default=0, metavar="K", help="Meshcat HTML replays of the first K trials")
    ev.add_argument("--scenario", type=Path, default=None, help="scenario YAML (see diagrams/)")
    ev.add_argument("--seed-offset", type=_seed, default=100000, help="first trial seed (default 100000)")
    ev.add_argument("--no-cache", action="store_true", help="re-encode every window (no embedding cache)")
    ev.add_argument("--alignment", choices=["auto", "scripted", "none"], default="auto",
                    help="packing: 'scripted' aligns every policy with the heuristic visual alignment "
                         "before handing over at the approach (isolates the contact phase); 'auto' "
                         "(default) does so only for policies without vision (the paper's A+T). "
                         "pouring: 'scripted' aims the stream with the expert's rule (x) all trial "
                         "long, the policy tilts; 'auto' = 'none'")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_reproduce_parser(sub) -> None:
    from mulsa_drake.reproduce import METHODS, PRESETS

    rp = sub.add_parser(
        "reproduce", help="the whole study: demos, every method trained and evaluated, one report",
        description="Collect demonstrations, train every method (MulSA V+A+T, V, V+A, V+T, A+T, Direct "
        "Concat, Du et al.), evaluate each closed loop, and write report.md with our tables next to the "
        "paper's, the paper's qualitative findings checked, and figures. Interrupted runs resume. Presets: "
        + "; ".join(f"{k}: {p.description}" for k, p in PRESETS.items()),
    )
    rp.add_argument("--task", choices=["packing", "pouring", "all"], default="all")
    grp = rp.add_mutually_exclusive_group()
    grp.add_argument("--quick", action="store_const", const="quick", dest="preset",
                     help="the quick preset (this 2-core machine, well under an hour)")
    grp.add_argument("--preset", choices=list(PRESETS), default=None, help="quick | cpu | paper (default paper)")
    rp.add_argument("--out", type=Path, default=Path("results"), help="results folder (default results/)")
    rp.add_argument("--methods", nargs="+", default=None, choices=list(METHODS), metavar="METHOD",
                    help="only these methods (default: all of the paper's): " + ", ".join(METHODS))
    rp.add_argument("--workers", type=_positive_int, default=None, help="worker processes (default: cores)")
    rp.add_argument("--train-seeds", type=_positive_int, default=None, metavar="K",
                    help="training runs per method (seeds 0..K-1, each evaluated on the same trials; the "
                         "tables pool them and list each seed's number; default: the preset's)")
    rp.add_argument("--scenario", type=Path, default=None, help="base scenario YAML (see diagrams/)")
    rp.add_argument("--overwrite", action="store_true", help="accept a results folder made with another preset")
    rp.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_env_parser(sub) -> None:
    en = sub.add_parser("env", help="this machine and the library's runtime: versions, cores, malloc",
                        description="Python, Drake and torch versions, the cores, and the malloc this process "
                        "and the worker processes run on (MULSA_MALLOC: auto | system | a library's path).")
    en.add_argument("--json", action="store_true", help="one JSON object on stdout")


def cmd_env(args) -> int:
    import os
    import platform
    from importlib.metadata import version

    import torch

    from mulsa_drake.parallel import loaded_allocator, worker_allocator

    try:
        workers = worker_allocator()
    except ValueError as e:
        raise CliError(str(e)) from None
    info = {"python": platform.python_version(), "drake": version("drake"),
            "torch": torch.__version__, "cores": os.cpu_count(), "malloc": loaded_allocator() or "system",
            "worker_malloc": workers or "system"}
    if args.json:
        print(json.dumps(info))
    else:
        print("\n".join(f"{k}: {v}" for k, v in info.items()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mulsa",
        description="mulsa_drake: the See, Hear, and Feel (MulSA) study in Drake simulation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_run_parser(sub)
    _add_collect_parser(sub)
    _add_dataset_parser(sub)
    _add_train_parser(sub)
    _add_teleop_parser(sub)
    _add_evaluate_parser(sub)
    _add_reproduce_parser(sub)
    _add_env_parser(sub)
    return parser


def _load_scenario(args):
    from mulsa_drake.config import ConfigError, Scenario, load_scenario

    try:
        scenario = load_scenario(args.scenario) if args.scenario else Scenario()
    except ConfigError as e:
        raise CliError(str(e)) from None
    scenario.task = args.task
    if args.task == "packing":
        scenario.packing.base = args.base
    if args.task == "pouring":
        if args.initial_mass is not None:
            scenario.pouring.initial_mass_g = args.initial_mass
        if args.target is not None:
            scenario.pouring.target_mass_g = args.target
        if args.test_trial:
            scenario.pouring.test_trial = True
    if args.no_camera:
        scenario.camera.enabled = False
    try:
        return scenario.validate()
    except ConfigError as e:
        raise CliError(str(e)) from None


def _hold_meshcat(meshcat, outcome) -> None:
    """Keeps the live Meshcat page (and its replayable recording) up until Enter."""
    if sys.stdin is not None and sys.stdin.isatty():
        print(f"episode finished ({outcome.reason}); Meshcat keeps serving {meshcat.web_url()} "
              "(replay with the Animation controls); press Enter to exit", file=sys.stderr)
        try:
            input()
        except EOFError:
            pass


def cmd_run(args) -> int:
    from mulsa_drake.episodes import run_expert_episode

    scenario = _load_scenario(args)
    result = run_expert_episode(
        scenario, seed=args.seed, meshcat=args.meshcat, replay=args.replay,
        tactile_video=args.tactile_video, tactile_png=args.tactile_png,
        audio=args.audio, spectrogram=args.spectrogram,
        log=(lambda m: print(m, file=sys.stderr)) if not args.json else None,
        after_run=_hold_meshcat if args.meshcat else None,
    )
    record = {"task": args.task}
    if args.task == "pouring":
        p = scenario.pouring
        record.update(initial_mass=p.initial_mass_g, target=p.target_mass_g, test_trial=p.test_trial,
                      poured_g=round(float(result.info["poured_g"]), 3),
                      error_g=round(float(result.info["error_g"]), 3),
                      spilled_g=round(float(result.info["spilled_g"]), 3))
    else:
        record["base"] = scenario.packing.base
    record.update({
        "seed": args.seed,
        "success": result.success,
        "reason": result.reason,
        "duration": round(result.wall_time, 3),
        "sim_time": round(result.sim_time, 3),
        "real_time_factor": round(result.real_time_factor, 3),
    })
    if args.replay:
        record["replay"] = str(args.replay)
    for key in ("tactile_video", "tactile_png", "audio", "spectrogram"):
        if getattr(args, key):
            record[key] = str(getattr(args, key))
    if args.json:
        print(json.dumps(record))
    else:
        status = "success" if result.success else "failure"
        if args.task == "pouring":
            print(f"poured {record['poured_g']:.2f} g (target {record['target']:g} g, error "
                  f"{record['error_g']:.2f} g), spilled {record['spilled_g']:.2f} g")
        condition = record["base"] if args.task == "packing" else f"{record['initial_mass']:g} g"
        print(f"{args.task} {condition} seed {args.seed}: {status} ({result.reason}) "
              f"after {result.sim_time:.1f} s simulated in {result.wall_time:.1f} s "
              f"(real-time factor {result.real_time_factor:.2f})")
        for what in ("replay", "tactile_video", "tactile_png", "audio", "spectrogram"):
            if getattr(args, what):
                print(f"{what.replace('_', ' ')} written to {getattr(args, what)}")
    return 0


def cmd_collect(args) -> int:
    from mulsa_drake.config import ConfigError, Scenario, load_scenario
    from mulsa_drake.data.collect import collect
    from mulsa_drake.data.store import DatasetError

    try:
        base = load_scenario(args.scenario) if args.scenario else Scenario()
    except ConfigError as e:
        raise CliError(str(e)) from None
    base.task = args.task
    if args.task == "packing":
        conditions, per = list(dict.fromkeys(args.bases)), args.demos_per_base
    else:
        if args.demos % 2:
            raise CliError(f"--demos {args.demos} must be even: it is split evenly over 60 g and 100 g")
        conditions, per = ["mass_60", "mass_100"], args.demos // 2
    extra = {}
    if args.task == "packing":
        extra = dict(driver=args.driver, seed_offset=args.seed_offset)
    try:
        report = collect(base, conditions, per, args.out, workers=args.workers, keep_failed=args.keep_failed,
                         progress=not args.no_progress, **extra)
    except (DatasetError, ConfigError, ValueError) as e:
        raise CliError(str(e)) from None
    print(f"{args.out}: {sum(report.successes.values())} demonstrations "
          f"({', '.join(f'{c} {n}' for c, n in report.successes.items())}); "
          f"{report.new_episodes} new episodes, {report.skipped} found from an earlier run; "
          f"{'policy' if extra.get('driver') else 'expert'} success rate {report.success_rate:.2f}; "
          f"{report.wall_time:.0f} s")
    if report.failed_ids:
        print(("failed policy rollouts (kept, with the expert's labels): " if extra.get("driver") else
               "failed expert episodes (kept out of the dataset): ") + ", ".join(report.failed_ids))
    return 0


def cmd_dataset(args) -> int:
    from mulsa_drake.data.inspect import export_wav, format_summary, render_episode_video, summarize
    from mulsa_drake.data.store import Dataset, DatasetError

    try:
        ds = Dataset.open(args.path)
        if args.dataset_command == "info":
            s = summarize(ds)
            print(json.dumps(s) if args.json else format_summary(s))
            return 0
        key = int(args.episode) if args.episode.isdigit() else args.episode
        rec = ds.episode(key)
        if not args.out and not args.wav:
            raise CliError("dataset view needs --out OUT.mp4 and/or --wav OUT.wav")
        if args.out:
            print(f"video written to {render_episode_video(rec, args.out)}")
        if args.wav:
            print(f"audio written to {export_wav(rec, args.wav)}")
    except (DatasetError, KeyError) as e:
        raise CliError(str(e).strip('"')) from None
    return 0


def cmd_train(args) -> int:
    from mulsa_drake.data.store import DatasetError
    from mulsa_drake.data.training import load_training_episodes
    from mulsa_drake.learning.train import make_train_config, train_from_args

    try:
        cfg = make_train_config(args.method, args.modalities, quick=args.quick)
        episodes = load_training_episodes(args.data, task=args.task, camera_wh=cfg.window.camera_resize_wh,
                                          tactile_wh=cfg.window.tactile_resize_wh,
                                          include_failed=args.include_failed)
        result = train_from_args(args.method, args.modalities, episodes, args.out, quick=args.quick,
                                 device=args.device, resume=args.resume, seed=args.seed, epochs=args.epochs,
                                 overwrite=args.overwrite)
    except (DatasetError, ValueError, FileExistsError) as e:
        raise CliError(str(e)) from None
    print(f"trained {args.method} ({args.modalities}) on {len(episodes)} episodes: {result.epochs_run} epochs, "
          f"best validation accuracy {result.best_metric:.3f} at epoch {result.best_epoch}"
          f"{' (stopped early)' if result.stopped_early else ''}; checkpoint {result.best_checkpoint}")
    return 0


def cmd_teleop(args) -> int:
    from mulsa_drake.config import ConfigError, Scenario, load_scenario
    from mulsa_drake.data.store import Dataset, DatasetError
    from mulsa_drake.teleop import teleop_episode

    try:
        sc = load_scenario(args.scenario) if args.scenario else Scenario()
        sc.task = args.task
        if args.task == "packing":
            sc.packing.base = args.base
        else:
            sc.pouring.initial_mass_g = args.initial_mass
        sc.validate()
        ds = Dataset.create_or_open(args.out, sc.task, {"created_by": "mulsa teleop"})
        seed = args.seed if args.seed is not None else len(ds.episode_ids()) + len(ds.failed())
        for i in range(args.episodes):
            outcome, saved = teleop_episode(sc, seed + i, args.out, log=lambda m: print(m, file=sys.stderr),
                                            panels=args.panels)
            verdict = f"saved as {saved}" if saved else "discarded"
            print(f"episode {i + 1}/{args.episodes}: {outcome.reason}; {verdict}")
    except (ConfigError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from None
    return 0


def cmd_evaluate(args) -> int:
    from mulsa_drake.config import ConfigError, Scenario, load_scenario
    from mulsa_drake.evaluation import default_conditions, evaluate

    if args.trials_per_base < 1:
        raise CliError(f"--trials-per-base must be a positive integer, got {args.trials_per_base}")
    if not args.checkpoint.exists() and not args.checkpoint.with_suffix(".json").is_file():
        raise CliError(f"no checkpoint at {str(args.checkpoint)!r}")
    try:
        base = load_scenario(args.scenario) if args.scenario else Scenario()
        base.task = args.task
        conditions = list(dict.fromkeys(args.bases or default_conditions(args.task)))
        if args.task == "packing":
            bad = [c for c in conditions if c not in g.PACKING_BASES]
            if bad:
                raise CliError(f"unknown base {bad[0]!r}; allowed: {', '.join(g.PACKING_BASES)}")
        out = args.out or Path("results") / f"{args.task}_{args.checkpoint.name}"
        report = evaluate(args.checkpoint, base, conditions, args.trials_per_base, out, workers=args.workers,
                          seed_offset=args.seed_offset, videos=args.videos, replays=args.replays,
                          progress=not args.no_progress, use_cache=not args.no_cache,
                          alignment=args.alignment)
    except (ConfigError, ValueError) as e:
        raise CliError(str(e)) from None
    print(report.table)
    ok = sum(r.success for r in report.trials)
    print(f"{report.method}: {ok}/{len(report.trials)} successful trials in {report.wall_time:.0f} s; "
          f"results in {out}")
    return 0


def cmd_reproduce(args) -> int:
    from mulsa_drake.config import ConfigError, load_scenario
    from mulsa_drake.data.store import DatasetError
    from mulsa_drake.reproduce import reproduce, resolve_preset

    try:
        base = load_scenario(args.scenario) if args.scenario else None
        preset = resolve_preset(args.preset or "paper")
        if args.train_seeds is not None:
            preset = dataclasses.replace(preset, train_seeds=args.train_seeds)
        report = reproduce(args.task, preset, args.out, methods=args.methods, workers=args.workers,
                           base=base, progress=not args.no_progress, overwrite=args.overwrite,
                           log=lambda m: print(m, file=sys.stderr, flush=True))
    except (ConfigError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from None
    print(Path(report.report_path).read_text())
    return 0


COMMANDS = {"run": cmd_run, "collect": cmd_collect, "dataset": cmd_dataset, "train": cmd_train,
            "teleop": cmd_teleop, "evaluate": cmd_evaluate, "reproduce": cmd_reproduce, "env": cmd_env}

_REEXEC = "_MULSA_REEXECUTED"


def _restart_on_allocator() -> None:
    """Runs this command again, at once, on the worker processes' malloc
    (:func:`mulsa_drake.parallel.resolve_allocator`) when this process does not have it:
    one-process work (``mulsa train``, ``mulsa run``) then gains as much as the workers
    (a training epoch: 0.77 times as long). Once only (``_MULSA_REEXECUTED``)."""
    import os

    from mulsa_drake.parallel import allocator_environ, loaded_allocator, resolve_allocator

    if os.environ.get(_REEXEC) or loaded_allocator() is not None:
        return
    try:
        if resolve_allocator() is None:
            return
    except ValueError as e:
        print(f"mulsa: error: {e}", file=sys.stderr)
        sys.exit(2)
    env = {**allocator_environ(), _REEXEC: "1"}
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, "-m", "mulsa_drake.cli", *sys.argv[1:]], env)


def main(argv: list[str] | None = None) -> int:
    """The command line; ``argv`` None (the installed ``mulsa``) reads ``sys.argv`` and first
    restarts on the bundled malloc (:func:`_restart_on_allocator`)."""
    import logging

    from mulsa_drake.parallel import no_numpy_huge_pages

    if argv is None:
        _restart_on_allocator()
    logging.getLogger("drake").setLevel(logging.WARNING)
    no_numpy_huge_pages()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except CliError as e:
        print(f"mulsa {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
