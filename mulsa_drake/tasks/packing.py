"""Dense packing: the printed peg into a base with two walls and one of four bumps.

Scene (frames: W world, B base at the pocket rim centre, T the TCP, O the held
object). The pocket is 80 x 80 mm; a bump sits 20-40 mm below the rim and blocks
the straight way down, each base in its own way (see ``mulsa_drake.geometry``):

* ``hard_slanted``: a rigid 45 deg slope across the centre, a gap behind it (+x).
  Pushing on tilts the peg in the grasp past the limit (at 6-8 N, seconds after
  the touch: the slope deflects the compliant arm +x, so the load grows by only
  ~0.2 N a tick); the response is to slide +x down the slope under a light load
  until the peg drops past its end, and insert.
* ``soft_slanted``: the same slope made of sponge (compliant, strongly
  dissipative) with a hard step where the hard base has its gap. Pushing down
  squeezes the sponge and inserts; moving +x lands on the hard step.
* ``back_flat``: a flat shelf over the back half (+x). Response: slide -x off it, insert.
* ``left_flat``: a flat shelf over the left half (+y). Response: slide -y off it, insert.
  Both flat bases have a block in the front-right corner, so the diagonal slide
  that would clear either shelf fails on both.
* ``real_objects``: the paper's crowded box (Table 2): a glass must go in among a
  plastic plate and a thin metal board (hard: avoid) and a stuffed toy and a
  towel (soft: may be squeezed).

So every response fails on some other base, hard and soft slanted feel alike at
first contact (they differ in sound; within about 1 N the wedge's load, along its
45 deg normal where the sponge's turns vertical, tells them apart by touch too, long
before pushing on fails: docs/reproduce.md, session 23), the two flat bumps tilt the peg in the
grasp about different axes (touch tells them apart), and the walls hide the bump
from the camera once the peg is inside.

Actions: (x, y, z) in {-1, 0, 1}^3, 0.5 mm per 10 Hz tick by default.
Success: the peg tip at least ``INSERTION_DEPTH`` below the rim inside the pocket.
Failure: excessive force on the peg, the peg slipping or tilting (> 5 deg) in the
grasp, or timeout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import AddContactMaterial, AddRigidHydroelasticProperties, ProximityProperties
from pydrake.geometry import Box as BoxShape
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import ContactResults, CoulombFriction
from pydrake.systems.framework import LeafSystem

from mulsa_drake import geometry as g
from mulsa_drake.control.arm import solve_tcp_ik
from mulsa_drake.control.cartesian import ActionSpace
from mulsa_drake.modelgen import scene_materials
from mulsa_drake.paths import model_url
from mulsa_drake.tasks.common import HeldObjectLoad, Outcome, tick_range

# TCP orientation during the task: pointing down, fingers closing along W's y.
R_WT_DOWN = RotationMatrix(np.diag([1.0, -1.0, -1.0]))
GRIP_PRELOAD = 0.00156  # m the pads start pressed into the object: the settled 20 N grasp


@dataclass
class PackingScene:
    """Handles of the packing scene in the plant."""

    base_name: str
    base_instance: object
    base_body: object
    object_instance: object
    object_body: object
    X_WB: RigidTransform  # pocket rim centre
    X_TO: RigidTransform  # held object in the TCP frame at grasp
    held_object_mass: float
    object_radius: float
    object_half_length: float
    insertion_depth: float
    opening_half_xy: tuple[float, float]  # half sizes of the opening the object must enter
    materials: dict  # "<model>::<geometry>" -> acoustic material (models/materials.yaml)

    @property
    def microphone_body(self):
        """The contact microphone is glued to the base, as in the paper."""
        return self.base_body


def add_scene(plant, parser, scenario) -> PackingScene:
    """Adds the table, the base for ``scenario.packing.base`` and the held object."""
    base = scenario.packing.base
    _add_table(plant)
    base_instance = parser.AddModels(url=model_url(f"packing/base_{base}.sdf"))[0]
    base_body = plant.GetBodyByName("packing_base", base_instance)
    if base == "real_objects":
        rim = g.BOX_DEPTH + g.BOX_WALL
        name, radius, length, mass = "glass", g.GLASS_RADIUS, g.GLASS_HEIGHT, g.GLASS_MASS
        from_top, depth, opening = g.GLASS_GRASP_FROM_TOP, g.REAL_INSERTION_DEPTH, g.BOX_INNER_HALF
    else:
        rim = g.BASE_RIM_HEIGHT
        name, radius, length, mass = "peg", g.PEG_RADIUS, g.PEG_LENGTH, g.PEG_MASS
        from_top, depth, opening = g.PEG_GRASP_FROM_TOP, g.INSERTION_DEPTH, (g.POCKET_HALF, g.POCKET_HALF)
    X_WB = RigidTransform([g.BASE_POSITION_W[0], g.BASE_POSITION_W[1], rim])
    plant.WeldFrames(plant.world_frame(), base_body.body_frame(), X_WB)
    obj_instance = parser.AddModels(url=model_url(f"packing/{name}.sdf"))[0]
    obj_body = plant.GetBodyByName(name, obj_instance)
    X_TO = RigidTransform([0.0, 0.0, length / 2 - from_top])
    return PackingScene(
        base_name=base, base_instance=base_instance, base_body=base_body,
        object_instance=obj_instance, object_body=obj_body, X_WB=X_WB, X_TO=X_TO,
        held_object_mass=mass, object_radius=radius, object_half_length=length / 2,
        insertion_depth=depth, opening_half_xy=tuple(opening),
        materials=scene_materials(base, name),
    )


def _add_table(plant) -> None:
    props = ProximityProperties()
    AddRigidHydroelasticProperties(props)
    AddContactMaterial(friction=CoulombFriction(0.5, 0.5), properties=props)
    X = RigidTransform([0.4, 0.0, -0.025])
    plant.RegisterCollisionGeometry(plant.world_body(), X, BoxShape(1.4, 1.2, 0.05), "table", props)
    plant.RegisterVisualGeometry(plant.world_body(), X, BoxShape(1.4, 1.2, 0.05), "table_visual",
                                 np.array([0.72, 0.60, 0.45, 1.0]))


def action_space(scenario) -> ActionSpace:
    s = scenario.packing.step
    return ActionSpace(
        names=["x", "y", "z"], step_plus=[s, s, s], step_minus=[s, s, s],
        lower=[-0.08, -0.08, -0.25], upper=[0.08, 0.08, 0.10],
    )


def add_task_systems(builder, plant, scene_graph, scene: PackingScene, scenario, systems) -> None:
    """Adds the held-object load (``peg.force_W``, privileged) to the station."""
    hand_bodies = [b for b in plant.GetBodyIndices(plant.GetModelInstanceByName("panda_hand"))]
    load = builder.AddNamedSystem(
        "object_load", HeldObjectLoad(plant, scene_graph, scene.object_body.index(), hand_bodies)
    )
    builder.Connect(plant.get_contact_results_output_port(), load.get_input_port())
    builder.ExportOutput(load.get_output_port(), "object.force_W")
    systems["object_load"] = load


# --------------------------------------------------------------------------------------
# Episodes


def base_code(base: str) -> int:
    """A stable integer per base, mixed into the episode's random streams."""
    return g.PACKING_BASES.index(base)


