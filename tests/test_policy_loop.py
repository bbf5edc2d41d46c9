"""Closing the loop: FusionPolicySystem in the station, replay, and `mulsa evaluate`."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from mulsa_drake.config import dump_scenario
from mulsa_drake.data.recorder import EpisodeRecorder, episode_attrs
from mulsa_drake.data.store import Dataset
from mulsa_drake.data.training import load_training_episodes
from mulsa_drake.episodes import expert_for, task_for
from mulsa_drake.evaluation import (
    EvaluationError,
    bootstrap_mean_interval,
    check_task_supported,
    newcombe_interval,
    run_trial,
    wilson_interval,
)
from mulsa_drake.learning import preprocess
from mulsa_drake.learning.checkpoint import load_checkpoint, save_checkpoint
from mulsa_drake.learning.dataset import WindowDataset
from mulsa_drake.learning.models import build_model
from mulsa_drake.learning.testing import tiny_model_config, tiny_window
from mulsa_drake.policies import ActionSequencePolicy, ExpertLabelledPolicy
from mulsa_drake.policy_system import FusionPolicySystem
from mulsa_drake.station import build_station
from mulsa_drake.tasks.common import EpisodeLoop
from mulsa_drake.tasks.packing import ALIGN_TOLERANCE

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_data import small_scenario  # noqa: E402


def _tiny_checkpoint(path, modalities="vat", task="packing", seed=0, extra=None):
    torch.manual_seed(seed)
    model = build_model(tiny_model_config(modalities=modalities, task=task), load_pretrained=False)
    fe = {"tactile": preprocess.get_tactile_difference("auto")[1], "audio": preprocess.get_audio_frontend("auto")[2]}
    return save_checkpoint(path, model, window_config=tiny_window(), frontends=fe, extra=extra)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("ck")
    _tiny_checkpoint(root / "best")
    return root


def test_ports_rate_and_constant_outputs(ckpt):
    sc = small_scenario(time_limit=0.5)
    st = build_station(sc)
    pol = FusionPolicySystem(ckpt, st)
    names = [pol.get_input_port(i).get_name() for i in range(pol.num_input_ports())]
    assert names == ["camera.rgb_image", "gelsight_left.tactile_image", "gelsight_right.tactile_image",
                     "microphone.audio_buffer", "microphone.sample_count"]
    assert [pol.get_output_port(i).get_name() for i in range(pol.num_output_ports())] == [
        "action", "command", "attention", "logits"]
    assert pol.alignment == "none"
    loop = EpisodeLoop(st, pol, task_for(sc))
    seen = []

    def obs(root):
        pc = pol.GetMyContextFromRoot(root)
        out = [np.array(pol.GetOutputPort(n).Eval(pc)) for n in ("action", "command", "attention")]
        seen.append((root.get_time(), pol.memory(pc).steps, *out))

    loop.run(3, observers=[(50.0, obs)])
    by_steps = {}
    for t, steps, a, c, att in seen:
        # 10 Hz ticks at t_k + 0.1 ms
        assert steps == (int(np.floor((t - 1e-4) / 0.1 + 1e-9)) + 1 if t > 1e-4 else 0), t
        by_steps.setdefault(steps, []).append((a, c, att))
        assert set(np.unique(a)) <= {-1.0, 0.0, 1.0}
        np.testing.assert_allclose(c, st.action_space.displacement(a))
        if steps:
            assert att.sum() == pytest.approx(1.0, abs=1e-5)
    assert max(by_steps) == 5
    for rows in by_steps.values():  # outputs constant between ticks
        for a, _, att in rows[1:]:
            np.testing.assert_array_equal(a, rows[0][0])
            np.testing.assert_array_equal(att, rows[0][2])


def test_audio_touch_checkpoint_aligns_with_the_scripted_rule(tmp_path):
    _tiny_checkpoint(tmp_path / "at", modalities="at")
    sc = small_scenario(time_limit=0.5)
    sc.camera.enabled = False
    st = build_station(sc.validate())
    # Long enough to align from seed 5's start at one step per tick, plus 1 s (the task reads
    # the limit; the station does not depend on it).
    start = task_for(sc).start_pose(st, 5)[1]["start_offset_xy"]
    sc.packing.time_limit = round(0.1 * np.ceil(max(map(abs, start)) / sc.packing.step) + 1.0, 1)
    pol = FusionPolicySystem(tmp_path / "at", st)
    assert pol.alignment == "scripted"
    assert "panda.tcp_pose_measured" in [pol.get_input_port(i).get_name() for i in range(pol.num_input_ports())]
    loop = EpisodeLoop(st, pol, task_for(sc))
    acts = []
    loop.run(5, on_tick=lambda r: acts.append((np.array(pol.GetOutputPort("action").Eval(pol.GetMyContextFromRoot(r))),
                                              pol.memory(pol.GetMyContextFromRoot(r)).aligning)))
    a0, aligning = acts[0]
    assert aligning
    expected_xy = [-np.sign(v) if abs(v) > ALIGN_TOLERANCE else 0 for v in start]
    assert list(a0[:2]) == expected_xy
    # It hands over once within the expert's 1 mm dead band (with 0.3 mm the lagging arm
    # circled the target and never handed over), here within the time limit.
    aligned = [i for i, (_, al) in enumerate(acts) if not al]
    assert aligned, "the scripted alignment never handed over"
    assert all(not al for _, al in acts[aligned[0]:])  # for good
    with pytest.raises(ValueError, match="'pouring' policy"):
        _tiny_checkpoint(tmp_path / "po", task="pouring")
        FusionPolicySystem(tmp_path / "po", st)


def test_pouring_scripted_aiming_steers_the_stream_onto_the_shifted_cup(tmp_path):
    """alignment='scripted' in pouring: x follows the expert's aiming rule every tick (onto
    the test trial's shifted fixed cup), the tilt stays the learned policy's own decision."""
    from mulsa_drake.learning.episode import class_to_action
    from mulsa_drake.tasks.pouring import AIM_DEAD_BAND, stream_aim_error

    _tiny_checkpoint(tmp_path / "po", task="pouring")
    sc = small_scenario()
    sc.task = "pouring"
    sc.pouring.initial_mass_g = 60.0
    sc.pouring.test_trial = True
    sc.pouring.time_limit = 4.0
    st = build_station(sc.validate())
    pol = FusionPolicySystem(tmp_path / "po", st, alignment="scripted")
    assert "plant.body_poses" in [pol.get_input_port(i).get_name() for i in range(pol.num_input_ports())]
    task = task_for(sc)
    held, fixed = int(st.scene.object_body.index()), int(st.scene.fixed_body.index())
    root = st.diagram.CreateDefaultContext()

    def start_error(seed):
        task.reset(st, root, seed)
        poses = st.diagram.GetOutputPort("plant.body_poses").Eval(root)
        return stream_aim_error(poses[held], poses[fixed])

    # A start the aiming can fix within the 4 s (40 steps of 0.5 mm): 6-12 mm to go.
    seed = next(s for s in range(100) if 0.006 < abs(start_error(s)) < 0.012)
    loop = EpisodeLoop(st, pol, task)
    ticks = []

    def on_tick(root):
        pc = pol.GetMyContextFromRoot(root)
        poses = st.diagram.GetOutputPort("plant.body_poses").Eval(st.diagram.GetMyContextFromRoot(root))
        ticks.append((np.array(pol.GetOutputPort("action").Eval(pc)), np.array(pol.GetOutputPort("logits").Eval(pc)),
                      stream_aim_error(poses[held], poses[fixed])))

    loop.run(seed, on_tick=on_tick)
    step = sc.pouring.step_x
    errs = np.array([e for _, _, e in ticks])
    # The shift is real and the stream starts off the cup by more than a centimetre...
    assert abs(task.start(st, seed)["fixed_cup_shift"]) >= 0.005 and abs(errs[0]) > 0.005, errs[:3]
    for k in range(1, len(ticks)):
        a, logits, _ = ticks[k]
        # ...x is the aiming rule on the poses the tick saw (the action read at t_{k+1} was
        # decided at t_k, just after the poses of t_k)...
        e = errs[k - 1]
        if abs(abs(e) - AIM_DEAD_BAND * step) > 1e-5:  # (the arm moves ~0.5 um in those 0.1 ms)
            assert a[0] == (np.sign(e) if abs(e) > AIM_DEAD_BAND * step else 0.0), (k, a, e)
        # ...and the tilt is the model's argmax.
        assert a[1] == class_to_action(np.array([int(np.argmax(logits))]), 2)[0][1], (k, a)
    # It steers the stream over the fixed cup's centre to within a step.
    assert abs(errs[-1]) <= 2 * step, errs[-5:]


def test_live_logits_match_the_training_loader(ckpt, tmp_path):
    sc = small_scenario("back_flat", time_limit=1.5)
    st = build_station(sc)
    ck = load_checkpoint(ckpt / "best")
    fusion = FusionPolicySystem(ck, st)
    # The expert drives; the fusion policy runs alongside on the same inputs.
    loop = EpisodeLoop(st, ExpertLabelledPolicy(expert_for(st), fusion), task_for(sc))
    rec = EpisodeRecorder(loop)
    live = {}

    def on_tick(root):
        rec.on_tick(root)
        pc = fusion.GetMyContextFromRoot(root)
        live[round(fusion.memory(pc).last_tick, 6)] = np.array(fusion.GetOutputPort("logits").Eval(pc))

    outcome = loop.run(11, on_tick=on_tick, observers=rec.observers())
    ds = Dataset.create_or_open(tmp_path / "ds", "packing")
    ds.write_episode("back_flat_s00011", rec.arrays(), episode_attrs(sc, 11, outcome, "expert"))
    (ep,) = load_training_episodes(tmp_path / "ds", include_failed=True)
    wd = WindowDataset([ep], ck.window_config, ck.model_config.modalities, "packing", training=False)
    with torch.inference_mode():
        offline = ck.model(wd.collate(list(range(len(wd)))).inputs).logits.double().numpy()
    compared = 0
    for k, t in enumerate(ep.action_times):
        if round(float(t), 6) in live:
            np.testing.assert_allclose(live[round(float(t), 6)], offline[k], rtol=1e-4, atol=1e-4, err_msg=str(t))
            compared += 1
    assert compared == len(ep.action_times) - 1  # every tick but the last (its update comes after the end)


def _peg_pose(loop):
    st = loop.station
    pctx = st.plant.GetMyContextFromRoot(loop.context)
    return st.plant.EvalBodyPoseInWorld(pctx, st.scene.object_body).GetAsMatrix4()


def test_replaying_recorded_actions_reproduces_the_episode():
    sc = small_scenario("left_flat", time_limit=2.0)
    sc.camera.enabled = False
    sc.gelsight.enabled = False
    sc.validate()
    st = build_station(sc)
    loop = EpisodeLoop(st, expert_for(st), task_for(sc))
    rec = EpisodeRecorder(loop)
    outcome, _ = run_trial(loop, 4, record=rec)
    arrays = rec.arrays()
    X_end = _peg_pose(loop)
    # Row 0 is the expert's decision at t = 0 (used by the command at 0.1 s); the recorder's
    # first row is the decision at 0.1 s. The command at 0.1 s recorded it times the step.
    first = np.round(arrays["action.command"][0] / sc.packing.step)
    seq = np.vstack([first, arrays["action.executed"]]).astype(float)
    st2 = build_station(sc)
    loop2 = EpisodeLoop(st2, ActionSequencePolicy(seq, sc.policy_rate_hz), task_for(sc))
    again, _ = run_trial(loop2, 4, record=EpisodeRecorder(loop2))  # same observer stops as the recording
    assert (again.success, again.reason, again.sim_time) == (outcome.success, outcome.reason, outcome.sim_time)
    np.testing.assert_array_equal(_peg_pose(loop2), X_end)


def _cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "evaluate", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_evaluate_cli_end_to_end(ckpt, tmp_path):
    scen = tmp_path / "small.yaml"
    scen.write_text(dump_scenario(small_scenario(time_limit=0.8)))
    out = tmp_path / "res"
    r = _cli("--task", "packing", "--checkpoint", str(ckpt), "--trials-per-base", "1", "--bases", "back_flat",
             "left_flat", "--workers", "2", "--out", str(out), "--scenario", str(scen), "--videos", "1",
             "--replays", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    table = (out / "results.md").read_text()
    assert "Table 1" in table and "| MulSA (V+A+T) |" in table and "back_flat" in table and "average" in table
    rows = json.loads((out / "trials.json").read_text())["trials"]
    assert [(t["condition"], t["seed"]) for t in rows] == [("back_flat", 100000), ("left_flat", 100000)]
    assert all(t["reason"] == "timeout" and t["sim_time"] == pytest.approx(0.8) for t in rows)
    csv_lines = (out / "trials.csv").read_text().strip().splitlines()
    assert csv_lines[0] == "condition,seed,success,reason,duration,sim_time" and len(csv_lines) == 3
    assert (out / "fig5_back_flat_s100000.png").stat().st_size > 1000
    assert (out / "videos" / "back_flat_s100000.mp4").is_file()
    assert (out / "replays" / "back_flat_s100000.html").is_file()
    trace = json.loads((out / "traces" / "left_flat_s100000.json").read_text())
    assert len(trace["attention"]) == len(trace["time"]) == 8
    assert json.loads((out / "trials.json").read_text())["alignment"] == "none"  # a policy with vision
    # --alignment scripted: the heuristic visual alignment first, for any packing policy; the
    # protocol is written with the trials.
    out2 = tmp_path / "res_scripted"
    r = _cli("--task", "packing", "--checkpoint", str(ckpt), "--trials-per-base", "1", "--bases", "back_flat",
             "--workers", "1", "--out", str(out2), "--scenario", str(scen), "--alignment", "scripted",
             "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads((out2 / "trials.json").read_text())["alignment"] == "scripted"


def test_trials_render_the_camera_frames_the_policy_learned_on(tmp_path):
    """A checkpoint records its training frames' camera size (camera_source_wh): the policy
    system refuses a station that renders another, and the evaluation plan renders it."""
    from mulsa_drake.config import load_scenario
    from mulsa_drake.evaluation import plan_evaluation

    _tiny_checkpoint(tmp_path / "ck" / "best", extra={"camera_source_wh": [48, 36]})
    sc = small_scenario(time_limit=0.5)  # 64 x 48
    with pytest.raises(ValueError, match="learned on 48 x 36 camera frames but the station renders 64 x 48"):
        FusionPolicySystem(tmp_path / "ck", build_station(sc))
    plan = plan_evaluation(tmp_path / "ck", sc, ["back_flat"], 1, tmp_path / "out")
    trial_sc = load_scenario(data=plan.scenario_yaml["back_flat"])
    assert (trial_sc.camera.width, trial_sc.camera.height) == (48, 36)
    FusionPolicySystem(tmp_path / "ck", build_station(trial_sc))  # accepted
    # A touch-and-sound policy does not look at the camera: no constraint.
    _tiny_checkpoint(tmp_path / "at" / "best", modalities="at", extra={"camera_source_wh": [48, 36]})
    FusionPolicySystem(tmp_path / "at", build_station(sc))


def test_trials_run_the_plant_time_step_of_the_demonstrations(tmp_path):
    """A checkpoint records its demonstrations' plant time step: the evaluation plan's trials
    (lean and with media) run it, whatever the base scenario says; without it, the base's."""
    from mulsa_drake.config import load_scenario
    from mulsa_drake.evaluation import plan_evaluation

    sc = small_scenario(time_limit=0.5)
    assert sc.plant.time_step == 0.002
    _tiny_checkpoint(tmp_path / "ck" / "best", modalities="at", extra={"plant_time_step": 0.003})
    plan = plan_evaluation(tmp_path / "ck", sc, ["back_flat", "left_flat"], 1, tmp_path / "out")
    for yaml in (*plan.scenario_yaml.values(), *plan.media_scenario_yaml.values()):
        assert load_scenario(data=yaml).plant.time_step == 0.003
    _tiny_checkpoint(tmp_path / "old" / "best", modalities="at")
    plan = plan_evaluation(tmp_path / "old", sc, ["back_flat"], 1, tmp_path / "out2")
    assert load_scenario(data=plan.scenario_yaml["back_flat"]).plant.time_step == 0.002


