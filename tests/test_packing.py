"""Dense packing: the expert, the information design of the bases, the CLI contract."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mulsa_drake.station import build_station
from mulsa_drake.tasks import packing
from mulsa_drake.tasks.common import EpisodeLoop

SEEDS = list(range(100, 110))
OTHER_BASES = {
    "hard_slanted": ["soft_slanted", "back_flat", "left_flat"],
    "soft_slanted": ["hard_slanted", "back_flat", "left_flat"],
    "back_flat": ["hard_slanted", "soft_slanted", "left_flat"],
    "left_flat": ["hard_slanted", "soft_slanted", "back_flat"],
}


def _loop(scenario, policy_factory):
    st = build_station(scenario)
    return EpisodeLoop(st, policy_factory(st), packing.PackingTask(scenario))


@pytest.mark.parametrize("base", ["hard_slanted", "soft_slanted", "back_flat", "left_flat", "real_objects"])
def test_expert_succeeds_on_every_seed(base, packing_scenario_factory):
    loop = _loop(packing_scenario_factory(base), packing.make_expert)
    outcomes = [loop.run(seed) for seed in SEEDS]
    failures = [(s, o.reason) for s, o in zip(SEEDS, outcomes) if not o.success]
    assert not failures, f"expert failed on {base}: {failures}"
    for o in outcomes:
        assert o.info["depth"] >= loop.station.scene.insertion_depth


@pytest.mark.parametrize("base", ["hard_slanted", "soft_slanted", "back_flat", "left_flat"])
def test_each_response_fails_on_some_other_base(base, packing_scenario_factory):
    """The response right for ``base`` fails on at least one other base."""
    response = packing.EXPERT_RESPONSE[base]
    results = {}
    for other in OTHER_BASES[base]:
        loop = _loop(packing_scenario_factory(other),
                     lambda st: packing.ScriptedPackingPolicy(st.scene, response=response))
        results[other] = loop.run(SEEDS[0])
    failed = {b: o.reason for b, o in results.items() if not o.success}
    assert failed, f"response {response!r} of {base} succeeded everywhere: {results}"


def test_responses_exclude_each_other_on_the_slanted_pair(packing_scenario_factory):
    """Hard and soft slanted need opposite responses (audio will tell them apart)."""
    push_on_hard = _loop(packing_scenario_factory("hard_slanted"),
                         lambda st: packing.ScriptedPackingPolicy(st.scene, response="push")).run(101)
    avoid_on_soft = _loop(packing_scenario_factory("soft_slanted"),
                          lambda st: packing.ScriptedPackingPolicy(st.scene, response="avoid_back")).run(101)
    assert not push_on_hard.success and not avoid_on_soft.success


def test_pushing_on_the_hard_wedge_fails_only_seconds_after_the_touch(packing_scenario_factory):
    """How long a policy may push on the hard wedge before it must slide: the wedge deflects
    the compliant arm (the TCP drifts +x down the slope while it descends), so the load grows
    by only ~0.2 N a tick. An expert that slides only once the load passes 5 N, more than 1.5 s
    after the first touch, still inserts; one that waits for 8 N pushes until the peg tilts
    past the limit, at a load of 6-8 N. A policy that reads the wedge from touch a second after
    touching it therefore passes without the click (docs/reproduce.md, session 23)."""
    sc = packing_scenario_factory("hard_slanted")
    runs = {thr: _expert_episode(sc, SEEDS[0], contact_threshold=thr, response_noise_prob=0.0,
                                 hesitation_prob=0.0) for thr in (5.0, 8.0)}
    late, too_late = runs[5.0], runs[8.0]
    assert late[0].success, late[0]
    force = late[1]["privileged.force"]
    touch, react = np.flatnonzero(force > 0.05)[0], np.flatnonzero(force > 5.0)[0]
    assert react - touch > 15, f"the load reached 5 N {react - touch} ticks after the first touch"
    p_WT = late[1]["observation.state.tcp_pose"][:, :3]
    assert p_WT[react, 0] - p_WT[touch, 0] > 2e-3  # deflected +x down the slope (4.2 mm), no x command
    assert (late[2][touch:react, :2] == 0).all()
    assert not too_late[0].success and too_late[0].reason == "object_tilted", too_late[0]
    assert 6.0 < too_late[1]["privileged.force"].max() < 8.0


def test_expert_rejects_bad_settings(packing_scenario_factory):
    scene = build_station(packing_scenario_factory("back_flat")).scene
    for kw, fragment in (({"slide_load": (5.0, 1.0)}, r"slide_load must be \(low, high\)"),
                         ({"align_noise": -0.001}, "align_noise must be >= 0 m, got -0.001"),
                         ({"response": "wiggle"}, "unknown response 'wiggle'; allowed: "),
                         ({"response_noise_prob": 1.5}, r"response_noise_prob must be in \[0, 1\], got 1.5"),
                         ({"response_noise_ticks": 0}, r"response_noise_ticks must be a whole number >= 1 .*got 0"),
                         ({"response_noise_ticks": (5, 2)}, r"1 <= low <= high, got \(5, 2\)"),
                         ({"response_noise_ticks": 2.5}, "got 2.5"),
                         ({"wrong_way": "sideways"}, "unknown wrong_way 'sideways'; allowed: confusable, any"),
                         ({"hesitation_prob": -0.1}, r"hesitation_prob must be in \[0, 1\], got -0.1"),
                         ({"hesitation_ticks": (0, 4)}, r"hesitation_ticks must be a whole number >= 1")):
        with pytest.raises(ValueError, match=fragment):
            packing.ScriptedPackingPolicy(scene, **kw)


def _expert_episode(scenario, seed: int, **expert_kw):
    """One expert episode recorded: (outcome, arrays, labels, executed actions as ints)."""
    from mulsa_drake.data.recorder import EpisodeRecorder

    loop = _loop(scenario, lambda st: packing.make_expert(st, noise_prob=0.0, **expert_kw))
    rec = EpisodeRecorder(loop)
    outcome = loop.run(seed, on_tick=rec.on_tick, observers=rec.observers())
    arrays = rec.arrays()
    return outcome, arrays, arrays["action"].astype(int), arrays["action.executed"].astype(int)


@pytest.mark.parametrize("wrong_way, lo, hi", [("confusable", 3, 6), ("any", 10, 15), ("+x", 3, 6)])
def test_dart_perturbed_response_runs_and_the_label_stays_the_experts(wrong_way, lo, hi,
                                                                      packing_scenario_factory):
    """A perturbed response goes a wrong lateral way for ``response_noise_ticks`` ticks
    (drawn from lo-hi; 10-15 is up to 1.5 s) while the label (``expert_action``, what the
    recorder stores as ``action``) is the expert's slide -x off the back shelf; the expert
    still inserts, its way back under the same light load. The confusable wrong way is the
    left shelf's response, -y (after 10-15 ticks of it the peg, 5-7.5 mm further -y, tilts
    on the way back: seed 100)."""
    outcome, arrays, lab, ex = _expert_episode(packing_scenario_factory("back_flat"), SEEDS[0],
                                               response_noise_prob=1.0, response_noise_ticks=(lo, hi),
                                               wrong_way=wrong_way)
    assert outcome.success, outcome
    differ = np.flatnonzero((lab != ex).any(1))
    k = differ[0]
    n = int(np.argmax(np.diff(np.append(differ, -1)) != 1)) + 1  # the first run of perturbed ticks
    assert lo <= n <= hi and differ[:n].tolist() == list(range(k, k + n))
    assert (lab[k:k + n, :2] == [-1, 0]).all()  # the label: the back-flat response
    wrong = ex[k, :2]
    assert (ex[k:k + n, :2] == wrong).all() and np.abs(wrong).sum() == 1 and tuple(wrong) != (-1, 0)
    if wrong_way == "confusable":
        assert tuple(wrong) == (0, -1)
    if wrong_way == "+x":
        assert tuple(wrong) == (1, 0)  # a named direction, whatever the base
    # The wrong way keeps the light load (the regulation is the expert's) and the peg upright.
    assert arrays["privileged.force"][k:k + n].max() < 10.0
    assert arrays["privileged.tilt_deg"][k:k + n].max() < 5.0
    np.testing.assert_array_equal(ex[:, 2], lab[:, 2])  # the load regulation is the expert's
    assert lab[k - 1].tolist() == [0, 0, -1]  # the response's first tick: descending until then
    # Without perturbations the label is what ran.
    _, _, lab, ex = _expert_episode(packing_scenario_factory("back_flat"), SEEDS[0],
                                    response_noise_prob=0.0, hesitation_prob=0.0)
    np.testing.assert_array_equal(lab, ex)


def test_a_hesitation_holds_still_on_the_shelf_with_the_response_as_label(packing_scenario_factory):
    """A hesitation holds the arm still for ``hesitation_ticks`` ticks at the first contact
    with the left shelf while the label is already the response (slide -y): the peg stays
    pressed on the shelf (the load the grasp carries stays above 1 N, so touch carries the
    contact through the pause) without moving laterally, and the expert then inserts."""
    lo, hi = 4, 6
    outcome, arrays, lab, ex = _expert_episode(packing_scenario_factory("left_flat"), SEEDS[1],
                                               response_noise_prob=0.0, hesitation_prob=1.0,
                                               hesitation_ticks=(lo, hi))
    assert outcome.success, outcome
    differ = np.flatnonzero((lab != ex).any(1))
    k, n = differ[0], len(differ)
    assert lo <= n <= hi and differ.tolist() == list(range(k, k + n))  # one pause, at one contact
    assert (ex[k:k + n] == 0).all()  # still
    assert (lab[k:k + n, :2] == [0, -1]).all()  # the label: the left-flat response
    assert lab[k - 1].tolist() == [0, 0, -1]  # descending until the contact
    force = arrays["privileged.force"][k:k + n]
    assert force.min() > 1.0 and force.max() < 10.0  # pressed on the shelf throughout, lightly
    assert arrays["privileged.tilt_deg"][k:k + n].max() < 5.0
    p_WT = arrays["observation.state.tcp_pose"][:, :3]  # measured TCP position at each tick
    assert np.abs(p_WT[k + n, :2] - p_WT[k, :2]).max() < 1e-3  # no lateral move in the pause
    assert np.abs(p_WT[k + n + 6, 1] - p_WT[k + n, 1]) > 2e-3  # then the slide -y (0.5 mm a tick)


def test_each_base_has_its_own_start_poses(packing_scenario_factory):
    """Demonstrations 0..9 of the four bases start from 40 different poses (the paper's
    random starts), not from the same 10 per base; and a seed's start is reproducible."""
    offsets = []
    for base in OTHER_BASES:
        st = build_station(packing_scenario_factory(base))
        task = packing.PackingTask(st.scenario)
        for seed in range(10):
            _, info = task.start_pose(st, seed)
            offsets.append(tuple(np.round(info["start_offset_xy"], 6)))
        assert task.start_pose(st, 3)[1] == task.start_pose(st, 3)[1]
    assert len(set(offsets)) == 40