def pocket_centre_W(scene: PackingScene) -> np.ndarray:
    return scene.X_WB.translation().copy()


def object_tip_W(scene: PackingScene, X_WO: RigidTransform) -> np.ndarray:
    """The held object's lower end (its +z end, which points down in the grasp)."""
    return X_WO @ np.array([0.0, 0.0, scene.object_half_length])


class PackingTask:
    """Episode start, end conditions and metrics of dense packing."""

    def __init__(self, scenario):
        self.params = scenario.packing

    def time_limit(self, station) -> float:
        return self.params.time_limit

    def start_pose(self, station, seed: int) -> tuple[RigidTransform, dict]:
        """Random TCP start pose above the pocket, from ``seed`` and the base (each base
        has its own starts, so demonstrations 0..9 of the four bases start from 40
        different poses)."""
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        scene = station.scene
        rng = np.random.default_rng([seed, 1, base_code(scene.base_name)])
        r = self.params.start_xy_range
        dxy = rng.uniform(-r, r, size=2)
        h = rng.uniform(*self.params.start_height_range)
        p_tip = pocket_centre_W(scene) + np.array([dxy[0], dxy[1], h])
        p_WT = p_tip - R_WT_DOWN @ (scene.X_TO @ np.array([0.0, 0.0, scene.object_half_length]))
        return RigidTransform(R_WT_DOWN, p_WT), {"start_offset_xy": dxy.tolist(), "start_height": float(h)}

    def reset(self, station, root_context, seed: int) -> dict:
        """Puts the arm, the grasped peg and the controllers at the episode start."""
        X_WT, info = self.start_pose(station, seed)
        set_grasped_start(station, root_context, X_WT)
        info["seed"] = seed
        info["base"] = station.scene.base_name
        return info

    def measure(self, station, root_context) -> dict:
        plant, scene = station.plant, station.scene
        pctx = plant.GetMyContextFromRoot(root_context)
        X_WO = plant.EvalBodyPoseInWorld(pctx, scene.object_body)
        X_WT = station.tcp_frame().CalcPoseInWorld(pctx)
        tip = object_tip_W(scene, X_WO)
        rim = scene.X_WB.translation()
        X_TO = X_WT.inverse() @ X_WO
        slip = np.linalg.norm(X_TO.translation() - scene.X_TO.translation())
        tilt = float(np.degrees(np.arccos(np.clip(X_TO.rotation().matrix()[2, 2], -1, 1))))
        force = station.diagram.GetOutputPort("object.force_W").Eval(
            station.diagram.GetMyContextFromRoot(root_context))
        return {
            "depth": float(rim[2] - tip[2]),
            "tip_offset_xy": (tip[:2] - rim[:2]).tolist(),
            "slip": float(slip),
            "tilt_deg": tilt,
            "force": float(np.linalg.norm(force)),
        }

    def check(self, station, root_context) -> Outcome | None:
        m = self.measure(station, root_context)
        scene = station.scene
        inside = all(abs(v) < h for v, h in zip(m["tip_offset_xy"], scene.opening_half_xy))
        if m["force"] > self.params.force_limit:
            return Outcome(False, "excessive_force", info=m)
        if m["slip"] > self.params.slip_limit:
            return Outcome(False, "object_slipped", info=m)
        if m["tilt_deg"] > self.params.tilt_limit_deg:
            return Outcome(False, "object_tilted", info=m)
        if inside and m["depth"] >= scene.insertion_depth:
            return Outcome(True, "inserted", info=m)
        return None