def test_lean_trials_match_trials_with_every_sensor(tmp_path):
    """Trials without media run only the sensors the policy reads, the GelSight computing only
    the frames it reads (frame_stride 3 at 30 Hz): the same contact forces and the very same
    policy outputs, tick by tick, as with every sensor at its full rate."""
    from mulsa_drake.config import load_scenario
    from mulsa_drake.evaluation import _loop, plan_evaluation, run_trial

    sc = small_scenario(time_limit=0.9)
    for mods, off in (("at", "camera"), ("v", "gelsight_left")):
        _tiny_checkpoint(tmp_path / mods / "best", modalities=mods)
        plan = plan_evaluation(tmp_path / mods, sc, ["back_flat"], 1, tmp_path / "out", alignment="scripted")
        lean = load_scenario(data=plan.scenario_yaml["back_flat"])
        assert lean.microphone.enabled == ("a" in mods) and lean.camera.enabled == ("v" in mods)
        assert lean.gelsight.enabled == ("t" in mods)
        if "t" in mods:
            assert lean.gelsight.sensor.frame_stride == 3 and lean.gelsight.sensor.frame_rate_hz == 10.0
        traces, logits = [], []
        for yml in (plan.media_scenario_yaml["back_flat"], plan.scenario_yaml["back_flat"]):
            loop = _loop(yml, plan.checkpoint, plan.policy_kw, False)
            assert (off in loop.station.systems) == (yml is plan.media_scenario_yaml["back_flat"])
            seen = []
            pol = loop.policy
            _, trace = run_trial(loop, 100000)
            loop.run(100000, observers=[(10.0, lambda r, p=pol, s=seen: s.append(
                np.array(p.GetOutputPort("logits").Eval(p.GetMyContextFromRoot(r)))))])
            traces.append(trace)
            logits.append(np.array(seen))
        assert traces[0]["attention"] == traces[1]["attention"] and traces[0]["force"] == traces[1]["force"]
        assert len(logits[0]) >= 9 and np.abs(logits[0]).sum() > 0
        np.testing.assert_array_equal(logits[0], logits[1])


