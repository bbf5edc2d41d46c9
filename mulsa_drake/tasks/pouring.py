"""Pouring: 1 mm beads from the held cup into the fixed cup on a scale, stop at 40 g.

Scene (frames: W world, O the held cup at the centre of its inner bottom with +x
towards the lip, F the fixed cup likewise, S the scale's weighing plate, T the TCP).
The Panda holds a thin-walled cup (inner radius 28 mm, depth 40 mm) by friction
between its gel pads, gripping the +-y walls 8 mm below the rim; its approach axis
points 15 deg below the cup's horizontal towards the lip so that the hand clears the
rim. The fixed cup (inner radius 24 mm, depth 80 mm) stands on an electronic scale,
which rides on a locked prismatic joint along W x so that test trials can shift it.
Both cups are opaque: the camera never sees a level.

The beads are a reduced-order model (``mulsa_drake.tasks.beads``): mass in the held
cup, Beverloo flow over the lip once the tilt passes the threshold at which the bed's
surface (at its angle of repose) reaches the lip, a fall-time queue, the fixed cup's
content and the spill. The held cup's mass, centre of mass and inertia in the plant
follow the bead model at ``mass_update_rate_hz`` (a task observer of the episode
loop), so the gel pads feel the cup empty. The landing stream drives the contact
microphone (glued to the fixed cup) through ``external_excitation``.

Actions: (x, phi) in {-1, 0, 1}^2 per 10 Hz tick: x 0.5 mm, phi +0.004 rad (pour) /
-0.0012 rad (back), rotating the TCP about W y (the grasp axis).
Metric: |poured - target| (g) once the flow has stopped (nothing leaving the cup or
in flight for ``settle_time`` and the cup tilted back ``return_margin_deg`` below the
tilt at which it would flow again); beads that miss the cup are reported as spilled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Cylinder, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, SpatialInertia, UnitInertia
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, Multiplexer

from mulsa_drake import geometry as g
from mulsa_drake.control.cartesian import ActionSpace
from mulsa_drake.modelgen import cup_inertia, pouring_materials
from mulsa_drake.paths import model_url
from mulsa_drake.tasks.beads import GRAVITY, BeadFlow, ElectronicScale, OutflowModel, fill_height
from mulsa_drake.tasks.common import HeldObjectLoad, Outcome, tick_range

R_WT_DOWN = RotationMatrix(np.diag([1.0, -1.0, -1.0]))
BEAD_PORTS = ("held_g", "in_flight_g", "landed_g", "spilled_g", "outflow_g_per_s",
              "landing_flow_g_per_s", "tilt", "excitation")
STREAM_DRIFT_SPEED = 0.10  # m/s: horizontal speed the expert assumes for the stream


def mass_code(initial_mass_g: float) -> int:
    """A stable integer per initial mass (mg), mixed into the expert's random stream, so the
    60 g and 100 g demonstrations of one seed do not share the person's variations (the
    start, the scene of the seed, is shared: :meth:`PouringTask.start`)."""
    return int(round(1e3 * initial_mass_g))


# p_OL: the pouring lip (the rim's outer edge on the cup's +x side) in the held cup's frame O.
LIP_O = np.array([g.HELD_CUP_RADIUS + g.CUP_WALL, 0.0, g.HELD_CUP_HEIGHT])


def X_OT() -> RigidTransform:
    """The TCP in the held cup's frame at the grasp (see the module docstring)."""
    # R_WO(theta) = Ry(theta), R_WT(theta) = Ry(theta + dip - pi/2) R_WT_DOWN.
    R_OT = RotationMatrix.MakeYRotation(g.HELD_GRASP_DIP - math.pi / 2) @ R_WT_DOWN
    p_OT = np.array([-g.HELD_GRASP_BEHIND_AXIS, 0.0, g.HELD_CUP_HEIGHT - g.HELD_GRASP_BELOW_RIM])
    return RigidTransform(R_OT, p_OT)


def tcp_pose(tilt: float, p_WT: np.ndarray) -> RigidTransform:
    """TCP pose holding the cup at ``tilt`` (rad about W y) with the TCP at ``p_WT``."""
    R_WO = RotationMatrix.MakeYRotation(tilt)
    return RigidTransform(R_WO @ X_OT().rotation(), np.asarray(p_WT, float))