@pytest.mark.parametrize("base", ["back_flat", "left_flat"])
def test_diagonal_escape_fails_on_both_flat_bases(base, packing_scenario_factory):
    """Without knowing which flat bump it is on, a diagonal slide (-x, -y) would clear
    either shelf; the corner block makes it fail, so only touch's answer works."""
    loop = _loop(packing_scenario_factory(base),
                 lambda st: packing.ScriptedPackingPolicy(st.scene, response="avoid_front_right"))
    outcome = loop.run(SEEDS[2])
    assert not outcome.success, outcome
    assert outcome.info["depth"] < 0.03  # it never got past the shelf's level (25 mm)


@pytest.mark.parametrize("base", ["hard_slanted", "back_flat"])
def test_expert_feels_its_way_with_contact_in_every_observation(base, packing_scenario_factory):
    """The avoid response slides along the bump under a light, regulated load, so the
    contact shows in every 0.5 s observation of the manoeuvre (touch and sound carry
    it), and it ends when the object slides off the bump's edge."""
    loop = _loop(packing_scenario_factory(base), packing.make_expert)
    loads, phases = [], []

    def on_tick(ctx):
        port = loop.station.diagram.GetOutputPort("object.force_W")
        loads.append(float(np.linalg.norm(port.Eval(loop.station.diagram.GetMyContextFromRoot(ctx)))))
        mem = loop.policy.GetMyContextFromRoot(ctx).get_abstract_state(0).get_value()
        phases.append(mem["phase"])

    outcome = loop.run(SEEDS[3], on_tick=on_tick)
    assert outcome.success, outcome
    loads, phases = np.array(loads), np.array(phases)
    slide = np.flatnonzero(phases == packing.SLIDE)
    assert len(slide) >= 10, "the expert never slid along the bump"
    # One slide, or several when the object met the bump again after a release (the
    # expert resumes; a DART-perturbed start can leave the object mid-slope at release).
    runs = np.split(slide, np.flatnonzero(np.diff(slide) > 1) + 1)
    for run in runs:
        during = loads[run[0]:run[-1] - 2]  # up to the release ticks
        assert during.max() < 8.0, "the slide pressed far harder than its regulated band"
        in_contact = during > 0.3
        assert in_contact.mean() > 0.9, f"contact lost during the slide: {np.round(during, 2)}"
        gaps = np.diff(np.flatnonzero(np.r_[True, in_contact, True])) - 1
        assert gaps.max() < 5, "a contact-free gap of 0.5 s or more inside the manoeuvre"
    assert len(runs) <= 2
    assert loads[slide[-1] + 1:].max() < 0.5  # off the bump's edge: free insertion


