"""`mulsa reproduce`: the whole study's machinery on a toy budget (tiny models, 2 s demos)."""

import dataclasses
import json
import subprocess
import sys

import pytest

from mulsa_drake.learning.testing import TINY_MODEL, TINY_WINDOW
from mulsa_drake.reproduce import (
    PRESETS,
    MethodResult,
    ReproduceError,
    _stored_preset_check,
    check_findings,
    format_tables,
    reproduce,
)

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_data import small_scenario  # noqa: E402

TOY = dataclasses.replace(
    PRESETS["quick"], name="toy", description="toy budget for the test suite",
    packing_demos_per_base=1, pouring_demos=2, packing_trials_per_base=1, pouring_trials_per_mass=1,
    train=dict(**TINY_WINDOW, **TINY_MODEL, epochs=1, num_threads=1, progress=False),
    demo_time_limit=1.5, keep_failed=True, packing_time_limit=0.6, pouring_time_limit=0.6, videos=1, replays=0,
    pouring_placement_jitter=0.01, camera_wh=(48, 36), plant_time_step=0.003)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "results"
    logs = []
    rep = reproduce("all", TOY, out, methods=["mulsa_vat", "mulsa_v"], workers=2, base=small_scenario(),
                    progress=False, log=logs.append)
    return out, rep, logs


def test_toy_reproduction_writes_the_report(toy_run):
    out, rep, logs = toy_run
    assert {(r.task, r.method) for r in rep.results} == {
        ("packing", "mulsa_vat"), ("packing", "mulsa_v"), ("pouring", "mulsa_vat"), ("pouring", "mulsa_v")}
    for r in rep.results:
        n = 4 if r.task == "packing" else 2
        assert len(r.trials) == n and all(t["sim_time"] == pytest.approx(0.6) for t in r.trials)
        assert (out / "runs" / r.task / r.method / "best.safetensors").is_file()
    text = (out / "report.md").read_text()
    assert "Preset **toy**" in text and "reduced settings" in text
    # our numbers next to the paper's, in the paper's layout
    assert "Table 1" in text and "| MulSA (V+A+T) | 0.00 [0.00, 0.79] (1.00) |" in text
    assert "| MulSA (V) |" in text and "(0.25) |" in text  # the paper's V average
    assert "Table 3" in text and "(1.06 +- 0.83)" in text and "(20.87)" in text
    assert "Table 2" not in text  # the quick presets skip the real-object box
    assert "## The paper's qualitative findings, checked" in text
    # The quick presets align every packing policy with the scripted visual alignment first.
    assert "every method first aligns with the scripted visual alignment" in text
    assert "Table 2's real-object trials keep the paper's protocol" not in text  # no Table 2 here
    for m in ("mulsa_vat", "mulsa_v"):
        assert json.loads((out / "eval" / "packing" / m / "trials.json").read_text())["alignment"] == "scripted"
        assert json.loads((out / "eval" / "pouring" / m / "trials.json").read_text())["alignment"] == "none"
    # The pouring demonstrations re-place the fixed cup (ReproducePreset.pouring_placement_jitter).
    from mulsa_drake.data.store import Dataset

    j = TOY.pouring_placement_jitter
    shifts = [e.attrs["info"]["fixed_cup_shift"] for e in Dataset.open(out / "data" / "pouring").episodes()]
    assert len(shifts) == 2 and all(0 < abs(x) <= j for x in shifts), shifts
    assert f"the fixed cup is re-placed within +-{1e3 * j:g} mm" in text
    # The preset's camera size: demonstrations rendered at it, the checkpoints record it, and the
    # trials render it again (the small_scenario base has 64 x 48).
    from mulsa_drake.learning.checkpoint import read_meta

    for task in ("packing", "pouring"):
        ep = next(iter(Dataset.open(out / "data" / task).episodes()))
        assert ep.group()["observation.images.camera"].shape[1:3] == (36, 48)
        assert read_meta(out / "runs" / task / "mulsa_vat" / "best.json")["camera_source_wh"] == [48, 36]
    video_ep = next(iter(Dataset.open(out / "eval" / "packing" / "mulsa_vat" / "episodes").episodes()))
    assert video_ep.group()["observation.images.camera"].shape[1:3] == (36, 48)
    # The preset's plant time step (small_scenario keeps the default 2 ms): the demonstrations
    # are recorded with it, the checkpoints record it, and the trials run it again.
    from mulsa_drake.config import load_scenario

    assert PRESETS["quick"].plant_time_step is None and TOY.plant_time_step == 0.003
    for task in ("packing", "pouring"):
        for e in Dataset.open(out / "data" / task).episodes():
            assert load_scenario(data=e.attrs["scenario"]).plant.time_step == 0.003
        assert read_meta(out / "runs" / task / "mulsa_v" / "best.json")["plant_time_step"] == 0.003
    assert load_scenario(data=video_ep.attrs["scenario"]).plant.time_step == 0.003
    assert len(rep.findings) == 4 and all(isinstance(h, bool) for _, h, _ in rep.findings)
    for f in ("figures/packing_methods.png", "figures/pouring_methods.png", "figures/fig5_packing.png"):
        assert (out / f).stat().st_size > 2000, f
    assert (out / "eval" / "packing" / "mulsa_vat" / "videos").is_dir()
    summary = json.loads((out / "report.json").read_text())
    assert summary["preset"]["name"] == "toy" and len(summary["results"]) == 4
    # the stage times say which malloc the workers ran on (bundled tcmalloc, see test_parallel)
    assert summary["worker_malloc"] == "libtcmalloc_minimal.so.4"
    assert "worker processes' malloc: libtcmalloc_minimal.so.4" in (out / "report.md").read_text()
    # Every demonstration's training view was written by the worker that recorded it, and
    # training from the views is training from the decoded episodes.
    from test_train_cli import assert_same_episodes

    from mulsa_drake.data.training import load_training_episodes, training_view_path

    for task in ("packing", "pouring"):
        ds = Dataset.open(out / "data" / task)
        w = (TOY.train["camera_resize_wh"], TOY.train["tactile_resize_wh"])
        assert all(training_view_path(ds.root, e, *w).is_file() for e in ds.episode_ids())
        kw = dict(camera_wh=w[0], tactile_wh=w[1], include_failed=True)
        decoded = load_training_episodes(ds.root, use_views=False, **kw)
        assert_same_episodes(load_training_episodes(ds.root, **kw), decoded)
    # pouring trials are test trials (fixed cup shifted)
    assert any("pouring" in m and "trained 1 epochs" in m for m in logs)