def lip_in_tcp_W(tilt: float) -> np.ndarray:
    """Pouring lip relative to the TCP, in W, with the cup at ``tilt``."""
    return RotationMatrix.MakeYRotation(tilt) @ (LIP_O - X_OT().translation())


@dataclass
class PouringScene:
    """Handles of the pouring scene in the plant."""

    held_instance: object
    object_body: object  # the held cup
    fixed_instance: object
    fixed_body: object
    scale_instance: object
    scale_body: object
    scale_joint: object  # PrismaticJoint along W x, locked during episodes
    X_WS0: RigidTransform  # nominal ("training") pose of the scale plate
    X_SF: RigidTransform  # fixed cup frame in the scale frame
    X_TO: RigidTransform  # held cup in the TCP frame at grasp
    held_object_mass: float  # kg, cup + initial beads (the arm's gravity feed-forward)
    object_radius: float  # outer apothem of the held cup where the pads grip
    initial_mass_g: float
    materials: dict  # "<model>::<geometry>" -> acoustic material

    @property
    def microphone_body(self):
        """The contact microphone is glued to the fixed (receiving) cup, as in the paper."""
        return self.fixed_body

    @property
    def object_instance(self):
        return self.held_instance

    def fixed_cup_nominal_W(self) -> np.ndarray:
        return (self.X_WS0 @ self.X_SF).translation()


def add_scene(plant, parser, scenario) -> PouringScene:
    """Adds the table, the scale on its rail, the fixed cup on the scale and the held cup."""
    from mulsa_drake.tasks.packing import _add_table

    _add_table(plant)
    scale_instance = parser.AddModels(url=model_url("pouring/scale.sdf"))[0]
    scale_body = plant.GetBodyByName("scale", scale_instance)
    X_WS0 = RigidTransform([g.SCALE_POSITION_W[0], g.SCALE_POSITION_W[1], g.SCALE_SIZE[2]])
    rail = plant.AddFrame(FixedOffsetFrame("scale_rail", plant.world_frame(), X_WS0))
    joint = plant.AddJoint(PrismaticJoint("scale_slide", rail, scale_body.body_frame(), [1.0, 0.0, 0.0],
                                          -0.05, 0.05, 0.0))
    fixed_instance = parser.AddModels(url=model_url("pouring/fixed_cup.sdf"))[0]
    fixed_body = plant.GetBodyByName("fixed_cup", fixed_instance)
    X_SF = RigidTransform([0.0, 0.0, g.CUP_BOTTOM])
    plant.WeldFrames(scale_body.body_frame(), fixed_body.body_frame(), X_SF)
    held_instance = parser.AddModels(url=model_url("pouring/held_cup.sdf"))[0]
    held_body = plant.GetBodyByName("held_cup", held_instance)
    m0 = scenario.pouring.initial_mass_g
    return PouringScene(
        held_instance=held_instance, object_body=held_body, fixed_instance=fixed_instance,
        fixed_body=fixed_body, scale_instance=scale_instance, scale_body=scale_body, scale_joint=joint,
        X_WS0=X_WS0, X_SF=X_SF, X_TO=X_OT().inverse(), held_object_mass=g.HELD_CUP_MASS + m0 * 1e-3,
        object_radius=g.HELD_CUP_RADIUS + g.CUP_WALL + g.HELD_GRIP_PROUD, initial_mass_g=m0,
        materials=pouring_materials(),
    )


def lip_in_tcp() -> np.ndarray:
    """p_TL: the held cup's pouring lip (rim point on its +x side) in the TCP frame."""
    return X_OT().inverse() @ LIP_O


def action_space(scenario) -> ActionSpace:
    p = scenario.pouring
    pivot = lip_in_tcp() if p.rotation_pivot == "lip" else np.zeros(3)
    return ActionSpace(
        names=["x", "phi"], step_plus=[p.step_x, p.step_phi_plus], step_minus=[p.step_x, p.step_phi_minus],
        rotation_axis_W=[0.0, 1.0, 0.0], rotation_pivot_T=[float(v) for v in pivot],
        lower=[-0.06, -0.6], upper=[0.06, 1.1],
    )