@pytest.mark.parametrize("base", ["left_flat", "back_flat"])
def test_expert_aligns_without_a_limit_cycle(base, packing_scenario_factory):
    """The alignment goes straight to the pocket and stops: with the arm lagging its
    command by a few ticks, a dead band narrower than the overshoot (0.3 mm, before) kept
    the expert circling the target for up to 10 s, labels no camera frame can explain."""
    loop = _loop(packing_scenario_factory(base), lambda st: packing.make_expert(st, noise_prob=0.0, align_noise=0.0))
    for seed in (2, 7):
        actions, phases = [], []

        def on_tick(ctx, phases=phases, actions=actions):
            mem = loop.policy.GetMyContextFromRoot(ctx).get_abstract_state(0).get_value()
            phases.append(mem["phase"])
            actions.append(loop.policy.GetMyContextFromRoot(ctx).get_discrete_state(0).value().copy())

        outcome = loop.run(seed, on_tick=on_tick)
        assert outcome.success, outcome
        a = np.array(actions)[np.array(phases) == packing.ALIGN][:, :2]
        step = loop.station.scenario.packing.step
        dx, dy = np.abs(outcome.info["start_offset_xy"])
        for axis, d in ((0, dx), (1, dy)):
            moves = a[:, axis][a[:, axis] != 0]
            reversals = int(np.sum(np.diff(moves) != 0))
            assert reversals <= 1, f"seed {seed} axis {axis}: {reversals} reversals"
            assert len(moves) * step <= d + 8 * step, f"seed {seed} axis {axis}: path {len(moves) * step} m"
        assert len(a) * step <= max(dx, dy) + 10 * step