def set_grasped_start(station, root_context, X_WT: RigidTransform) -> np.ndarray:
    """Arm at the IK solution for X_WT, fingers closed on the object, controllers synced."""
    plant, scene = station.plant, station.scene
    pctx = plant.GetMyMutableContextFromRoot(root_context)
    q = solve_tcp_ik(station.control_model, X_WT, np.asarray(g.PANDA_READY_Q))
    plant.SetPositions(pctx, station.arm, q)
    plant.SetVelocities(pctx, station.arm, np.zeros(7))
    w = scene.object_radius - GRIP_PRELOAD
    plant.SetPositions(pctx, station.hand, np.array([w, w]))
    plant.SetVelocities(pctx, station.hand, np.zeros(2))
    X_WT_actual = station.tcp_frame().CalcPoseInWorld(pctx)
    plant.SetFreeBodyPose(pctx, scene.object_body, X_WT_actual @ scene.X_TO)
    plant.SetFreeBodySpatialVelocity(pctx, scene.object_body, _zero_velocity())
    station.command.set_start_pose(station.command.GetMyMutableContextFromRoot(root_context), X_WT_actual)
    station.diff_ik.set_initial_position(station.diff_ik.GetMyMutableContextFromRoot(root_context), q)
    if "tcp_stiffness" in station.systems:
        stiff = station.systems["tcp_stiffness"]
        stiff.reset(stiff.GetMyMutableContextFromRoot(root_context), q)
    return q