def add_task_systems(builder, plant, scene_graph, scene: PouringScene, scenario, systems) -> None:
    """Adds the bead model, the scale and the held-object load; wires the bead sound into
    the microphone. Exports ``scale.mass_g``, ``beads.*`` and ``object.force_W``."""
    p = scenario.pouring
    beads = builder.AddNamedSystem("beads", BeadFlow(p.beads, scene.object_body.index(),
                                                     scene.fixed_body.index(), p.initial_mass_g))
    builder.Connect(plant.get_body_poses_output_port(), beads.get_input_port())
    scale = builder.AddNamedSystem("scale", ElectronicScale(p.scale_lag, p.scale_resolution, p.beads.update_period))
    builder.Connect(beads.GetOutputPort("scale_load_g"), scale.get_input_port())
    builder.ExportOutput(scale.get_output_port(), "scale.mass_g")
    for port in BEAD_PORTS:
        builder.ExportOutput(beads.GetOutputPort(port), f"beads.{port}")
    mic = systems.get("microphone")
    if mic is not None and mic.HasInputPort("external_excitation"):
        ext = mic.GetInputPort("external_excitation")
        if ext.size() == 8:
            builder.Connect(beads.GetOutputPort("excitation"), ext)
        else:  # more sources configured: the beads are source 0, the others silent
            mux = builder.AddNamedSystem("excitation_mux", Multiplexer([8, ext.size() - 8]))
            zeros = builder.AddNamedSystem("excitation_zeros", ConstantVectorSource(np.zeros(ext.size() - 8)))
            builder.Connect(beads.GetOutputPort("excitation"), mux.get_input_port(0))
            builder.Connect(zeros.get_output_port(), mux.get_input_port(1))
            builder.Connect(mux.get_output_port(), ext)
    hand_bodies = list(plant.GetBodyIndices(plant.GetModelInstanceByName("panda_hand")))
    load = builder.AddNamedSystem(
        "object_load", HeldObjectLoad(plant, scene_graph, scene.object_body.index(), hand_bodies)
    )
    builder.Connect(plant.get_contact_results_output_port(), load.get_input_port())
    builder.ExportOutput(load.get_output_port(), "object.force_W")
    systems.update(beads=beads, scale=scale, object_load=load)


# --------------------------------------------------------------------------------------
# The held cup's mass follows the beads


_CUP_COM, _CUP_I = cup_inertia(g.HELD_CUP_RADIUS, g.HELD_CUP_HEIGHT, g.HELD_CUP_MASS)


def held_cup_inertia(bead_kg: float, bead_com_O: np.ndarray) -> SpatialInertia:
    """Spatial inertia (about O, in O) of the held cup with ``bead_kg`` of beads whose
    centre of mass is ``bead_com_O``; the bed's own inertia is that of a solid cylinder
    of the cup's radius and the bed's mean height about its centroid."""
    m_c, p_c, I_c = g.HELD_CUP_MASS, _CUP_COM, _CUP_I
    r = g.HELD_CUP_RADIUS
    m_b = max(bead_kg, 0.0)
    hb = m_b / (g.BEAD_BULK_DENSITY * math.pi * r * r) if m_b > 0 else 0.0
    I_b = m_b * np.diag([(3 * r * r + hb * hb) / 12, (3 * r * r + hb * hb) / 12, r * r / 2])
    p_b = np.asarray(bead_com_O, float) if m_b > 0 else np.zeros(3)

    def about_O(m, p, I):
        return I + m * (p @ p * np.eye(3) - np.outer(p, p))

    m = m_c + m_b
    I_O = about_O(m_c, p_c, I_c) + about_O(m_b, p_b, I_b)
    com = (m_c * p_c + m_b * p_b) / m
    G = I_O / m
    return SpatialInertia(m, com, UnitInertia(G[0, 0], G[1, 1], G[2, 2], G[0, 1], G[0, 2], G[1, 2]))


def apply_bead_mass(station, root_context) -> None:
    """Writes the bead model's held mass and centre of mass into the plant's parameters."""
    beads = station.systems["beads"]
    bctx = beads.GetMyContextFromRoot(root_context)
    held_kg = beads.masses_g(bctx)["held"] * 1e-3
    com = beads.bead_com_O(bctx)
    if held_kg > 0 and not com.any():  # before the first update: the flat bed at rest
        com = np.array([0.0, 0.0, 0.5 * fill_height_held(held_kg)])
    pctx = station.plant.GetMyMutableContextFromRoot(root_context)
    station.scene.object_body.SetSpatialInertiaInBodyFrame(pctx, held_cup_inertia(held_kg, com))