@pytest.mark.parametrize("base, should_pass", [
    ("hard_slanted", False), ("back_flat", False), ("left_flat", False), ("soft_slanted", True),
    ("real_objects", False),
])
def test_blind_straight_down_policy(base, should_pass, packing_scenario_factory):
    loop = _loop(packing_scenario_factory(base),
                 lambda st: packing.ScriptedPackingPolicy(st.scene, response="push", react=False))
    outcome = loop.run(SEEDS[1])
    assert outcome.success == should_pass, outcome


def test_real_objects_expert_avoids_the_hard_and_squeezes_the_soft(packing_scenario_factory):
    """In the crowded box the glass meets the hard plastic plate first (move away from it)
    and then squeezes the soft stuffed toy: the load it feels at the end is the toy's.
    The expert feels its way off the plate (``hard_avoid="slide"``): the glass stays on it
    under the light load through the lateral manoeuvre, so touch and sound carry the
    manoeuvre and its end (the glass dropping off the plate's edge) as on the printed bases.
    The old back-off-and-shift moved 20 mm (4 s, longer than the policies' 3 s window)
    out of contact, and the learned policies did not know where to stop."""
    scenario = packing_scenario_factory("real_objects")
    contact_share = {}
    for mode in ("slide", "back_off"):
        loop = _loop(scenario, lambda st, mode=mode: packing.make_expert(st, hard_avoid=mode))
        out, force, phases = _run_logging_load_and_phase(loop, SEEDS[2])
        assert out.success, (mode, out)
        mem = loop.policy.GetMyContextFromRoot(loop.context).get_abstract_state(0).get_value()
        assert mem["avoided"] == ("plastic_plate",)
        assert out.info["tip_offset_xy"][1] < -0.015  # moved to the -y side, away from the plate
        assert force.max() < loop.task.params.force_limit
        lateral = np.isin(phases, (packing.SLIDE, packing.SHIFT))
        assert lateral.sum() * scenario.packing.step >= 0.015  # the way off the plate, m
        contact_share[mode] = float(np.mean(force[lateral] > 0.05))
    assert contact_share["slide"] >= 0.8, contact_share
    assert contact_share["back_off"] <= 0.1, contact_share