def test_rerun_resumes_and_a_new_preset_is_refused(toy_run):
    out, rep, _ = toy_run
    logs = []
    again = reproduce("all", TOY, out, methods=["mulsa_vat", "mulsa_v"], workers=1, base=small_scenario(),
                      progress=False, log=logs.append)
    assert sum("trained earlier" in m for m in logs) == 4 and sum("evaluated earlier" in m for m in logs) == 4
    assert [r.trials for r in again.results] == [r.trials for r in rep.results]
    other = dataclasses.replace(TOY, packing_trials_per_base=3)
    with pytest.raises(ReproduceError, match=r"another preset \(fields \['packing_trials_per_base'\] differ\)"):
        reproduce("packing", other, out, methods=["mulsa_v"], base=small_scenario(), progress=False)
    # a reworded description (prose, not a setting) resumes the folder
    _stored_preset_check(out, dataclasses.replace(TOY, description="toy budget, reworded"), overwrite=False)


def test_several_training_seeds_are_pooled_and_each_kept(toy_run, tmp_path):
    """train_seeds = 2: the first seed's run and trials are the ones made before (resumed, not
    redone), the second is a new run (its own seed, other weights) on the same trial seeds, and
    the tables pool both and list each."""
    import shutil

    from mulsa_drake.learning.checkpoint import read_meta

    src, rep, _ = toy_run
    out = tmp_path / "results"
    shutil.copytree(src, out)
    two = dataclasses.replace(TOY, train_seeds=2)
    logs = []
    again = reproduce("packing", two, out, methods=["mulsa_v"], workers=2, base=small_scenario(), progress=False,
                      overwrite=True, log=logs.append)
    (res,) = again.results
    assert any(m.startswith("[packing] MulSA (V) (training seed 0): trained earlier") for m in logs), logs
    assert "[packing] MulSA (V) (training seed 0): evaluated earlier" in logs
    assert any(m.startswith("[packing] MulSA (V) (training seed 1): trained 1 epochs") for m in logs), logs
    run0, run1 = out / "runs" / "packing" / "mulsa_v", out / "runs" / "packing" / "mulsa_v_seed1"
    assert read_meta(run0 / "best")["train_config"]["seed"] == 0
    assert read_meta(run1 / "best")["train_config"]["seed"] == 1
    assert (run0 / "best.safetensors").read_bytes() != (run1 / "best.safetensors").read_bytes()
    first = next(r for r in rep.results if (r.task, r.method) == ("packing", "mulsa_v"))
    assert [t["train_seed"] for t in res.trials] == [0] * 4 + [1] * 4
    assert res.trials[:4] == first.trials  # read back, not re-run
    assert [(t["condition"], t["seed"]) for t in res.trials[4:]] == [(t["condition"], t["seed"]) for t in first.trials]
    assert [s["train_seed"] for s in res.seeds] == [0, 1]
    assert res.seeds[1]["eval_dir"] == str(out / "eval" / "packing" / "mulsa_v_seed1")
    assert json.loads((out / "eval" / "packing" / "mulsa_v_seed1" / "trials.json").read_text())["trials"]
    text = (out / "report.md").read_text()
    assert "2 trials per base, trials pooled over 2 training seeds" in text
    assert "Per training seed (packing, average success rate)" in text
    assert "every method trained 2 times (seeds 0, 1), each run evaluated on the same trials" in text
    assert "| MulSA (V), seed 1 |" in text and "eval/packing/mulsa_v_seed1" in text
    with pytest.raises(ReproduceError, match=r"train_seeds must be a whole number in \[1, 100\], got 0"):
        dataclasses.replace(TOY, train_seeds=0)
    from mulsa_drake.cli import build_parser

    assert build_parser().parse_args(["reproduce", "--quick", "--train-seeds", "3"]).train_seeds == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["reproduce", "--quick", "--train-seeds", "0"])