def fill_height_held(held_kg: float) -> float:
    return held_kg / (g.BEAD_BULK_DENSITY * math.pi * g.HELD_CUP_RADIUS ** 2)


# --------------------------------------------------------------------------------------
# Meshcat illustration (never seen by the camera: drawn straight into Meshcat)


class PouringIllustration:
    """Draws the bead stream, the bed surface in the held cup and the level in the fixed
    cup into ``station.meshcat`` (an EpisodeLoop observer; recorded into replays)."""

    PREFIX = "/pouring_beads"

    def __init__(self, station, rate_hz: float = 30.0):
        self.station = station
        self.rate_hz = rate_hz
        self._made = False

    def _make(self):
        mc = self.station.meshcat
        bead = Rgba(0.85, 0.55, 0.20, 1.0)
        mc.SetObject(f"{self.PREFIX}/stream/cyl", Cylinder(0.0025, 1.0), bead)
        mc.SetTransform(f"{self.PREFIX}/stream/cyl", RigidTransform([0, 0, 0.5]))
        mc.SetObject(f"{self.PREFIX}/level", Cylinder(g.FIXED_CUP_RADIUS, 0.001), bead)
        mc.SetObject(f"{self.PREFIX}/held_surface", Cylinder(g.HELD_CUP_RADIUS, 0.001), bead)
        self._made = True

    def __call__(self, root_context) -> None:
        mc = self.station.meshcat
        if mc is None:
            return
        if not self._made:
            self._make()
        t = root_context.get_time()
        beads = self.station.systems["beads"]
        vs = beads.visual_state(beads.GetMyContextFromRoot(root_context))
        P = self.PREFIX
        flowing = vs["outflow"] > 0 or vs["in_flight"] > 1e-7
        mc.SetProperty(f"{P}/stream", "visible", bool(flowing), t)
        if flowing:
            a, b = vs["lip_W"], vs["cross_W"].copy()
            pctx = self.station.plant.GetMyContextFromRoot(root_context)
            X_WF = self.station.plant.EvalBodyPoseInWorld(pctx, self.station.scene.fixed_body)
            b[2] = X_WF.translation()[2] + fill_height(vs["landed"], self.station.scenario.pouring.beads)
            d = b - a
            L = max(float(np.linalg.norm(d)), 1e-3)
            z = d / L
            x = np.cross([0.0, 1.0, 0.0], z)
            x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0, 0])
            R = RotationMatrix(np.column_stack([x, np.cross(z, x), z]))
            mc.SetTransform(f"{P}/stream", RigidTransform(R, a), t)
            mc.SetProperty(f"{P}/stream", "scale", [1.0, 1.0, L], t)
        pctx = self.station.plant.GetMyContextFromRoot(root_context)
        X_WF = self.station.plant.EvalBodyPoseInWorld(pctx, self.station.scene.fixed_body)
        h = fill_height(vs["landed"], self.station.scenario.pouring.beads)
        mc.SetProperty(f"{P}/level", "visible", bool(vs["landed"] > 0), t)
        mc.SetTransform(f"{P}/level", X_WF @ RigidTransform([0, 0, h]), t)
        X_WO = self.station.plant.EvalBodyPoseInWorld(pctx, self.station.scene.object_body)
        e_l, beta, az = vs["surface"]
        mc.SetProperty(f"{P}/held_surface", "visible", bool(vs["held"] > 0), t)
        if vs["held"] > 0:
            r = g.HELD_CUP_RADIUS
            z0 = e_l - r * math.tan(beta)  # surface height on the axis
            R = RotationMatrix.MakeZRotation(az) @ RotationMatrix.MakeYRotation(-beta)
            mc.SetTransform(f"{P}/held_surface", X_WO @ RigidTransform(R, [0, 0, max(z0, 0.0)]), t)
            mc.SetProperty(f"{P}/held_surface", "scale", [1.0 / math.cos(beta), 1.0, 1.0], t)  # the ellipse


# --------------------------------------------------------------------------------------
# Episodes