def _run_logging_load_and_phase(loop, seed):
    """One episode; the felt load (N) and the expert's phase at every tick."""
    rows = []

    def tick(ctx):
        mem = loop.policy.GetMyContextFromRoot(ctx).get_abstract_state(0).get_value()
        rows.append((loop.task.measure(loop.station, ctx)["force"], mem["phase"]))

    out = loop.run(seed, on_tick=tick)
    return out, np.array([f for f, _ in rows]), np.array([p for _, p in rows])


def test_unknown_hard_avoid_mode_is_refused(packing_scenario_factory):
    st = build_station(packing_scenario_factory("real_objects"))
    with pytest.raises(ValueError, match="unknown hard_avoid 'jump'; allowed: slide, back_off"):
        packing.make_expert(st, hard_avoid="jump")


def test_run_packing_json_contract():
    out = subprocess.run(
        [sys.executable, "-m", "mulsa_drake.cli", "run", "packing", "--base", "left_flat",
         "--seed", "3", "--no-camera", "--json"],
        capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stdout
    record = json.loads(lines[0])
    assert {"task", "base", "seed", "success", "reason", "duration", "sim_time"} <= set(record)
    assert record["task"] == "packing" and record["base"] == "left_flat" and record["seed"] == 3
    assert record["success"] is True and record["reason"] == "inserted"


@pytest.mark.parametrize("args, fragment", [
    (["--base", "round_hole"], "invalid choice: 'round_hole'"),
    (["--seed", "-4"], "seed must be a non-negative integer, got -4"),
    (["--seed", "x"], "seed must be a non-negative integer"),
])
def test_run_packing_bad_input(args, fragment):
    out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "run", "packing", *args],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert fragment in out.stderr
    assert "Traceback" not in out.stderr


def test_run_packing_malformed_yaml(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("packing: [1,\n")
    out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "run", "packing", "--scenario", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "malformed YAML" in out.stderr and "Traceback" not in out.stderr


def test_help_explains_itself():
    for args in (["--help"], ["run", "--help"], ["run", "packing", "--help"]):
        out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", *args],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "usage: mulsa" in out.stdout
    out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "run", "packing", "--help"],
                         capture_output=True, text=True, timeout=60)
    for flag in ("--base", "--seed", "--meshcat", "--replay", "--json"):
        assert flag in out.stdout


def test_run_packing_live_meshcat_and_html_replay(tmp_path):
    """--meshcat serves a live view (real time) and --replay writes a self-contained page."""
    yaml = tmp_path / "short.yaml"
    yaml.write_text("packing:\n  time_limit: 1.5\ncamera:\n  enabled: false\n")
    replay = tmp_path / "replay.html"
    out = subprocess.run(
        [sys.executable, "-m", "mulsa_drake.cli", "run", "packing", "--scenario", str(yaml), "--meshcat",
         "--replay", str(replay), "--json"],
        capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
    )
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    assert record["reason"] == "timeout" and record["sim_time"] == pytest.approx(1.5)
    assert record["duration"] >= 1.4  # paced at real time for the live view
    html = replay.read_text()
    assert html.startswith("<!DOCTYPE html>") or "<html" in html[:200]
    assert "meshcat" in html.lower() and len(html) > 100_000