def _trials(cond_success: dict, n=10):
    return [{"condition": c, "seed": i, "success": i < round(p * n), "metric": {}}
            for c, p in cond_success.items() for i in range(n)]


def test_findings_follow_the_numbers():
    """Hand-made numbers in the paper's pattern satisfy every finding; swapped ones do not."""
    paper = {"mulsa_vat": (1, 1, 1, 1), "mulsa_v": (0, 0, 0, 1), "mulsa_va": (0.8, 1, 0.1, 0.5),
             "mulsa_vt": (0, 1, 1, 1)}
    bases = ("hard_slanted", "soft_slanted", "back_flat", "left_flat")
    res = [MethodResult("packing", m, _trials(dict(zip(bases, v, strict=True)))) for m, v in paper.items()]
    pour = {"mulsa_vat": 41.0, "mulsa_v": 80.0}
    res += [MethodResult("pouring", m, [{"condition": "mass_60", "seed": 0, "success": False,
                                         "metric": {"poured_g": p, "error_g": abs(p - 40)}}]) for m, p in pour.items()]
    found = check_findings(res)
    assert [h for _, h, _ in found] == [True, True, True, True, True, True]
    # Each packing finding names its gap with the 95 % Newcombe interval: V+A+T 40/40 against
    # V+T 30/40 overall (the best other), 20/20 against 10/20 on the slanted bumps.
    ev = [e for _, _, e in found]
    assert "MulSA (V+A+T) - MulSA (V+T) = +0.25 [+0.11, +0.40] (95 % Newcombe; apart)" in ev[0]
    assert "MulSA (V+A+T) - MulSA (V+T) = +0.50 [+0.24, +0.70] (95 % Newcombe; apart)" in ev[4]
    assert "MulSA (V+A+T) - MulSA (V+A) = +0.70 [+0.43, +0.85]" in ev[5]
    # Pouring: one trial each, so the bootstrap intervals are points.
    assert "MulSA (V+A+T) - MulSA (V) = -39.00 g [-39.00, -39.00] (95 % bootstrap; apart)" in ev[1]
    assert "V: mean poured - 40 g = +40.0 g [+40.0, +40.0] (95 % bootstrap)" in ev[3]
    table = format_tables(res)
    assert "| MulSA (V+T) | 0.00 [0.00, 0.28] (0.00) | 1.00 [0.72, 1.00] (1.00) |" in table
    res[0] = MethodResult("packing", "mulsa_vat", _trials(dict(zip(bases, (0, 0, 0, 0), strict=True))))
    found = {t: (h, e) for t, h, e in check_findings(res)}
    holds, evidence = found["Packing: MulSA (V+A+T) has the best average success"]
    assert not holds and "MulSA (V+A+T) - MulSA (V+T) = -0.75 [-0.86, -0.57]" in evidence
    # Within the trials' noise the evidence says so: one trial in ten apart.
    res[0] = MethodResult("packing", "mulsa_vat", _trials(dict(zip(bases, (1, 1, 0.9, 1), strict=True))))
    res[3] = MethodResult("packing", "mulsa_vt", _trials(dict(zip(bases, (1, 1, 1, 1), strict=True))))
    holds, evidence = {t: (h, e) for t, h, e in check_findings(res)}[
        "Packing: MulSA (V+A+T) has the best average success"]
    assert not holds and "MulSA (V+A+T) - MulSA (V+T) = -0.03 [" in evidence, evidence
    assert "not apart: the interval holds 0" in evidence, evidence