class PouringTask:
    """Episode start, end conditions and metrics of pouring."""

    def __init__(self, scenario):
        self.params = scenario.pouring
        self._model = OutflowModel(self.params.beads)

    def time_limit(self, station) -> float:
        return self.params.time_limit

    def start(self, station, seed: int) -> dict:
        """The episode's random start (from ``seed``): tilt, offset, and the fixed cup's shift
        (a test trial's, else the placement jitter's; drawn last, so that neither moves the
        tilt or the offset of the same seed).

        The start is the seed's alone, the same for both initial masses (a paired design):
        the 60 g and 100 g demonstrations of a seed start alike and find the cup in one
        place, and so do the test trials, so nothing in view tells the masses apart. (With
        the masses drawn apart, 3 of the 4 demonstrations with the cup over 14 mm to +x were
        100 g ones in run 34, and vision only turned back early at 60 g on the two test cups
        at +9.5 and +10.1 mm.)"""
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        p = self.params
        rng = np.random.default_rng([seed, 21])
        tilt = math.radians(rng.uniform(*p.start_tilt_deg_range))
        offset = float(rng.uniform(*p.start_offset_range))
        shift = 0.0
        if p.test_trial:
            shift = float(rng.choice([-1.0, 1.0]) * rng.uniform(*p.test_shift_range))
        elif p.placement_jitter > 0:
            shift = float(rng.uniform(-p.placement_jitter, p.placement_jitter))
        return {"start_tilt_deg": math.degrees(tilt), "start_offset": offset, "fixed_cup_shift": shift}

    def start_pose(self, station, info: dict) -> RigidTransform:
        """TCP start pose: short of alignment with the *nominal* fixed cup by the offset."""
        tilt = math.radians(info["start_tilt_deg"])
        p_F = station.scene.fixed_cup_nominal_W()
        lip = lip_in_tcp_W(tilt)
        x = p_F[0] - lip[0] + info["start_offset"]
        return tcp_pose(tilt, [x, p_F[1], g.POUR_TCP_HEIGHT])

    def reset(self, station, root_context, seed: int) -> dict:
        """Cup grasped at the start pose, beads in the held cup, scale at zero."""
        from mulsa_drake.tasks.packing import set_grasped_start

        info = self.start(station, seed)
        scene = station.scene
        pctx = station.plant.GetMyMutableContextFromRoot(root_context)
        scene.scale_joint.set_translation(pctx, info["fixed_cup_shift"])
        scene.scale_joint.set_translation_rate(pctx, 0.0)
        scene.scale_joint.Lock(pctx)
        set_grasped_start(station, root_context, self.start_pose(station, info))
        beads = station.systems["beads"]
        beads.set_initial_mass(beads.GetMyMutableContextFromRoot(root_context), self.params.initial_mass_g)
        scale = station.systems["scale"]
        scale.reset(scale.GetMyMutableContextFromRoot(root_context))
        apply_bead_mass(station, root_context)
        info.update(seed=seed, initial_mass=self.params.initial_mass_g, target_mass=self.params.target_mass_g,
                    test_trial=self.params.test_trial)
        return info

    def observers(self, station) -> list:
        """(rate_hz, callback) pairs the episode loop calls between steps: the held cup's
        mass follows the beads; the Meshcat illustration when there is a Meshcat."""
        out = [(self.params.mass_update_rate_hz, lambda ctx: apply_bead_mass(station, ctx))]
        if station.meshcat is not None:
            out.append((30.0, PouringIllustration(station)))
        return out

    def measure(self, station, root_context) -> dict:
        beads = station.systems["beads"]
        bctx = beads.GetMyContextFromRoot(root_context)
        m = beads.masses_g(bctx)
        sctx = station.diagram.GetMyContextFromRoot(root_context)
        scale = float(station.diagram.GetOutputPort("scale.mass_g").Eval(sctx)[0])
        tilt = float(station.diagram.GetOutputPort("beads.tilt").Eval(sctx)[0])
        model = self._model
        plant = station.plant
        pctx = plant.GetMyContextFromRoot(root_context)
        X_WO = plant.EvalBodyPoseInWorld(pctx, station.scene.object_body)
        X_WT = station.tcp_frame().CalcPoseInWorld(pctx)
        slip = float(np.linalg.norm((X_WT.inverse() @ X_WO).translation() - station.scene.X_TO.translation()))
        m = {k: float(v) for k, v in m.items()}
        return {
            "poured_g": m["landed"], "spilled_g": m["spilled"], "held_g": m["held"],
            "in_flight_g": m["in_flight"], "scale_g": scale,
            "error_g": abs(m["landed"] - self.params.target_mass_g),
            "tilt_deg": math.degrees(tilt),
            "threshold_tilt_deg": math.degrees(model.threshold_tilt(m["held"] * 1e-3)),
            "slip": slip,
        }

    def check(self, station, root_context) -> Outcome | None:
        m = self.measure(station, root_context)
        if m["slip"] > self.params.slip_limit:
            return Outcome(False, "cup_dropped", info=m)
        beads = station.systems["beads"]
        t_active = beads.last_activity_time(beads.GetMyContextFromRoot(root_context))
        poured = m["poured_g"] + m["spilled_g"]
        settled = t_active >= 0 and root_context.get_time() - t_active >= self.params.settle_time - 1e-9
        returned = m["tilt_deg"] <= m["threshold_tilt_deg"] - self.params.return_margin_deg
        if poured > 0 and settled and (returned or m["held_g"] <= 0):
            ok = bool(m["error_g"] <= self.params.success_tolerance)
            return Outcome(ok, "poured" if ok else "off_target", info=m)
        return None