def test_evaluate_bad_input(ckpt, tmp_path):
    _tiny_checkpoint(tmp_path / "pour" / "best", task="pouring")
    cases = [
        (["--task", "packing", "--checkpoint", str(tmp_path / "nope")], "no checkpoint at"),
        (["--task", "packing", "--checkpoint", str(tmp_path / "pour")], "is a 'pouring' policy, not 'packing'"),
        (["--task", "packing", "--checkpoint", str(ckpt), "--trials-per-base", "0"], "positive integer"),
        (["--task", "packing", "--checkpoint", str(ckpt), "--bases", "round"], "unknown base 'round'"),
    ]
    try:
        check_task_supported("pouring")
    except EvaluationError:  # until the pouring station exists
        cases.append((["--task", "pouring", "--checkpoint", str(tmp_path / "pour")], "pouring evaluation needs"))
    for args, fragment in cases:
        r = _cli(*args, "--out", str(tmp_path / "o"), timeout=120)
        assert r.returncode == 2, (args, r.stderr)
        assert fragment in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1


def test_newcombe_interval_matches_the_published_examples():
    """Newcombe (1998), Table II, method 10: the difference of two success rates."""
    assert newcombe_interval(56, 70, 48, 80) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    assert newcombe_interval(9, 10, 3, 10) == pytest.approx((0.1705, 0.8090), abs=1e-4)
    assert newcombe_interval(5, 56, 0, 29) == pytest.approx((-0.0381, 0.1926), abs=1e-4)
    lo, hi = newcombe_interval(3, 10, 9, 10)  # swapped: the mirror image
    assert (lo, hi) == pytest.approx((-0.8090, -0.1705), abs=1e-4)
    assert all(math.isnan(v) for v in newcombe_interval(1, 0, 1, 2))