def _zero_velocity():
    from pydrake.multibody.math import SpatialVelocity

    return SpatialVelocity(np.zeros(3), np.zeros(3))


# --------------------------------------------------------------------------------------
# Scripted policies: the expert and the single responses it is built from.

RESPONSES = ("push", "avoid_back", "avoid_front", "avoid_right", "avoid_front_right", "by_contact")
EXPERT_RESPONSE = {
    "soft_slanted": "push",  # squeeze the sponge
    "hard_slanted": "avoid_back",  # slide +x along the slope past its end
    "back_flat": "avoid_front",  # the shelf is at the back: move -x
    "left_flat": "avoid_right",  # the shelf is on the left: move -y
    "real_objects": "by_contact",  # avoid what is hard, squeeze what is soft
}
# Slide directions in W (= B) of the avoid responses. ``avoid_front_right`` is the
# diagonal a policy that cannot tell the two flat bumps apart might take: it would
# clear either shelf, but the flat bases' corner block stops it.
_SHIFT = {"avoid_back": (1, 0), "avoid_front": (-1, 0), "avoid_right": (0, -1), "avoid_front_right": (-1, -1)}

ALIGN, DESCEND, BACK_OFF, SHIFT, INSERT, SLIDE = range(6)
HARD_AVOID_MODES = ("slide", "back_off")  # by_contact's way past a hard object
# Lateral directions of a perturbed response, by name (``wrong_way`` may name one: a wrong
# start that way on every base, a fixed path that needs no touch, e.g.
# benchmarks/bench_flat_escapes.py).
_NAMED_WAYS = {"+x": (1, 0), "-x": (-1, 0), "+y": (0, 1), "-y": (0, -1)}
_WRONG_WAYS = tuple(_NAMED_WAYS.values())
# The base each printed base is mistaken for: the flat bumps look and sound alike (touch
# tells them apart), the slanted ones look and at first touch feel alike (sound tells them
# apart). A "confusable" wrong start (an option) goes the lateral way of the other base's response.
CONFUSABLE_BASE = {"back_flat": "left_flat", "left_flat": "back_flat",
                   "hard_slanted": "soft_slanted", "soft_slanted": "hard_slanted"}
WRONG_WAY_MODES = ("confusable", "any", *_NAMED_WAYS)
ALIGN_NOISE = 0.004  # m: the expert's alignment-target variation on the printed bases
# (below geometry.FLAT_SHELF_EDGE, so a flat shelf always carries an off-axis crescent)
REAL_ALIGN_NOISE = 0.0008  # m: in the real-object box
ALIGN_TOLERANCE = 0.001  # m per axis: the expert's alignment dead band
# Per contact: the response starts a wrong lateral way (DART). Off since session 25: the 3-tick
# wrong starts taught the learned policies to alternate between the two shelves' responses
# (a move the other way follows every move one way: docs/reproduce.md); 0.3 before.
RESPONSE_NOISE_PROB = 0.0
RESPONSE_NOISE_TICKS = 3  # ticks a perturbed response goes the wrong way (or (low, high))
HESITATION_PROB = 0.5  # per contact: the response starts after a pause (executed still, labelled)
HESITATION_TICKS = (3, 8)  # ticks of such a pause, drawn uniformly