# --------------------------------------------------------------------------------------
# The scripted expert


ALIGN, POUR, RETURN, HOLD = range(4)
AIM_DEAD_BAND = 0.6  # steps: |aim error| below this many x steps asks for no x move


def stream_aim_error(X_WO: RigidTransform, X_WF: RigidTransform, seen_dx: float = 0.0) -> float:
    """m along W x from where the stream would cross the fixed cup's rim to the fixed cup's
    centre as seen (its x + ``seen_dx``); > 0: the held cup must move +x. The crossing is a
    person's guess: the held cup's lip (``X_WO``, radius to the wall's outside, at the rim's
    height in O) plus a drift of ``STREAM_DRIFT_SPEED`` times the fall to the fixed cup's
    rim (``X_WF``)."""
    _, lip = BeadFlow.tilt_and_lip(X_WO)
    r = g.HELD_CUP_RADIUS + g.CUP_WALL
    p_lip = X_WO @ np.array([r * lip[0], r * lip[1], g.HELD_CUP_HEIGHT])
    z_rim = X_WF.translation()[2] + g.FIXED_CUP_HEIGHT
    fall = math.sqrt(2.0 * max(p_lip[2] - z_rim, 0.0) / GRAVITY)
    x_cross = p_lip[0] + STREAM_DRIFT_SPEED * fall
    return float((X_WF.translation()[0] + seen_dx) - x_cross)


def aim_action(err: float, step_x: float) -> float:
    """The x action (-1, 0, 1) that steps the stream towards the fixed cup (``err`` from
    :func:`stream_aim_error`, ``step_x`` m per action)."""
    return float(np.sign(err)) if abs(err) > AIM_DEAD_BAND * step_x else 0.0


PREDICT_WITHIN = 15.0  # g: the expert starts predicting its stop when this close to the target
TILT_NOISE_TICKS = (20, 50)  # ticks a perturbed pour tilts back before the flow (low, high): 1.4-3.4 deg


