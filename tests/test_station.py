"""The station diagram: ports, holding, tracking, limits, grasp (issue: dense-packing station)."""

import numpy as np
import pytest

from mulsa_drake import geometry as g
from mulsa_drake.policies import ActionSequencePolicy
from mulsa_drake.station import build_station
from mulsa_drake.tasks import packing
from mulsa_drake.tasks.common import EpisodeLoop

EXPECTED_INPUTS = ["action", "panda_hand.grip"]
EXPECTED_OUTPUTS = [
    "panda.position_measured", "panda.velocity_estimated", "panda.state_estimated",
    "panda.position_commanded", "panda.tcp_pose_measured", "panda.tcp_pose_commanded",
    "panda_hand.state_measured", "command.displacement", "command.step",
    "camera.rgb_image", "object.force_W", "plant.contact_results", "plant.body_poses",
    "plant.state", "scene_graph.query_object",
] + [f"gelsight_{side}.{p}" for side in ("left", "right")
     for p in ("tactile_image", "pressure_map", "marker_displacement", "contact_wrench")] + [
    "microphone.audio", "microphone.audio_buffer", "microphone.sample_count"]


def test_exported_ports(packing_scenario_factory):
    st = build_station(packing_scenario_factory(camera=True, sensors=True))
    inputs, outputs = st.port_names()
    assert inputs == EXPECTED_INPUTS
    assert sorted(outputs) == sorted(EXPECTED_OUTPUTS)
    # The builder's docstring lists every exported port.
    import mulsa_drake.station as station_module

    for name in inputs + outputs:
        assert f"``{name}``" in station_module.__doc__, name


class _Probe:
    """Runs a fixed action sequence from the packing start pose and logs each tick."""

    def __init__(self, scenario, actions, seed=0, duration=None):
        self.station = build_station(scenario)
        self.task = packing.PackingTask(scenario)
        self.log = []
        k = len(actions)
        self.duration = duration if duration is not None else k / scenario.policy_rate_hz
        outer = self

        class _Task:
            def reset(self, st, ctx, s):
                return outer.task.reset(st, ctx, s)

            def check(self, st, ctx):
                return None

            def time_limit(self, st):
                return outer.duration

        self.loop = EpisodeLoop(self.station, ActionSequencePolicy(actions), _Task())
        self.loop.run(seed, on_tick=self._tick)

    def _tick(self, ctx):
        st = self.station
        sctx = st.diagram.GetMyContextFromRoot(ctx)
        X_WT = st.diagram.GetOutputPort("panda.tcp_pose_measured").Eval(sctx)
        q = st.diagram.GetOutputPort("panda.position_measured").Eval(sctx).copy()
        v = st.diagram.GetOutputPort("panda.velocity_estimated").Eval(sctx).copy()
        m = self.task.measure(st, ctx)
        self.log.append({"t": ctx.get_time(), "p": X_WT.translation().copy(), "q": q, "v": v, **m})


def test_arm_holds_pose_under_gravity_with_the_peg(packing_scenario_factory):
    probe = _Probe(packing_scenario_factory(sensors=True), np.zeros((20, 3)), duration=2.0)
    p0 = probe.log[2]["p"]  # after the grasp has settled (0.3 s)
    drift = max(np.linalg.norm(e["p"] - p0) for e in probe.log[2:])
    assert drift < 1e-3
    assert probe.log[-1]["slip"] < 1e-3


def test_one_centimetre_cartesian_command_is_reached_within_a_millimetre(packing_scenario_factory):
    actions = np.zeros((40, 3))
    actions[:20, 0] = 1  # 20 ticks x 0.5 mm = +1 cm in x
    probe = _Probe(packing_scenario_factory(), actions)
    p0, p1 = probe.log[0]["p"], probe.log[-1]["p"]
    assert p1 - p0 == pytest.approx([0.010, 0.0, 0.0], abs=1e-3)