class ScriptedPackingPolicy(LeafSystem):
    """A person's packing strategy as a 10 Hz state machine.

    Align the object above the opening's centre (where the base is seen) to within
    ``align_tolerance`` (m) per axis, descending meanwhile while well above it (the
    tolerance is wider than the overshoot of the lagging arm, so the alignment stops
    instead of circling the target); descend until contact is felt (the
    load the grasp carries rises above ``contact_threshold``), then respond:

    * ``push`` keeps descending (squeezes a soft bump);
    * ``avoid_*`` feels its way off the bump: it slides the object in the
      response's direction while keeping a light contact (the vertical action
      regulates the felt load into ``slide_load`` N: up above it, down below it),
      so touch and sound carry the contact at every tick of the manoeuvre, and it
      inserts once the contact has been lost for ``release_ticks`` ticks (the
      object slid off the bump's edge); a new contact while inserting resumes the
      slide, at most ``max_slide`` m in all;
    * ``by_contact`` (the real-object box) looks at what was touched: a hard
      object is avoided in the direction that leads away from it, a soft one is
      squeezed. With ``hard_avoid="slide"`` (default) the avoidance feels its way as
      the ``avoid_*`` responses do (slide under the light load until the contact is
      lost, then insert; touching a hard object already avoided resumes the slide);
      with ``"back_off"`` it backs off 2 mm, shifts ``shift`` without contact and
      inserts (the expert until session 27: the 4 s shift outlasted the policies' 3 s
      window, docs/reproduce.md). Either repeats at every new hard contact.

    ``response=None`` picks the expert's response for the base (the expert knows
    the base, as the paper's demonstrators did), and ``react=False`` ignores
    contact entirely (the blind straight-down policy).

    DART-style variation (seeded): the alignment target is perturbed by up to
    ``align_noise`` (m, per axis; default 4 mm on the printed bases, whose bump spans
    the pocket so every response works from such offsets, and 0.8 mm in the cluttered
    real-object box) and with probability ``noise_prob`` a tick's x/y action is
    replaced by a random one during alignment and insertion. The wide alignment
    variation puts the contact at many places in the camera's view, so a policy must
    take the response from touch and sound rather than from where the object is seen.
    With probability ``response_noise_prob`` per contact (default 0, off) the first ticks of
    the response go a wrong lateral way, then the response goes on: the recovery a policy
    needs when it starts the wrong way (the default was 0.3 until session 25; such starts
    taught the policies to alternate between the shelves' responses).
    ``wrong_way="any"`` (default) one of the four directions, drawn uniformly (the
    response's own among them: then the start is not wrong); ``"-x"``, ``"+x"``, ``"-y"`` or
    ``"+y"`` that direction on every base (with the response, a fixed path that needs no
    touch); ``"confusable"`` the way of the response to the base this one is mistaken for
    (``CONFUSABLE_BASE``: -y on the back shelf, -x on the left one, none on the hard slope,
    +x on the sponge), the mistake the learned policies make (with ``"any"`` only a quarter
    of a flat bump's wrong starts go the other flat's way). Session 19 measured it on one
    set of demonstrations: no better than ``"any"`` (docs/reproduce.md).
    ``response_noise_ticks`` is how many: a whole number (default 3), or (low, high) drawn
    uniformly per perturbation. Longer wrong starts (3-15 ticks, session 15) taught the
    vision-only policy a search (try a way, switch when the peg does not drop, seen in the
    camera), which no person knowing the base demonstrates: it passed 15 of 16 trials.
    With probability ``hesitation_prob`` a contact whose response starts the right way
    starts it after a pause instead: for ``hesitation_ticks`` ticks (a whole number or
    (low, high), default 3-8, 0.3-0.8 s) the arm holds still on the bump, as a person does
    while feeling what was touched, and the label is already the response. In such a tick
    nothing the arm does shows the way (no motion in the camera, no slide in the gel's
    shear or the microphone's scraping), so the label can be read only from what the contact
    itself feels and sounds like.
    As in DART (Laskey et al., CoRL 2017), the perturbed action is executed (``action``)
    and the expert's own is the label (``expert_action``, what the recorder stores), so a
    policy learns to correct, not to copy the perturbation or its own motion.

    Inputs ``panda.tcp_pose_measured``, ``object.force_W`` (and
    ``plant.contact_results`` for ``by_contact``); outputs ``action`` (3, executed) and
    ``expert_action`` (3, the label). State: abstract memory (phase, counters, target,
    RNG), the executed action and the label.
    """

    def __init__(self, scene: PackingScene, *, response: str | None = None, react: bool = True,
                 rate_hz: float = 10.0, step: float = 5e-4, contact_threshold: float = 2.0,
                 shift: float | None = None, align_noise: float | None = None, noise_prob: float = 0.05,
                 response_noise_prob: float = RESPONSE_NOISE_PROB,
                 response_noise_ticks: int | tuple[int, int] = RESPONSE_NOISE_TICKS,
                 wrong_way: str = "any",
                 hesitation_prob: float = HESITATION_PROB,
                 hesitation_ticks: int | tuple[int, int] = HESITATION_TICKS,
                 align_tolerance: float = ALIGN_TOLERANCE,
                 approach_clearance: float = 0.008, slide_load: tuple[float, float] = (1.0, 5.0),
                 release_ticks: int = 3, max_slide: float = 0.040, hard_avoid: str = "slide",
                 scene_graph=None, plant=None):
        super().__init__()
        if response is None:
            if scene.base_name not in EXPERT_RESPONSE:
                raise ValueError(f"no expert response for base {scene.base_name!r}")
            response = EXPERT_RESPONSE[scene.base_name]
        if response not in RESPONSES:
            raise ValueError(f"unknown response {response!r}; allowed: {', '.join(RESPONSES)}")
        if shift is None:
            shift = g.REAL_RESPONSE_SHIFT if scene.base_name == "real_objects" else g.RESPONSE_SHIFT
        if not 0.0 <= slide_load[0] < slide_load[1]:
            raise ValueError(f"slide_load must be (low, high) with 0 <= low < high N, got {slide_load}")
        if hard_avoid not in HARD_AVOID_MODES:
            raise ValueError(f"unknown hard_avoid {hard_avoid!r}; allowed: {', '.join(HARD_AVOID_MODES)}")
        self.response = response
        self._hard_avoid = hard_avoid
        self._react = react
        self._step = step
        self._threshold = contact_threshold
        self._shift_ticks = int(round(shift / step))
        self._slide_load = tuple(float(f) for f in slide_load)
        self._release_ticks = int(release_ticks)
        self._max_slide_ticks = int(round(max_slide / step))
        if align_noise is None:
            align_noise = REAL_ALIGN_NOISE if scene.base_name == "real_objects" else ALIGN_NOISE
        if align_noise < 0:
            raise ValueError(f"align_noise must be >= 0 m, got {align_noise}")
        self._align_noise = float(align_noise)
        self._align_tolerance = float(align_tolerance)
        self._noise_prob = noise_prob
        if not 0.0 <= response_noise_prob <= 1.0:
            raise ValueError(f"response_noise_prob must be in [0, 1], got {response_noise_prob}")
        self._response_noise_prob = float(response_noise_prob)
        self._response_noise_ticks = tick_range(response_noise_ticks, "response_noise_ticks")
        if wrong_way not in WRONG_WAY_MODES:
            raise ValueError(f"unknown wrong_way {wrong_way!r}; allowed: {', '.join(WRONG_WAY_MODES)}")
        self._wrong_way = wrong_way
        other = CONFUSABLE_BASE.get(scene.base_name)
        self._confused_way = None if other is None else _SHIFT.get(EXPERT_RESPONSE[other], (0, 0))
        if not 0.0 <= hesitation_prob <= 1.0:
            raise ValueError(f"hesitation_prob must be in [0, 1], got {hesitation_prob}")
        self._hesitation_prob = float(hesitation_prob)
        self._hesitation_ticks = tick_range(hesitation_ticks, "hesitation_ticks")
        self._approach_clearance = approach_clearance
        self._base_code = base_code(scene.base_name)
        self._p_target = pocket_centre_W(scene)
        self._p_TTip = scene.X_TO @ np.array([0.0, 0.0, scene.object_half_length])
        self.DeclareAbstractInputPort("panda.tcp_pose_measured", AbstractValue.Make(RigidTransform()))
        self.DeclareVectorInputPort("object.force_W", 3)
        self._hard = {}
        if response == "by_contact":
            if scene_graph is None or plant is None:
                raise ValueError("response 'by_contact' needs the station's plant and scene_graph")
            self._hard, self._object_geometries = _hard_geometries(plant, scene_graph, scene)
            self.DeclareAbstractInputPort("plant.contact_results", AbstractValue.Make(ContactResults()))
        self._mem = self.DeclareAbstractState(AbstractValue.Make(self._initial_memory(0)))
        self._action = self.DeclareDiscreteState(3)
        self._label = self.DeclareDiscreteState(3)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("action", self._action)
        self.DeclareStateOutputPort("expert_action", self._label)

    def _initial_memory(self, seed: int) -> dict:
        rng = np.random.default_rng([seed, 2, self._base_code])
        return {
            "phase": ALIGN, "count": 0, "shift_dir": (0, 0), "avoided": (), "slid": 0,
            "wrong_dir": (0, 0), "wrong_left": 0, "still_left": 0,
            "target_xy": self._p_target[:2] + rng.uniform(-self._align_noise, self._align_noise, 2),
            "rng": rng.bit_generator.state,
        }

    def reset(self, context, seed: int) -> None:
        context.get_mutable_abstract_state(int(self._mem)).set_value(self._initial_memory(seed))
        context.get_mutable_discrete_state(self._action).SetFromVector(np.zeros(3))
        context.get_mutable_discrete_state(self._label).SetFromVector(np.zeros(3))

    def _touched_hard(self, context) -> str | None:
        """Name of a hard object the held object touches now (by_contact only)."""
        results = self.get_input_port(2).Eval(context)
        for i in range(results.num_hydroelastic_contacts()):
            surface = results.hydroelastic_contact_info(i).contact_surface()
            for mine, other in ((surface.id_M(), surface.id_N()), (surface.id_N(), surface.id_M())):
                if mine in self._object_geometries and other in self._hard:
                    return self._hard[other]
        return None

    def _contact_response(self, context, mem) -> tuple[str, tuple[int, int]]:
        if self.response != "by_contact":
            return self.response, _SHIFT.get(self.response, (0, 0))
        hard = self._touched_hard(context)
        if hard is None:
            return "push", (0, 0)
        if hard in mem["avoided"]:
            if self._hard_avoid == "slide" and mem["slid"] < self._max_slide_ticks:
                return "avoid", g.REAL_AVOID_DIRECTION[hard]  # still on it: slide on
            return "push", (0, 0)
        mem["avoided"] = tuple(mem["avoided"]) + (hard,)
        return "avoid", g.REAL_AVOID_DIRECTION[hard]

    def _update(self, context, state):
        mem = dict(context.get_abstract_state(int(self._mem)).get_value())
        rng = np.random.default_rng()
        rng.bit_generator.state = mem["rng"]
        X_WT = self.get_input_port(0).Eval(context)
        load = float(np.linalg.norm(self.get_input_port(1).Eval(context)))
        a = np.zeros(3)
        phase = mem["phase"]
        err = mem["target_xy"] - X_WT.translation()[:2]
        if phase == ALIGN:
            a[:2] = np.where(np.abs(err) > self._align_tolerance, np.sign(err), 0.0)
            tip_height = (X_WT @ self._p_TTip)[2] - self._p_target[2]
            if tip_height > self._approach_clearance:
                a[2] = -1
            if not a[:2].any():
                phase = DESCEND
        contact = self._react and load > self._threshold
        if phase == ALIGN and contact:
            # Only when another policy drives and the expert labels (DAgger): the expert
            # itself stays above the pocket until aligned.
            phase = DESCEND
        sliding = self.response in _SHIFT
        resume = phase == INSERT and contact and (
            self.response == "by_contact" or (sliding and mem["slid"] < self._max_slide_ticks))
        if phase == DESCEND or resume:
            a[:] = [0, 0, -1]
            if contact:
                if self.response != "by_contact":
                    if self._response_noise_prob > 0 and rng.random() < self._response_noise_prob:
                        mem["wrong_left"] = _draw_ticks(rng, self._response_noise_ticks)
                        if self._wrong_way in _NAMED_WAYS:
                            mem["wrong_dir"] = _NAMED_WAYS[self._wrong_way]
                        elif self._wrong_way == "confusable" and self._confused_way is not None:
                            mem["wrong_dir"] = self._confused_way
                        else:
                            mem["wrong_dir"] = _WRONG_WAYS[int(rng.integers(len(_WRONG_WAYS)))]
                    elif self._hesitation_prob > 0 and rng.random() < self._hesitation_prob:
                        mem["still_left"] = _draw_ticks(rng, self._hesitation_ticks)
                kind, direction = self._contact_response(context, mem)
                if kind == "push":
                    phase = INSERT
                elif sliding or self._hard_avoid == "slide":
                    phase, mem["count"], mem["shift_dir"] = SLIDE, 0, tuple(direction)
                else:
                    phase, mem["count"], mem["shift_dir"] = BACK_OFF, 0, tuple(direction)
        if phase == SLIDE:
            lo, hi = self._slide_load
            a[:2] = mem["shift_dir"]
            a[2] = 1 if load > hi else (-1 if load < lo else 0)
            mem["slid"] += 1
            mem["count"] = mem["count"] + 1 if load < 0.5 * lo else 0
            if mem["count"] >= self._release_ticks or mem["slid"] >= self._max_slide_ticks:
                phase = INSERT
        if phase == BACK_OFF:
            a[:] = [0, 0, 1]
            mem["count"] += 1
            if mem["count"] >= 4:
                phase, mem["count"] = SHIFT, 0
        if phase == SHIFT:
            dx, dy = mem["shift_dir"]
            a[:] = [dx, dy, 0]
            mem["count"] += 1
            if mem["count"] >= self._shift_ticks:
                phase = INSERT
        elif phase == INSERT:
            a[:] = [0, 0, -1]
        executed = a.copy()
        if mem["wrong_left"] > 0:
            wrong = mem["wrong_dir"]
            if tuple(int(v) for v in a[:2]) == wrong:  # drawn before the response was known
                wrong = (-wrong[0], -wrong[1])
            executed[:2] = wrong
            mem["wrong_left"] -= 1
        elif mem["still_left"] > 0:
            executed[:] = 0.0
            mem["still_left"] -= 1
        elif phase in (ALIGN, INSERT) and rng.random() < self._noise_prob:
            executed[:2] = rng.integers(-1, 2, size=2)
        mem["phase"] = phase
        mem["rng"] = rng.bit_generator.state
        state.get_mutable_abstract_state(int(self._mem)).set_value(mem)
        state.get_mutable_discrete_state(self._action).SetFromVector(executed)
        state.get_mutable_discrete_state(self._label).SetFromVector(a)


def _draw_ticks(rng, ticks: tuple[int, int]) -> int:
    """A perturbation's length in ticks from its (low, high) range (no draw when fixed)."""
    lo, hi = ticks
    return lo if lo == hi else int(rng.integers(lo, hi + 1))


def _hard_geometries(plant, scene_graph, scene: PackingScene):
    """GeometryIds of the base's hard objects (name by id) and of the held object."""
    inspector = scene_graph.model_inspector()
    hard, mine = {}, set()
    for gid in inspector.GetAllGeometryIds():
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        name = inspector.GetName(gid).split("::")[-1]
        if body.index() == scene.base_body.index() and name in g.REAL_AVOID_DIRECTION:
            hard[gid] = name
        if body.index() == scene.object_body.index():
            mine.add(gid)
    return hard, mine


def make_expert(station, **kw) -> ScriptedPackingPolicy:
    """The scripted expert for the station's base (stands in for the human demos)."""
    return ScriptedPackingPolicy(station.scene, rate_hz=station.scenario.policy_rate_hz,
                                 step=station.scenario.packing.step, plant=station.plant,
                                 scene_graph=station.scene_graph, **kw)