def test_bootstrap_mean_interval_agrees_with_normal_theory_on_large_samples():
    """Seeded, so the same call gives the same interval; on 400 and 300 normal draws it lies
    within 0.02 of mean +- 1.96 standard errors (one sample, and a difference of two)."""
    rng = np.random.default_rng(1)
    x, y = rng.normal(5.0, 2.0, 400), rng.normal(3.0, 1.0, 300)
    se_x = x.std(ddof=1) / np.sqrt(x.size)
    se_d = np.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size)
    d = x.mean() - y.mean()
    assert bootstrap_mean_interval(x) == pytest.approx((x.mean() - 1.96 * se_x, x.mean() + 1.96 * se_x), abs=0.02)
    assert bootstrap_mean_interval(x, y) == pytest.approx((d - 1.96 * se_d, d + 1.96 * se_d), abs=0.02)
    assert bootstrap_mean_interval(x, y) == bootstrap_mean_interval(x, y)
    assert bootstrap_mean_interval([2.0] * 5) == (2.0, 2.0)
    assert all(math.isnan(v) for v in bootstrap_mean_interval([1.0], []))
    with pytest.raises(ValueError, match="level must be in"):
        bootstrap_mean_interval(x, level=95)


def test_wilson_interval():
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)


def test_expert_labelled_rollout_runs_the_policy_and_labels_with_the_expert(ckpt, tmp_path):
    """DAgger data: the trained policy drives, the expert labels every tick."""
    from mulsa_drake.data.collect import collect

    sc = small_scenario("back_flat", time_limit=1.0)
    st = build_station(sc)
    alone = EpisodeLoop(st, FusionPolicySystem(ckpt, st), task_for(sc))
    driven = []
    alone.run(50000, on_tick=lambda r: driven.append(
        np.array(alone.diagram.GetOutputPort("policy.action").Eval(r))))
    st = build_station(sc)  # a station belongs to one closed loop
    pol = ExpertLabelledPolicy(FusionPolicySystem(ckpt, st), expert_for(st))
    loop = EpisodeLoop(st, pol, task_for(sc))
    executed, labels, expert_own = [], [], []

    def on_tick(root):
        pc = pol.GetMyContextFromRoot(root)
        executed.append(np.array(pol.GetOutputPort("action").Eval(pc)))
        labels.append(np.array(pol.GetOutputPort("expert_action").Eval(pc)))
        ec = pol.GetSubsystemContext(pol.expert, pc)
        expert_own.append(np.array(pol.expert.GetOutputPort("expert_action").Eval(ec)))

    loop.run(50000, on_tick=on_tick)
    np.testing.assert_array_equal(np.array(executed), np.array(driven))  # the expert does not drive
    np.testing.assert_array_equal(np.array(labels), np.array(expert_own))
    assert (np.array(labels) != np.array(executed)).any()  # an untrained policy is not the expert

    rep = collect(sc, ["back_flat"], 1, tmp_path / "dagger", workers=1, seed_offset=50000, driver=ckpt,
                  progress=False)
    assert rep.new_episodes == 1
    (rec,) = list(Dataset.open(tmp_path / "dagger").episodes())
    assert rec.attrs["policy"] == "dagger" and rec.attrs["driver"] == str(ckpt / "best")
    g = rec.group()
    np.testing.assert_array_equal(g["action.executed"][...], np.array(driven).round().astype(np.int8))
    with pytest.raises(ValueError, match="no checkpoint"):
        collect(sc, ["back_flat"], 1, tmp_path / "x", driver=tmp_path / "missing", progress=False)
    with pytest.raises(ValueError, match="printed bases .*, not 'real_objects'"):
        collect(sc, ["real_objects"], 1, tmp_path / "x", driver=ckpt, progress=False)
    pouring = small_scenario(time_limit=1.0)
    pouring.task = "pouring"
    with pytest.raises(ValueError, match="exist for packing, not 'pouring'"):
        collect(pouring, ["mass_60"], 1, tmp_path / "x", driver=ckpt, progress=False)