def test_joint_limits_are_never_exceeded(packing_scenario_factory):
    # Drive towards the workspace edge and back, fast, to stress the limits.
    sc = packing_scenario_factory(step=0.004)
    actions = np.concatenate([np.tile([1, 1, 1], (25, 1)), np.tile([-1, -1, -1], (25, 1))])
    probe = _Probe(sc, actions)
    lo = np.array([l for l, _ in g.PANDA_JOINT_LIMITS])
    hi = np.array([h for _, h in g.PANDA_JOINT_LIMITS])
    vmax = np.array(g.PANDA_MAX_VELOCITY)
    for e in probe.log:
        assert np.all(e["q"] >= lo) and np.all(e["q"] <= hi)
        assert np.all(np.abs(e["v"]) <= vmax)


def test_peg_stays_in_the_grasp_at_5_cm_per_second(packing_scenario_factory):
    sc = packing_scenario_factory(step=0.005)  # 5 mm per 10 Hz tick = 5 cm/s
    # Up and clear of the base's walls first, then sideways and back, then down.
    moves = ([[0, 0, 1]] * 10 + [[0, 1, 0]] * 8 + [[0, -1, 0]] * 8 + [[1, 0, 0]] * 6
             + [[-1, 0, 0]] * 6 + [[0, 0, -1]] * 10 + [[0, 0, 0]] * 5)
    probe = _Probe(sc, np.array(moves, float))
    speeds = [np.linalg.norm(b["p"] - a["p"]) * 10 for a, b in zip(probe.log, probe.log[1:])]
    assert max(speeds) > 0.045  # it really moved at about 5 cm/s
    assert max(e["slip"] for e in probe.log) < 1e-3
    assert max(e["tilt_deg"] for e in probe.log) < 1.0


@pytest.mark.parametrize("stiffness", [None, [1500.0, 1500.0, 0.0, 8.0e4, 8.0e4, 0.0]])
def test_tcp_stiffness_holds_the_tcp_sideways_under_an_upward_load(packing_scenario_factory, stiffness):
    """A 10 N upward push on the held peg's tip (held still): joint PD alone lets the TCP yield
    millimetres sideways (+x) and pitch the hand; with ``robot.tcp_stiffness`` it settles on its
    commanded x, y (1 um) and tool axis (0.001 deg) while still yielding upwards."""
    from pydrake.math import RigidTransform
    from pydrake.multibody.math import SpatialForce
    from pydrake.multibody.plant import ExternallyAppliedSpatialForce

    sc = packing_scenario_factory()
    if stiffness is not None:
        sc.robot.tcp_stiffness = stiffness
    st = build_station(sc.validate())
    task = packing.PackingTask(sc)
    log = []

    class _Push:
        def reset(self, s, ctx, seed):
            info = task.reset(s, ctx, seed)
            push = ExternallyAppliedSpatialForce()
            push.body_index = s.scene.object_body.index()
            push.p_BoBq_B = [0.0, 0.0, s.scene.object_half_length]
            push.F_Bq_W = SpatialForce(np.zeros(3), [0.0, 0.0, 10.0])
            s.plant.get_applied_spatial_force_input_port().FixValue(
                s.plant.GetMyMutableContextFromRoot(ctx), [push])
            return info

        def check(self, s, ctx):
            return None

        def time_limit(self, s):
            return 1.5

    def tick(ctx):
        sctx = st.diagram.GetMyContextFromRoot(ctx)
        # Eval returns the cache entries: copy them.
        log.append([RigidTransform(st.diagram.GetOutputPort(f"panda.tcp_pose_{w}").Eval(sctx))
                    for w in ("measured", "commanded")])

    EpisodeLoop(st, ActionSequencePolicy(np.zeros((15, 3))), _Push()).run(0, on_tick=tick)
    X, X_cmd = log[-1]
    dp = X.translation() - X_cmd.translation()
    tilt = np.degrees(np.arccos(np.clip(X.rotation().col(2) @ X_cmd.rotation().col(2), -1, 1)))
    msg = f"TCP off its command by {np.round(dp * 1e3, 4)} mm, tilted {tilt:.4f} deg"
    assert dp[2] > 1e-3, msg  # z stays with the joint PD: it yields upwards
    if stiffness is None:
        assert dp[0] > 2e-3 and tilt > 0.3, msg
    else:
        assert np.abs(dp[:2]).max() < 1e-6 and tilt < 1e-3, msg
    print("\n" + msg)
