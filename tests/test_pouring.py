"""Pouring: the bead model on its own (fast), the scale, the bead sound, the grasp's feel,
the information design, the scripted expert, bad input and the CLI contract."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from mulsa_drake import geometry as g
from mulsa_drake.config import ConfigError, Scenario
from mulsa_drake.modelgen import pouring_materials
from mulsa_drake.paths import add_model_packages, model_url
from mulsa_drake.sensors.microphone import AddContactMicrophone, ContactMicrophoneConfig
from mulsa_drake.station import build_station
from mulsa_drake.tasks import pouring
from mulsa_drake.tasks.beads import (
    BeadFlow,
    ElectronicScale,
    OutflowModel,
    air_column_frequency,
    fill_height,
)
from mulsa_drake.tasks.common import EpisodeLoop

BEADS = Scenario().pouring.beads
MODEL = OutflowModel(BEADS)
X_WF = RigidTransform([g.SCALE_POSITION_W[0], g.SCALE_POSITION_W[1], g.SCALE_SIZE[2] + g.CUP_BOTTOM])
EXPERT_SEEDS = (0, 1, 2)


# --------------------------------------------------------------------------------------
# A bench rig: the bead model driven by a scripted tilt, without the robot


class _CupPoses(LeafSystem):
    """``body_poses`` for the bead model: [held cup, fixed cup]. The held cup follows
    ``tilt(t)`` held by the TCP at the pouring height, its stream aligned over the fixed
    cup (plus ``misalign(t)`` m along x)."""

    def __init__(self, tilt, misalign=lambda t: 0.0):
        super().__init__()
        self._tilt, self._mis = tilt, misalign
        self.DeclareAbstractOutputPort("body_poses", lambda: AbstractValue.Make([RigidTransform()] * 2),
                                       self._calc)

    def _calc(self, context, output):
        t = context.get_time()
        th = self._tilt(t)
        lip = pouring.lip_in_tcp_W(th)
        p_F = X_WF.translation()
        X_WT = pouring.tcp_pose(th, [p_F[0] - lip[0] - 0.006 + self._mis(t), p_F[1], g.POUR_TCP_HEIGHT])
        output.set_value([X_WT @ pouring.X_OT().inverse(), X_WF])


class _Rig:
    def __init__(self, tilt, m0=100.0, *, misalign=lambda t: 0.0, microphone=False, noise_floor=0.0,
                 scale_lag=0.4):
        builder = DiagramBuilder()
        poses = builder.AddSystem(_CupPoses(tilt, misalign))
        self.beads = builder.AddSystem(BeadFlow(BEADS, 0, 1, m0))
        builder.Connect(poses.get_output_port(), self.beads.get_input_port())
        self.scale = builder.AddSystem(ElectronicScale(scale_lag, 0.1, BEADS.update_period))
        builder.Connect(self.beads.GetOutputPort("scale_load_g"), self.scale.get_input_port())
        self.mic = None
        if microphone:
            plant, sg = AddMultibodyPlantSceneGraph(builder, 0.01)
            parser = Parser(plant)
            add_model_packages(parser.package_map())
            parser.AddModels(url=model_url("pouring/fixed_cup.sdf"))
            plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("fixed_cup"), X_WF)
            plant.Finalize()
            mapping = {k: v for k, v in pouring_materials().items() if k.startswith("fixed_cup::")}
            self.mic = AddContactMicrophone(builder, plant, "fixed_cup", scene_graph=sg, material_lookup=mapping,
                                            config=ContactMicrophoneConfig(noise_floor=noise_floor))
            builder.Connect(self.beads.GetOutputPort("excitation"), self.mic.GetInputPort("external_excitation"))
        self.diagram = builder.Build()
        self.sim = Simulator(self.diagram)
        self.ctx = self.sim.get_mutable_context()
        self.sim.Initialize()

    def out(self, system, port) -> float:
        return float(system.GetOutputPort(port).Eval(system.GetMyContextFromRoot(self.ctx))[0])

    def run(self, duration, every=None):
        """Advances block by block; yields (t, masses, scale, audio block) each block."""
        dt = BEADS.update_period
        n0 = int(round(self.ctx.get_time() / dt))
        for k in range(n0 + 1, n0 + int(round(duration / dt)) + 1):
            self.sim.AdvanceTo(k * dt)
            m = self.beads.masses_g(self.beads.GetMyContextFromRoot(self.ctx))
            audio = None
            if self.mic is not None:
                audio = self.mic.GetOutputPort("audio").Eval(self.mic.GetMyContextFromRoot(self.ctx)).copy()
            yield k * dt, m, self.out(self.scale, "mass_g"), audio


def _ramp(theta0, rate, t0=0.0, hold_after=None):
    """Tilt theta0 until t0, then rising at ``rate`` rad/s (held after ``hold_after`` s)."""
    def tilt(t):
        tt = max(0.0, t - t0)
        if hold_after is not None:
            tt = min(tt, hold_after)
        return theta0 + rate * tt
    return tilt


# --------------------------------------------------------------------------------------
# The bead model


def test_threshold_tilt_is_smaller_for_the_fuller_cup():
    th60, th100 = (math.degrees(MODEL.threshold_tilt(m * 1e-3)) for m in (60, 100))
    assert th100 < th60 - 10.0, (th100, th60)
    assert BEADS.repose_deg < th100 < th60 < 90.0
    # More mass, smaller threshold, all the way.
    ths = [MODEL.threshold_tilt(m * 1e-3) for m in range(10, 140, 10)]
    assert all(a > b for a, b in zip(ths, ths[1:]))


@pytest.mark.parametrize("m0", [60.0, 100.0])
def test_no_flow_below_the_threshold_tilt_and_flow_above(m0):
    th = MODEL.threshold_tilt(m0 * 1e-3)
    below = _Rig(lambda t: th - math.radians(1.0), m0)
    assert all(m["held"] == m0 and m["in_flight"] == 0 for _, m, _, _ in below.run(2.0))
    just_above = _Rig(lambda t: th + math.radians(2.0), m0)
    assert list(just_above.run(2.0))[-1][1]["held"] < m0  # it trickles (once D_eff > k d)
    above = _Rig(lambda t: th + math.radians(4.0), m0)
    masses = [m for _, m, _, _ in above.run(2.0)]
    assert masses[-1]["held"] < m0 - 0.5 and masses[-1]["landed"] > 0.3
    assert masses[-1]["spilled"] == 0.0


def test_mass_is_conserved_at_every_step_including_spill():
    """A pour whose stream wanders off the cup half way: held + in flight + landed + spilled
    stays the initial mass to 0.01 g at every 10 ms step, and the spill is counted."""
    m0 = 100.0
    th = MODEL.threshold_tilt(m0 * 1e-3)
    rig = _Rig(_ramp(th - 0.02, 0.04), m0, misalign=lambda t: 0.0 if t < 4.0 else 0.05)
    for _, m, _, _ in rig.run(9.0):
        total = m["held"] + m["in_flight"] + m["landed"] + m["spilled"]
        assert abs(total - m0) < 0.01, m
    assert m["landed"] > 2.0 and m["spilled"] > 2.0


def test_scale_reads_the_landed_mass_after_its_lag():
    m0 = 100.0
    th = MODEL.threshold_tilt(m0 * 1e-3)
    rig = _Rig(_ramp(th - 0.02, 0.04), m0)
    log = list(rig.run(4.0))
    t_now, m_now, s_now, _ = log[-1]
    assert m_now["landed"] > 3.0
    assert s_now < m_now["landed"] + m_now["in_flight"] - 0.3  # lags behind while pouring
    # Stop the flow: tilt back well below the threshold.
    rig2 = _Rig(lambda t: th - 0.02 + 0.04 * min(t, 3.0) - (0.0 if t < 3.0 else 0.3), m0)
    log = list(rig2.run(6.0))
    t_end, m_end, s_end, _ = log[-1]
    assert m_end["in_flight"] == 0 and m_end["landed"] > 1.0
    assert abs(s_end - m_end["landed"]) <= 0.1 + 1e-9  # reading = landed, to the resolution


def test_scale_lag_is_first_order():
    builder = DiagramBuilder()
    src = builder.AddSystem(ConstantVectorSource([10.0]))
    scale = builder.AddSystem(ElectronicScale(0.4, 0.1, 0.01))
    builder.Connect(src.get_output_port(), scale.get_input_port())
    sim = Simulator(builder.Build())
    ctx = sim.get_mutable_context()
    readings = {}
    for t in (0.2, 0.4, 1.2, 2.0):
        sim.AdvanceTo(t)  # the update at t itself is still pending: the reading of time t
        readings[t] = scale.get_output_port().Eval(scale.GetMyContextFromRoot(ctx))[0]
    for t, r in readings.items():
        assert r == pytest.approx(10.0 * (1 - math.exp(-t / 0.4)), abs=0.11), (t, r)
    assert all(abs(r * 10 - round(r * 10)) < 1e-9 for r in readings.values())  # 0.1 g steps


def _rms(blocks):
    x = np.concatenate(blocks) if blocks else np.zeros(1)
    return float(np.sqrt(np.mean(x * x)))


def test_bead_sound_is_silent_without_flow_and_grows_with_the_flow():
    m0 = 100.0
    th = MODEL.threshold_tilt(m0 * 1e-3)
    quiet = _Rig(lambda t: th - 0.05, m0, microphone=True)
    assert _rms([a for *_, a in quiet.run(1.0)]) == 0.0  # no noise floor configured here
    levels, flows = [], []
    for rate in (0.01, 0.04):  # tilting slowly vs at the full action rate: steady flows
        rig = _Rig(_ramp(th, rate), m0, microphone=True)
        log = list(rig.run(5.0))
        blocks = [a for t, _, _, a in log if t > 3.0]
        levels.append(_rms(blocks))
        flows.append((log[-1][1]["landed"] - [m for t, m, _, _ in log if t > 3.0][0]["landed"]) / 2.0)
    assert flows[1] > 1.5 * flows[0] > 0
    assert levels[1] > 1.2 * levels[0] > 1e-4
    # And the sound stops when the flow stops (the resonances ring down within 0.1 s).
    stop = _Rig(lambda t: th + (0.04 * t if t < 2.0 else 0.08 - 0.5), m0, microphone=True)
    log = list(stop.run(3.0))
    late = [a for t, m, _, a in log if t > 2.5]
    assert all(m["in_flight"] == 0 for t, m, _, _ in log if t > 2.5)
    assert _rms(late) < 1e-6


def _dominant_frequency(x, fs, lo=400.0, hi=3000.0):
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    f = np.fft.rfftfreq(len(x), 1.0 / fs)
    spec = np.convolve(spec, np.ones(9) / 9, mode="same")  # smooth the Poisson texture
    band = (f >= lo) & (f <= hi)
    return float(f[band][np.argmax(spec[band])])


def test_bead_sound_pitch_rises_as_the_fixed_cup_fills():
    m0 = 100.0
    th = MODEL.threshold_tilt(m0 * 1e-3)
    rig = _Rig(_ramp(th, 0.06), m0, microphone=True)
    log = list(rig.run(13.0))
    fs = 44100
    pitches, expected = [], []
    for t0 in (2.0, 4.5, 7.0, 9.5, 12.0):
        sel = [(m, a) for t, m, _, a in log if t0 <= t < t0 + 1.0]
        pitches.append(_dominant_frequency(np.concatenate([a for _, a in sel]), fs))
        landed = 1e-3 * sel[len(sel) // 2][0]["landed"]
        expected.append(air_column_frequency(BEADS, fill_height(landed, BEADS)))
    assert all(b > a for a, b in zip(pitches, pitches[1:])), pitches
    assert np.allclose(pitches, expected, rtol=0.04), (pitches, expected)
    assert log[-1][1]["landed"] > 35.0


def test_open_loop_schedule_tuned_for_60_g_misses_with_100_g():
    """The schedule (tilt at the full rate for N ticks, then back) that pours 40 g from
    60 g pours far more from 100 g: its flow starts ~16 deg earlier."""
    theta0 = math.radians(38.5)

    def poured(m0, n_up):
        t_up = n_up / 10.0

        def tilt(t):
            return theta0 + 0.04 * min(t, t_up) - 0.012 * max(0.0, t - t_up)

        rig = _Rig(tilt, m0)
        return list(rig.run(t_up + 8.0))[-1][1]["landed"]

    lo, hi = 200, 280  # ticks; bisection on the 60 g pour
    for _ in range(6):
        mid = (lo + hi) // 2
        if poured(60.0, mid) < 40.0:
            lo = mid
        else:
            hi = mid
    n = lo if abs(poured(60.0, lo) - 40.0) < abs(poured(60.0, hi) - 40.0) else hi
    assert abs(poured(60.0, n) - 40.0) < 1.0
    assert abs(poured(100.0, n) - 40.0) > 5.0  # (measured: ~80 g: the flow starts earlier, ends alike)


def test_placement_jitter_re_places_the_fixed_cup_between_demonstrations():
    """Demonstrations may put the fixed cup back within +-jitter (a person re-places it after
    emptying it); the start's tilt and offset and the test trials' shift do not change."""
    def starts(jitter, test=False, n=20, m0=60.0):
        sc = Scenario(task="pouring")
        sc.pouring.initial_mass_g, sc.pouring.placement_jitter, sc.pouring.test_trial = m0, jitter, test
        task = pouring.PouringTask(sc.validate())
        return sc, task, [task.start(None, s) for s in range(n)]

    _, _, fixed = starts(0.0)
    sc, task, jittered = starts(0.01)
    assert all(a["fixed_cup_shift"] == 0.0 for a in fixed)
    shifts = np.array([b["fixed_cup_shift"] for b in jittered])
    assert np.all(np.abs(shifts) <= 0.01) and shifts.max() - shifts.min() > 0.01
    for a, b in zip(fixed, jittered, strict=True):
        assert (a["start_tilt_deg"], a["start_offset"]) == (b["start_tilt_deg"], b["start_offset"])
    assert starts(0.0, test=True)[2] == starts(0.01, test=True)[2]
    # A seed's start is the scene's, the same for both initial masses (paired), so nothing
    # in view tells a 60 g demonstration or trial from a 100 g one; the person's variations
    # (reaction lag, stop bias, ...) are drawn per mass.
    n_seeds = 8
    for test in (False, True):
        by_mass = [starts(0.01, test, n_seeds, m0)[2] for m0 in (60.0, 100.0)]
        assert by_mass[0] == by_mass[1]
        assert len({round(b["fixed_cup_shift"], 9) for b in by_mass[0]}) == n_seeds
    # The plant puts the cup (and its scale) there.
    sc.camera.enabled = False
    st = build_station(sc)
    root = st.diagram.CreateDefaultContext()
    pctx = st.plant.GetMyContextFromRoot(root)
    x = []
    for seed in (0, 6):
        task.reset(st, root, seed)
        x.append(st.plant.EvalBodyPoseInWorld(pctx, st.scene.fixed_body).translation()[0])
    assert x[1] - x[0] == pytest.approx(shifts[6] - shifts[0], abs=1e-9)
    sc.pouring.placement_jitter = 0.05
    with pytest.raises(ConfigError, match=r"pouring.placement_jitter=0.05 m must be in \[0, 0.03\]"):
        sc.validate()


# --------------------------------------------------------------------------------------
# Configuration errors


@pytest.mark.parametrize("field, value, fragment", [
    ("initial_mass_g", 0.0, "pouring.initial_mass_g=0.0 g is out of range: allowed (0, "),
    ("initial_mass_g", -5.0, "pouring.initial_mass_g=-5.0 g is out of range"),
    ("initial_mass_g", 500.0, "pouring.initial_mass_g=500.0 g is out of range: allowed (0, 147.8] g"),
    ("target_mass_g", 120.0, "pouring.target_mass_g=120.0 g is out of range: allowed (0, 100] g"),
    ("target_mass_g", 0.0, "pouring.target_mass_g=0.0 g is out of range"),
])
def test_bad_pouring_input_is_rejected(field, value, fragment):
    sc = Scenario()
    sc.task = "pouring"
    setattr(sc.pouring, field, value)
    with pytest.raises(ConfigError) as e:
        sc.validate()
    assert fragment in str(e.value)


def test_cli_bad_pouring_input():
    out = subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "run", "pouring", "--initial-mass", "30"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "pouring.target_mass_g=40.0 g is out of range: allowed (0, 30] g" in out.stderr
    assert "Traceback" not in out.stderr


# --------------------------------------------------------------------------------------
# The station: the scene, the grasp's feel, the expert


def _scenario(m0, *, test_trial=True):
    sc = Scenario()
    sc.task = "pouring"
    sc.camera.enabled = False
    sc.pouring.initial_mass_g = m0
    sc.pouring.test_trial = test_trial
    return sc.validate()


def _shear(st, ctx):
    """|mean tangential marker displacement| of the left pad (mm): tracks the net shear."""
    md = st.diagram.GetOutputPort("gelsight_left.marker_displacement").Eval(st.diagram.GetMyContextFromRoot(ctx))
    u = np.asarray(md).reshape(-1, 3)[:, :2]
    return float(np.linalg.norm(u.mean(axis=0)))


@pytest.fixture(scope="module")
def expert_runs():
    """Three expert test trials (fixed cup shifted) per initial mass, with per-tick logs."""
    runs = {}
    for m0 in (60.0, 100.0):
        st = build_station(_scenario(m0))
        loop = EpisodeLoop(st, pouring.make_expert(st), pouring.PouringTask(st.scenario))
        for seed in EXPERT_SEEDS:
            log = []

            def tick(ctx, st=st, loop=loop, log=log):
                m = loop.task.measure(st, ctx)
                pctx = st.plant.GetMyContextFromRoot(ctx)
                m["plant_cup_mass_g"] = 1e3 * st.scene.object_body.get_mass(pctx)
                m["shear_mm"] = _shear(st, ctx)
                m["t"] = ctx.get_time()
                log.append(m)

            runs[(m0, seed)] = (loop.run(seed, on_tick=tick), log)
    return runs


def test_pouring_station_ports_and_scene():
    st = build_station(_scenario(100.0, test_trial=False))
    _, outputs = st.port_names()
    for name in ["scale.mass_g", "object.force_W", "microphone.audio", "gelsight_left.marker_displacement"] + [
            f"beads.{p}" for p in pouring.BEAD_PORTS]:
        assert name in outputs, name
        import mulsa_drake.station as station_module

        assert f"``{name}``" in station_module.__doc__, name
    assert st.scene.microphone_body.name() == "fixed_cup"
    mic = st.systems["microphone"]
    ctx = st.diagram.CreateDefaultContext()
    assert mic.GetInputPort("external_excitation").HasValue(mic.GetMyContextFromRoot(ctx))  # the beads
    assert st.scene.materials["fixed_cup::wall_00"] == "plastic_plate"
    # The held cup's nominal payload (for the arm's gravity feed-forward) includes the beads.
    assert st.scene.held_object_mass == pytest.approx(g.HELD_CUP_MASS + 0.1)


@pytest.mark.parametrize("m0", [60.0, 100.0])
def test_expert_meets_its_error_bound(expert_runs, m0):
    for seed in EXPERT_SEEDS:
        out, _ = expert_runs[(m0, seed)]
        assert out.reason in ("poured", "off_target"), (seed, out.reason, out.info)
        assert out.info["error_g"] <= 1.5, (m0, seed, out.info)
        assert out.info["spilled_g"] == 0.0
        assert out.info["in_flight_g"] == 0.0 and out.info["fixed_cup_shift"] != 0.0


def test_station_conserves_mass_and_the_plant_carries_the_beads(expert_runs):
    for (m0, _seed), (_out, log) in expert_runs.items():
        for m in log:
            assert abs(m["held_g"] + m["in_flight_g"] + m["poured_g"] + m["spilled_g"] - m0) < 0.01
            # The plant's cup mass follows the bead model (updated at 50 Hz: within 0.02 s of flow).
            assert abs(m["plant_cup_mass_g"] - (1e3 * g.HELD_CUP_MASS + m["held_g"])) < 0.2
        final = log[-1]
        assert abs(final["scale_g"] - final["poured_g"]) <= 0.1 + 1e-9


def test_marker_shear_decreases_as_the_held_cup_empties(expert_runs):
    """The gel pads carry the cup's weight: the net shear of the markers falls with the
    mass left in the cup (binned every 8 g while pouring from 100 g)."""
    out, log = expert_runs[(100.0, EXPERT_SEEDS[0])]
    bins = {}
    for m in log:
        if m["t"] > 1.0:
            bins.setdefault(int((100.0 - m["held_g"]) // 8), []).append(m["shear_mm"])
    means = [np.mean(bins[k]) for k in sorted(bins)]
    assert len(means) >= 5
    assert all(b < a for a, b in zip(means, means[1:])), means
    # The weight falls from 130 g to ~90 g (-30 %); the mean marker shear by ~15 %: the
    # torsion about the pad normal (the centre of mass swings with the tilt) adds to it.
    assert means[-1] < 0.9 * means[0]


def test_pouring_on_without_stopping_pours_far_too_much_into_the_cup():
    """What vision alone can do (it sees the cups, not the level): keep the stream over
    the (shifted) fixed cup and tilt on, never knowing when to stop (the expert aiming at
    the whole initial mass, without the demonstrations' tilt-back). The cup tilts about its
    lip, so nearly everything that leaves it lands in the fixed cup: far more than 40 g from
    both initial masses."""
    poured = {}
    for m0 in (60.0, 100.0):
        sc = _scenario(m0)
        sc.gelsight.enabled = sc.microphone.enabled = False
        st = build_station(sc)
        out = EpisodeLoop(st, pouring.make_expert(st, target_mass=m0, tilt_noise_prob=0.0),
                          pouring.PouringTask(sc)).run(EXPERT_SEEDS[0])
        assert out.info["fixed_cup_shift"] != 0.0 and out.info["spilled_g"] < 0.5, out.info
        poured[m0] = out.info["poured_g"]
    assert poured[60.0] > 50.0 and poured[100.0] > 85.0, poured


def test_the_cup_tilts_about_its_lip():
    """phi rotates the TCP about the held cup's pouring lip (fixed in W while tilting)."""
    from mulsa_drake.control.cartesian import CartesianDisplacementCommand

    sc = _scenario(100.0)
    space = pouring.action_space(sc)
    cmd = CartesianDisplacementCommand(space)
    X_WT0 = pouring.tcp_pose(math.radians(38.0), np.array([0.45, 0.0, 0.35]))
    p_TL = pouring.lip_in_tcp()
    for phi in (0.0, 0.3, 0.9):
        X = cmd.pose_of(X_WT0, np.array([0.0, phi]))
        assert np.allclose(X @ p_TL, X_WT0 @ p_TL, atol=1e-12)
    X = cmd.pose_of(X_WT0, np.array([0.01, 0.5]))
    assert np.allclose(X @ p_TL - X_WT0 @ p_TL, [0.01, 0.0, 0.0], atol=1e-12)
    sc.pouring.rotation_pivot = "spout"
    with pytest.raises(ConfigError, match="pouring.rotation_pivot='spout' is unknown; allowed: lip, tcp"):
        sc.validate()


def test_run_pouring_json_contract():
    out = subprocess.run(
        [sys.executable, "-m", "mulsa_drake.cli", "run", "pouring", "--initial-mass", "100", "--seed", "2",
         "--no-camera", "--json"],
        capture_output=True, text=True, timeout=900,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stdout
    record = json.loads(lines[0])
    assert {"task", "initial_mass", "seed", "success", "reason", "duration", "sim_time",
            "poured_g", "error_g", "spilled_g"} <= set(record)
    assert record["task"] == "pouring" and record["initial_mass"] == 100.0 and record["seed"] == 2
    assert record["error_g"] == pytest.approx(abs(record["poured_g"] - 40.0), abs=2e-3)
    assert record["error_g"] <= 1.5 and record["spilled_g"] == 0.0 and record["success"] is True


def test_dart_tilt_back_before_the_flow_keeps_the_experts_label_and_pour():
    """A perturbed pour tilts back for ``tilt_noise_ticks`` ticks before any bead has flowed
    while the label stays the expert's tilt-on (what a policy that returned too early must
    learn); the cup loses no bead meanwhile and the expert still pours within its bound."""
    st = build_station(_scenario(60.0))
    n = pouring.TILT_NOISE_TICKS[0]
    loop = EpisodeLoop(st, pouring.make_expert(st, tilt_noise_prob=1.0, tilt_noise_ticks=n),
                       pouring.PouringTask(st.scenario))
    d = loop.diagram
    rows = []

    def tick(ctx):
        m = loop.task.measure(st, ctx)
        rows.append((*d.GetOutputPort("policy.expert_action").Eval(ctx), *d.GetOutputPort("policy.action").Eval(ctx),
                     m["scale_g"], m["held_g"], m["tilt_deg"]))

    out = loop.run(EXPERT_SEEDS[0], on_tick=tick)
    r = np.asarray(rows)
    assert out.reason in ("poured", "off_target") and out.info["error_g"] <= 1.5, out.info
    np.testing.assert_array_equal(r[:, 0], r[:, 2])  # x: the expert's own throughout
    differ = np.flatnonzero(r[:, 1] != r[:, 3])
    k = differ[0]
    assert differ.tolist() == list(range(k, k + n))  # one burst of n ticks
    assert (r[k:k + n, 1] == 1).all() and (r[k:k + n, 3] == -1).all()
    assert r[k + n - 1, 6] < r[k - 1, 6] - 0.5  # it did tilt back (deg; the arm lags the command) ...
    assert (r[:k + n, 4] == 0).all() and (r[:k + n, 5] == 60.0).all()  # ... before any bead left the cup
    # Unperturbed, the label is what ran.
    plain = pouring.make_expert(st, tilt_noise_prob=0.0)
    assert plain._initial_memory(0)["back_at"] is None


@pytest.mark.parametrize("kw, fragment", [
    ({"tilt_noise_prob": -0.1}, r"tilt_noise_prob must be in \[0, 1\], got -0.1"),
    ({"tilt_noise_ticks": (20, 5)}, r"tilt_noise_ticks must be a whole number >= 1 or \(low, high\) .*got \(20, 5\)"),
    ({"tilt_noise_ticks": True}, "tilt_noise_ticks .*got True")])
def test_pouring_expert_rejects_bad_perturbations(kw, fragment):
    st = build_station(_scenario(100.0, test_trial=False))
    with pytest.raises(ValueError, match=fragment):
        pouring.make_expert(st, **kw)
