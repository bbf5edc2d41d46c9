"""CPU cost of a closed-loop trial per policy modality set: every sensor vs the lean trial.

For each modality set (V, V+A, V+T, A+T, V+A+T) one packing trial (hard slanted, seed
100000, the scripted alignment, a fixed 12 s) runs in three configurations, side by side in
one process:

* ``full 320x240``: every sensor at its full rate, the camera at the scenario's 320 x 240;
* ``full 160x120``: the same with the quick preset's camera (``ReproducePreset.camera_wh``);
* ``lean 160x120``: what ``mulsa evaluate`` / ``mulsa reproduce`` run for trials without
  media (``evaluation.lean_scenario``: only the sensors the policy reads, the GelSight
  computing the 10 Hz frames the policy reads).

The policies have the quick preset's architecture with random encoders and a head that
always answers "down" (every row follows the same trajectory into contact; the cost of a
step does not depend on the weights). Each configuration runs ``--reps`` times (rows
interleaved) and the least CPU counts. Prints CPU s per simulated s (this process, all
threads) and the ratio to ``full 320x240``.

    .venv/bin/python benchmarks/bench_trials.py [--sim 12] [--modalities v va vt at vat]
"""

from __future__ import annotations

import argparse
import copy
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mulsa_drake.config import Scenario, load_scenario  # noqa: E402
from mulsa_drake.evaluation import _loop, plan_evaluation, run_trial  # noqa: E402
from mulsa_drake.learning import preprocess  # noqa: E402
from mulsa_drake.learning.checkpoint import save_checkpoint  # noqa: E402
from mulsa_drake.learning.episode import action_to_class  # noqa: E402
from mulsa_drake.learning.models import build_model  # noqa: E402
from mulsa_drake.learning.train import make_train_config  # noqa: E402
from mulsa_drake.reproduce import PRESETS  # noqa: E402


def quick_checkpoint(path: Path, modalities: str, camera_wh) -> Path:
    quick = PRESETS["quick"]
    cfg = make_train_config("mulsa", modalities, quick=True, task="packing",
                            **{k: v for k, v in quick.train.items() if k != "num_threads"})
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False)
    # A constant action (down, after the scripted alignment) whatever the input: every row
    # follows the same trajectory, and the encoders still run on every observation.
    last = [m for m in model.head.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-10.0)
        last.bias[int(action_to_class(np.array([[0, 0, -1]]))[0])] = 10.0
    fe = {"tactile": preprocess.get_tactile_difference("auto")[1], "audio": preprocess.get_audio_frontend("auto")[2]}
    save_checkpoint(path / "best", model, window_config=cfg.window, frontends=fe,
                    extra={"camera_source_wh": list(camera_wh)})
    return path


def trial_cpu_s(scenario_yaml: str, checkpoint: str, policy_kw: dict) -> tuple[float, float]:
    loop = _loop(scenario_yaml, checkpoint, policy_kw, False)
    c0 = time.process_time()
    outcome, _ = run_trial(loop, 100000)
    return time.process_time() - c0, float(outcome.sim_time)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=float, default=12.0, help="simulated s per trial")
    ap.add_argument("--modalities", nargs="+", default=["v", "va", "vt", "at", "vat"])
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = Scenario()
    base.packing.time_limit = args.sim
    base.packing.base = "hard_slanted"
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; one packing trial "
          f"(hard slanted, seed 100000, {args.sim:g} s simulated) per row")
    print("| policy | full 320x240 CPU s / sim s | full 160x120 | lean 160x120 | lean / full 320x240 |")
    print("| --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for mods in args.modalities:
            row = [float("inf")] * 3
            for rep, (i, (wh, lean)) in ((r, c) for r in range(args.reps) for c in enumerate(
                    (((320, 240), False), ((160, 120), False), ((160, 120), True)))):
                sc = copy.deepcopy(base)
                sc.camera.width, sc.camera.height = wh
                ck = quick_checkpoint(Path(tmp) / f"{mods}_{wh[0]}_{rep}", mods, wh)
                plan = plan_evaluation(ck, sc, ["hard_slanted"], 1, Path(tmp) / "out", alignment="scripted",
                                       lean=lean)
                yml = plan.scenario_yaml["hard_slanted"]
                assert load_scenario(data=yml).camera.enabled == (not lean or "v" in mods)
                cpu, sim = trial_cpu_s(yml, plan.checkpoint, plan.policy_kw)
                row[i] = min(row[i], cpu / sim)
            label = "MulSA (" + "+".join(m.upper() for m in mods) + ")"
            print(f"| {label} | {row[0]:.3f} | {row[1]:.3f} | {row[2]:.3f} | {row[2] / row[0]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