def test_pouring_error_breakdown_separates_aiming_from_stopping():
    """The report splits Table 3's error into when the pour stopped (signed) and what missed
    the fixed cup (spilled); trials recorded without spilled_g leave the table out."""
    def trial(c, poured, spilled):
        return {"condition": c, "seed": 0, "success": False,
                "metric": {"poured_g": poured, "error_g": abs(poured - 40), "spilled_g": spilled}}
    res = [MethodResult("pouring", "mulsa_vat", [trial("mass_60", 33.0, 7.0), trial("mass_100", 41.0, 0.0)]),
           MethodResult("pouring", "mulsa_v", [trial("mass_60", 38.0, 0.0), trial("mass_100", 100.0, 0.0)])]
    table = format_tables(res)
    assert "| MulSA (V+A+T) | -7.00 | +1.00 | 7.00 | 0.00 |" in table
    assert "| MulSA (V) | -2.00 | +60.00 | 0.00 | 0.00 |" in table
    for r in res:
        for t in r.trials:
            del t["metric"]["spilled_g"]
    assert "Where the error comes from" not in format_tables(res)
    # The trial records keep it: the pouring task's measurement names what missed the cup.
    from mulsa_drake.evaluation import task_metric
    from mulsa_drake.tasks.common import Outcome

    m = task_metric("pouring", Outcome(False, "off_target", info={"poured_g": 33.5, "spilled_g": 7.2}))
    assert m == pytest.approx({"poured_g": 33.5, "error_g": 6.5, "spilled_g": 7.2})
    assert task_metric("packing", Outcome(True, "inserted")) == {}


def test_training_pool_starts_the_longest_runs_first():
    from mulsa_drake.reproduce import TABLE_METHODS, longest_first

    order = longest_first(list(TABLE_METHODS["packing"]))
    assert sorted(order) == sorted(TABLE_METHODS["packing"])
    assert order[:3] == ["direct_concat", "du_lstm", "mulsa_vat"] and order[-1] == "mulsa_v"
    assert set(order[3:6]) == {"mulsa_va", "mulsa_vt", "mulsa_at"}


def test_bad_input_is_refused(tmp_path):
    for kw, frag in ((dict(task="round"), "unknown task 'round'"), (dict(preset="fast"), "unknown preset 'fast'"),
                     (dict(methods=["mulsa_xyz"]), "unknown method 'mulsa_xyz'"), (dict(workers=0), "workers")):
        args = dict(task="packing", preset="quick", out=tmp_path / "r") | kw
        with pytest.raises(ReproduceError, match=frag):
            reproduce(args.pop("task"), args.pop("preset"), args.pop("out"), **args)
    with pytest.raises(ReproduceError, match="packing_alignment must be 'auto' or 'scripted', got 'sideways'"):
        dataclasses.replace(PRESETS["quick"], packing_alignment="sideways")
    with pytest.raises(ReproduceError, match="pouring_alignment must be 'auto' or 'scripted', got 'up'"):
        dataclasses.replace(PRESETS["quick"], pouring_alignment="up")
    with pytest.raises(ReproduceError, match=r"pouring_placement_jitter must be in \[0, 0.03\] m, got 0.1"):
        dataclasses.replace(PRESETS["quick"], pouring_placement_jitter=0.1)
    for wh in ((160,), (160, 0), (160.5, 120)):
        with pytest.raises(ReproduceError, match=r"camera_wh must be None or two whole numbers of pixels"):
            dataclasses.replace(PRESETS["quick"], camera_wh=wh)
    for dt, frag in ((0.0, "must be a positive number, got 0.0"), (True, "must be a positive number, got True"),
                     (0.01, r"plant.time_step=0.01 s is too coarse")):
        with pytest.raises(ReproduceError, match=f"preset plant_time_step: .*{frag}"):
            dataclasses.replace(PRESETS["quick"], plant_time_step=dt)
    r = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "reproduce", "--task", "packing", "--quick",
                        "--methods", "nope", "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice: 'nope'" in r.stderr
    assert not (tmp_path / "r").exists()