class ScriptedPouringPolicy(LeafSystem):
    """A person's pouring as a 10 Hz state machine (stands in for the human demos).

    * **Align** the stream over the fixed cup: the cup's visible position (with
      ``vision_noise`` per episode) against where the stream would cross its rim (the
      held cup's lip plus a drift of ``STREAM_DRIFT_SPEED`` times the fall to the rim);
      x moves until they agree. It keeps tracking during the pour (the lip moves as the
      cup tilts). Once within ``align_tolerance`` it tilts (+phi every tick).
    * **Pour**: once the scale shows beads, it estimates what has left the cup from the
      scale, undoing the scale's first-order lag (reading + lag x slope over 0.5 s), and
      predicts what the cup will still release if it starts tilting back after its
      reaction lag, with its own experience of the cup (the bead outflow law of the
      setting's initial mass). It tilts on while the flow is below a target rate that
      falls as the remaining mass shrinks (it slows down near the end) and starts the
      return when the prediction reaches the target (+ a small random bias).
    * **Return**: tilts back (-phi every tick) until the cup is ``return_margin`` below
      the tilt at which the remaining beads would flow, then holds still.

    Human-like variations (seeded): vision noise, a reaction lag of 2-3 ticks, the
    target flow rate scaled by U(0.8, 1.2), a stop bias of N(0, ``stop_bias_std``) g.

    DART-style perturbation (seeded, as the packing expert's): with probability
    ``tilt_noise_prob`` per episode, once the cup has tilted a random fraction
    (U(0.1, 0.9)) of the way from its start to where the beads would flow, it tilts
    *back* for ``tilt_noise_ticks`` ticks (a whole number, or (low, high) drawn
    uniformly) while the label stays the expert's own tilt. A learned policy that
    starts its return before any bead has flowed (at 60 g the beads flow 16 deg later
    than at 100 g) has then seen the way back: silence and an unchanged weight in the
    gel mean tilt on. The executed action is ``action``, the label ``expert_action``
    (what the recorder stores).

    Inputs ``plant.body_poses`` (the fixed cup's visible position; the held cup's pose,
    as a person sees it), ``scale.mass_g`` (privileged); outputs ``action`` (2, executed)
    and ``expert_action`` (2, the label).
    """

    def __init__(self, station, *, rate_hz: float = 10.0, vision_noise: float = 0.001,
                 align_tolerance: float = 0.004, stop_bias_std: float = 0.2, return_margin_deg: float = 1.5,
                 target_mass: float | None = None, initial_mass: float | None = None,
                 tilt_noise_prob: float = 0.5, tilt_noise_ticks: int | tuple[int, int] = TILT_NOISE_TICKS):
        super().__init__()
        if not 0.0 <= tilt_noise_prob <= 1.0:
            raise ValueError(f"tilt_noise_prob must be in [0, 1], got {tilt_noise_prob}")
        self._tilt_noise_prob = float(tilt_noise_prob)
        self._tilt_noise_ticks = tick_range(tilt_noise_ticks, "tilt_noise_ticks")
        p = station.scenario.pouring
        self.params = p
        self._space = station.action_space
        self._rate = rate_hz
        self._held = int(station.scene.object_body.index())
        self._fixed = int(station.scene.fixed_body.index())
        self._vision_noise = vision_noise
        self._align_tol = align_tolerance
        self._bias_std = stop_bias_std
        self._margin = math.radians(return_margin_deg)
        self._target = p.target_mass_g if target_mass is None else target_mass
        self._m0 = p.initial_mass_g if initial_mass is None else initial_mass
        self._model = OutflowModel(p.beads)
        self._flow_tilt = self._model.threshold_tilt(self._m0 * 1e-3)  # rad: where the full cup's beads flow
        self.DeclareAbstractInputPort("plant.body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorInputPort("scale.mass_g", 1)
        self._mem = self.DeclareAbstractState(AbstractValue.Make(self._initial_memory(0)))
        self._action = self.DeclareDiscreteState(2)
        self._label = self.DeclareDiscreteState(2)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("action", self._action)
        self.DeclareStateOutputPort("expert_action", self._label)

    def _initial_memory(self, seed: int) -> dict:
        rng = np.random.default_rng([seed, 22, mass_code(self._m0)])
        mem = {
            "phase": ALIGN, "readings": (), "pending": None, "phi": 0,
            "seen_dx": float(rng.normal(0.0, self._vision_noise)),
            "lag": int(rng.integers(2, 4)), "rate_scale": float(rng.uniform(0.8, 1.2)),
            "bias": float(rng.normal(0.0, self._bias_std)),
            "prediction": 0.0,
        }
        # The tilt-back perturbation (drawn after the variations above, which stay as they were).
        lo, hi = self._tilt_noise_ticks
        perturb = rng.random() < self._tilt_noise_prob
        mem.update(back_at=float(rng.uniform(0.1, 0.9)) if perturb else None,
                   back_from=None, back_ticks=int(rng.integers(lo, hi + 1)), back_left=0)
        mem["rng"] = rng.bit_generator.state
        return mem

    def reset(self, context, seed: int) -> None:
        context.get_mutable_abstract_state(int(self._mem)).set_value(self._initial_memory(seed))
        context.get_mutable_discrete_state(self._action).SetFromVector(np.zeros(2))
        context.get_mutable_discrete_state(self._label).SetFromVector(np.zeros(2))

    # ---------------------------------------------------------------- estimates
    def _left_cup(self, readings) -> tuple[float, float]:
        """What has left the held cup (g) and its rate (g/s), from the lagged scale."""
        r = np.asarray(readings[-6:], float)
        if len(r) < 2:
            return (float(r[-1]) if len(r) else 0.0), 0.0
        tt = np.arange(len(r)) / self._rate
        slope = float(np.polyfit(tt, r, 1)[0])
        return float(r[-1] + self.params.scale_lag * slope), slope

    def predict_more(self, held_g: float, tilt: float, phi_now: int, lag_ticks: int) -> float:
        """Grams that will still leave the cup if the current tilting continues for
        ``lag_ticks`` ticks and the cup then tilts back every tick until the flow stops."""
        dt = 0.02
        sub = int(round(1.0 / (self._rate * dt)))
        p = self.params
        rate_now = p.step_phi_plus if phi_now > 0 else (-p.step_phi_minus if phi_now < 0 else 0.0)
        m = held_g * 1e-3
        th = tilt
        out = 0.0
        quiet = 0
        for k in range(int(8.0 / dt)):
            tick = k // sub
            th += (rate_now if tick < lag_ticks else -p.step_phi_minus) * self._rate * dt
            dm = self._model.step(m, th, dt)
            m -= dm
            out += dm
            quiet = quiet + 1 if dm == 0.0 else 0
            if tick >= lag_ticks and quiet * dt > 0.2:
                break
        return 1e3 * out

    # ---------------------------------------------------------------- the tick
    def _update(self, context, state):
        mem = dict(context.get_abstract_state(int(self._mem)).get_value())
        poses = self.get_input_port(0).Eval(context)
        reading = float(self.get_input_port(1).Eval(context)[0])
        X_WO, X_WF = poses[self._held], poses[self._fixed]
        mem["readings"] = (tuple(mem["readings"]) + (reading,))[-8:]
        tilt, _ = BeadFlow.tilt_and_lip(X_WO)
        err = stream_aim_error(X_WO, X_WF, mem["seen_dx"])
        a_x = aim_action(err, self._space.step_plus[0])
        phase = mem["phase"]
        a_phi = 0
        out_g, slope = self._left_cup(mem["readings"])
        if phase == ALIGN:
            a_phi = 1 if abs(err) < self._align_tol else 0
            if reading >= 0.3:
                phase = POUR
        if phase == POUR:
            remaining = self._target - out_g
            q_target = mem["rate_scale"] * float(np.clip(0.6 * remaining, 1.5, 6.0))
            a_phi = 1 if slope < q_target else 0
            # (The tail after a return is at most ~5 g plus the reaction lag's: no need to
            # predict while more than PREDICT_WITHIN g are still to come.)
            if mem["pending"] is None and remaining < PREDICT_WITHIN:
                held = max(self._m0 - out_g, 0.0)
                more = self.predict_more(held, tilt, a_phi, mem["lag"])
                mem["prediction"] = out_g + more
                if out_g + more >= self._target + mem["bias"]:
                    mem["pending"] = mem["lag"]
                    mem["phi"] = a_phi
            if mem["pending"] is not None:
                a_phi = mem["phi"]  # what it was doing when it decided, until it reacts
                mem["pending"] -= 1
                if mem["pending"] <= 0:
                    phase = RETURN
        if phase == RETURN:
            held = max(self._m0 - out_g, 0.0)
            a_phi = -1
            if tilt <= self._model.threshold_tilt(held * 1e-3) - self._margin:
                phase = HOLD
        if phase == HOLD:
            a_phi = 0
        executed_phi = a_phi
        if mem["back_at"] is not None and len(mem["readings"]) == 1:  # the first tick: the start tilt
            mem["back_from"] = tilt + mem["back_at"] * (self._flow_tilt - tilt)
        if mem["back_left"] > 0:
            executed_phi, mem["back_left"] = -1, mem["back_left"] - 1
        elif mem["back_from"] is not None and phase == ALIGN and a_phi == 1 and tilt >= mem["back_from"]:
            executed_phi, mem["back_left"], mem["back_from"] = -1, mem["back_ticks"] - 1, None
        mem["phase"] = phase
        state.get_mutable_abstract_state(int(self._mem)).set_value(mem)
        state.get_mutable_discrete_state(self._action).SetFromVector([a_x, float(executed_phi)])
        state.get_mutable_discrete_state(self._label).SetFromVector([a_x, float(a_phi)])


def make_expert(station, **kw) -> ScriptedPouringPolicy:
    """The scripted pouring expert for the station's setting (initial mass, target)."""
    return ScriptedPouringPolicy(station, rate_hz=station.scenario.policy_rate_hz, **kw)
