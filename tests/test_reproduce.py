"""`mulsa reproduce`: the whole study's machinery on a toy budget (tiny models, 2 s demos)."""

import dataclasses
import json
import subprocess
import sys

import pytest

from mulsa_drake.learning.testing import TINY_MODEL, TINY_WINDOW
from mulsa_drake.reproduce import PRESETS, MethodResult, ReproduceError, check_findings, format_tables, reproduce

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_data import small_scenario  # noqa: E402

TOY = dataclasses.replace(
    PRESETS["quick"], name="toy", description="toy budget for the test suite",
    packing_demos_per_base=1, pouring_demos=2, packing_trials_per_base=1, pouring_trials_per_mass=1,
    train=dict(**TINY_WINDOW, **TINY_MODEL, epochs=1, num_threads=1, progress=False),
    demo_time_limit=1.5, keep_failed=True, packing_time_limit=0.6, pouring_time_limit=0.6, videos=1, replays=0)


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
    for m in ("mulsa_vat", "mulsa_v"):
        assert json.loads((out / "eval" / "packing" / m / "trials.json").read_text())["alignment"] == "scripted"
        assert json.loads((out / "eval" / "pouring" / m / "trials.json").read_text())["alignment"] == "none"
    assert len(rep.findings) == 4 and all(isinstance(h, bool) for _, h, _ in rep.findings)
    for f in ("figures/packing_methods.png", "figures/pouring_methods.png", "figures/fig5_packing.png"):
        assert (out / f).stat().st_size > 2000, f
    assert (out / "eval" / "packing" / "mulsa_vat" / "videos").is_dir()
    summary = json.loads((out / "report.json").read_text())
    assert summary["preset"]["name"] == "toy" and len(summary["results"]) == 4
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
    with pytest.raises(ReproduceError, match="another preset"):
        reproduce("packing", other, out, methods=["mulsa_v"], base=small_scenario(), progress=False)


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
    table = format_tables(res)
    assert "| MulSA (V+T) | 0.00 [0.00, 0.28] (0.00) | 1.00 [0.72, 1.00] (1.00) |" in table
    res[0] = MethodResult("packing", "mulsa_vat", _trials(dict(zip(bases, (0, 0, 0, 0), strict=True))))
    found = dict((t, h) for t, h, _ in check_findings(res))
    assert not found["Packing: MulSA (V+A+T) has the best average success"]


def test_bad_input_is_refused(tmp_path):
    for kw, frag in ((dict(task="round"), "unknown task 'round'"), (dict(preset="fast"), "unknown preset 'fast'"),
                     (dict(methods=["mulsa_xyz"]), "unknown method 'mulsa_xyz'"), (dict(workers=0), "workers")):
        args = dict(task="packing", preset="quick", out=tmp_path / "r") | kw
        with pytest.raises(ReproduceError, match=frag):
            reproduce(args.pop("task"), args.pop("preset"), args.pop("out"), **args)
    with pytest.raises(ReproduceError, match="packing_alignment must be 'auto' or 'scripted', got 'sideways'"):
        dataclasses.replace(PRESETS["quick"], packing_alignment="sideways")
    r = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "reproduce", "--task", "packing", "--quick",
                        "--methods", "nope", "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice: 'nope'" in r.stderr
    assert not (tmp_path / "r").exists()
