"""Dimensions shared by the model files in ``models/`` and the task code.

The model files are generated from these numbers by :mod:`mulsa_drake.modelgen`
(``python -m mulsa_drake.modelgen``), and a test checks the committed files match,
so scene geometry and task logic never drift apart. All lengths in metres.

Frames: the world W has +x pointing away from the robot ("back"), +y to the
robot's left ("left"), +z up. The packing base frame B sits at the centre of
the pocket's rim (top opening), axes aligned with W.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# --- Franka Panda, modified (Craig) DH: (a_{i-1}, d_i, alpha_{i-1}) per joint --------
PANDA_MDH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
PANDA_FLANGE_D = 0.107
PANDA_JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
PANDA_MAX_VELOCITY = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
PANDA_MAX_TORQUE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
PANDA_LINK_MASSES = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)
PANDA_BASE_MASS = 2.81
PANDA_READY_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)

# --- Panda hand with GelSight fingertips -----------------------------------------------
HAND_MASS = 0.73  # kg, hand body (fingers separate)
FINGER_MASS = 0.015
HAND_YAW_ON_FLANGE = -math.pi / 4
FINGER_JOINT_Z = 0.0584  # finger joints above the hand frame origin (along hand +z)
FINGERTIP_Z = 0.1034  # fingertip (pad) centre beyond the flange, along hand +z
FINGER_TRAVEL = 0.04
FINGER_SIZE = (0.022, 0.012, 0.060)  # x (width), y (thickness), z (length from joint)
# GelSight elastomer: contact area 24 mm (along finger) x 18 mm (across), 3 mm thick.
GEL_LENGTH = 0.024
GEL_WIDTH = 0.018
GEL_THICKNESS = 0.003
GEL_MODULUS = 3.0e5  # Pa, soft silicone
GEL_DISSIPATION = 5.0  # s/m, Hunt-Crossley
GEL_FRICTION = 1.0
PAD_CENTER_IN_FINGER_Z = FINGERTIP_Z - FINGER_JOINT_Z  # 0.045

# --- Dense packing: peg and base -------------------------------------------------------
PEG_RADIUS = 0.0125
PEG_LENGTH = 0.110
PEG_MASS = 0.050  # kg, printed PLA with infill
PEG_GRASP_FROM_TOP = 0.025  # pad centre this far below the peg's top face
PEG_MODULUS = 1.0e7  # Pa: "hard" compliant PLA (so it makes hydroelastic contact)
PEG_FRICTION = 0.5

POCKET_HALF = 0.045  # pocket is 90 x 90 mm
POCKET_DEPTH = 0.080
BASE_HALF = 0.070  # base block footprint 140 x 140 mm
WALL_HEIGHT = 0.060  # the two walls above the rim (back and left edges)
WALL_THICKNESS = 0.008
BASE_RIM_HEIGHT = 0.090  # rim height above the table (z of frame B in W); floor bottom on the table
BASE_POSITION_W = (0.50, 0.0)  # (x, y) of B in W

BUMP_DEPTH = 0.025  # flat bumps: top face this far below the rim
# The flat shelves' inner edges lie this far from the pocket centre towards their own side
# (back shelf: x > FLAT_SHELF_EDGE; left shelf: y > FLAT_SHELF_EDGE). A peg aligned within
# the expert's spread (tasks.packing.ALIGN_NOISE, smaller) lands with its axis off the shelf,
# so the shelf carries a crescent of the tip and its support acts off the peg's axis: towards
# +y_W on the left shelf, a moment the two pads share unequally (what touch tells apart). With
# the edge through the centre a peg aligned over the left shelf was supported nearly on its
# axis and felt like one on the back shelf.
FLAT_SHELF_EDGE = 0.005
INSERTION_DEPTH = 0.055  # success: peg tip at least this far below the rim
RESPONSE_SHIFT = 0.025  # lateral shift that clears a bump
CORNER_BLOCK_FROM = -0.016  # flat bases: a block fills x, y < this (front-right corner)
# 45 deg slope: z = -(SLOPE_OFFSET + x) in B (for x between its ends)
SLOPE_OFFSET = 0.035
SLOPE_X_HIGH = -0.015  # slope starts here (flat top for x below)
HARD_SLOPE_X_LOW = 0.008  # hard wedge ends here; gap for x above
SOFT_SLOPE_X_LOW = 0.020  # sponge wedge ends here
SOFT_BLOCKER_X = 0.020  # soft base: hard step for x above this ...
SOFT_BLOCKER_TOP = -0.040  # ... with its top face here
SPONGE_MODULUS = 3.0e4  # Pa
SPONGE_DISSIPATION = 20.0  # s/m: strongly dissipative
BASE_MODULUS = 1.0e7

PACKING_BASES = ("hard_slanted", "soft_slanted", "back_flat", "left_flat", "real_objects")
PRINTED_BASES = PACKING_BASES[:4]


@dataclass(frozen=True)
class Box:
    """A box in frame B: centre, full size, pitch about y and yaw about z."""

    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    material: str = "pla"
    pitch: float = 0.0
    color: tuple[float, float, float, float] = (0.85, 0.85, 0.80, 1.0)
    yaw: float = 0.0  # about z, applied after the pitch (SDF roll-pitch-yaw)


def _span_box(name, x0, x1, y0, y1, z0, z1, **kw) -> Box:
    return Box(name, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), (x1 - x0, y1 - y0, z1 - z0), **kw)


def base_shell_boxes() -> list[Box]:
    """The pocket block and the two tall walls shared by the four printed bases."""
    h, b, d, t = POCKET_HALF, BASE_HALF, POCKET_DEPTH, WALL_THICKNESS
    floor_t = 0.010
    c = (0.93, 0.93, 0.93, 1.0)
    return [
        _span_box("floor", -b, b, -b, b, -d - floor_t, -d, color=c),
        _span_box("side_front", -b, -h, -b, b, -d, 0.0, color=c),
        _span_box("side_back", h, b, -b, b, -d, 0.0, color=c),
        _span_box("side_right", -h, h, -b, -h, -d, 0.0, color=c),
        _span_box("side_left", -h, h, h, b, -d, 0.0, color=c),
        _span_box("wall_back", h, h + t, -b, b, 0.0, WALL_HEIGHT, color=(0.95, 0.95, 0.95, 1.0)),
        _span_box("wall_left", -b, h, h, h + t, 0.0, WALL_HEIGHT, color=(0.95, 0.95, 0.95, 1.0)),
    ]


def _slope_box(name: str, x_high: float, x_low: float, thickness: float, **kw) -> Box:
    """A box pitched 45 deg whose top face runs along z = -(SLOPE_OFFSET + x)."""
    length = (x_low - x_high) * math.sqrt(2.0)
    xm = 0.5 * (x_high + x_low)
    zm = -(SLOPE_OFFSET + xm)
    # Unit normal of the top face (pointing up and +x): (1, 0, 1)/sqrt2.
    n = (1 / math.sqrt(2.0), 0.0, 1 / math.sqrt(2.0))
    center = (xm - n[0] * thickness / 2, 0.0, zm - n[2] * thickness / 2)
    # Box x axis along the slope direction (1, 0, -1)/sqrt2: pitch +45 deg about y.
    return Box(name, center, (length, 2 * POCKET_HALF, thickness), pitch=math.pi / 4, **kw)


def bump_boxes(base: str) -> list[Box]:
    """Bump geometry (in B) for one of the four printed bases."""
    h, d = POCKET_HALF, POCKET_DEPTH
    bump_color = (0.80, 0.80, 0.76, 1.0)
    sponge_color = (0.93, 0.82, 0.35, 1.0)
    # The flat bases' front-right corner is taken by a block as high as the shelf
    # (dense packing: the pocket is crowded), so the way off a shelf is along one
    # axis only: a diagonal move that would clear either shelf lands on the block.
    c = CORNER_BLOCK_FROM
    corner = _span_box("corner_block", -h, c, -h, c, -d, -BUMP_DEPTH, color=bump_color)
    if base == "back_flat":
        return [_span_box("bump_back", FLAT_SHELF_EDGE, h, -h, h, -d, -BUMP_DEPTH, color=bump_color),
                corner]
    if base == "left_flat":
        return [_span_box("bump_left", -h, h, FLAT_SHELF_EDGE, h, -d, -BUMP_DEPTH, color=bump_color),
                corner]
    top_flat = -(SLOPE_OFFSET + SLOPE_X_HIGH)  # -0.020
    if base == "hard_slanted":
        return [
            _span_box("bump_flat", -h, SLOPE_X_HIGH, -h, h, -d, top_flat, color=bump_color),
            _slope_box("bump_slope", SLOPE_X_HIGH, HARD_SLOPE_X_LOW, 0.030, color=bump_color),
        ]
    if base == "soft_slanted":
        return [
            _span_box(
                "sponge_flat", -h, SLOPE_X_HIGH, -h, h, -d, top_flat,
                material="sponge", color=sponge_color,
            ),
            _slope_box("sponge_slope", SLOPE_X_HIGH, SOFT_SLOPE_X_LOW, 0.045,
                       material="sponge", color=sponge_color),
            _span_box("bump_step", SOFT_BLOCKER_X, h, -h, h, -d, SOFT_BLOCKER_TOP, color=bump_color),
        ]
    raise ValueError(f"unknown printed base {base!r}; allowed: {', '.join(PRINTED_BASES)}")


# --- Real-object box (Table 2): a glass into a crowded box ------------------------------
# The box (frame B at the centre of its top opening) holds, around the free slot
# in its middle: a plastic plate (hard) lying on a stack over the left part of the
# slot, a stuffed toy (soft) filling the right part below the plate's level, a thin
# metal board (hard) standing behind the slot, and a towel (soft) on the floor.
# A glass at the slot centre first meets the plate: a person slides it away from the
# plate (-y) until it drops off the plate's edge, meets the toy, squeezes it, and
# reaches the insertion depth.
GLASS_RADIUS = 0.030
GLASS_HEIGHT = 0.100
GLASS_MASS = 0.150
GLASS_GRASP_FROM_TOP = 0.025
GLASS_MODULUS = 5.0e7
BOX_INNER_HALF = (0.080, 0.075)  # x, y half sizes of the box's inside
BOX_DEPTH = 0.100
BOX_WALL = 0.005
REAL_INSERTION_DEPTH = 0.060
REAL_RESPONSE_SHIFT = 0.020
TOY_MODULUS = 5.0e3  # Pa: a stuffed toy squeezes easily
TOWEL_MODULUS = 2.0e4
SOFT_DISSIPATION = 30.0
# Hard objects a person avoids, with the direction (in B) that moves the glass away.
REAL_AVOID_DIRECTION = {"plastic_plate": (0, -1), "metal_board": (-1, 0)}


def real_objects_boxes() -> list[Box]:
    hx, hy, d, t = BOX_INNER_HALF[0], BOX_INNER_HALF[1], BOX_DEPTH, BOX_WALL
    card = (0.76, 0.60, 0.40, 1.0)
    return [
        _span_box("box_floor", -hx - t, hx + t, -hy - t, hy + t, -d - t, -d, material="wood", color=card),
        _span_box("box_front", -hx - t, -hx, -hy - t, hy + t, -d, 0.0, material="wood", color=card),
        _span_box("box_back", hx, hx + t, -hy - t, hy + t, -d, 0.0, material="wood", color=card),
        _span_box("box_right", -hx, hx, -hy - t, -hy, -d, 0.0, material="wood", color=card),
        _span_box("box_left", -hx, hx, hy, hy + t, -d, 0.0, material="wood", color=card),
        _span_box("towel", -hx, 0.038, -hy, hy, -d, -0.085, material="fabric", color=(0.35, 0.55, 0.80, 1.0)),
        _span_box("metal_board", 0.038, 0.041, -hy, hy, -d, -0.020, material="metal_sheet",
                  color=(0.62, 0.64, 0.68, 1.0)),
        _span_box("plate_stack", -hx, 0.038, 0.040, hy, -0.085, -0.033, material="wood", color=card),
        _span_box("plastic_plate", -0.060, 0.036, 0.012, hy, -0.033, -0.030, material="plastic_plate",
                  color=(0.95, 0.95, 0.98, 1.0)),
        _span_box("stuffed_toy", -hx, 0.038, -hy, -0.012, -0.085, -0.040, material="stuffed_toy",
                  color=(0.85, 0.45, 0.50, 1.0)),
    ]


# --- Pouring: two cylinder cups, 1 mm beads, an electronic scale ------------------------
# Frames: O the held cup (origin at the centre of its inner bottom, +z its axis, +x
# towards the pouring lip), F the fixed cup (same convention), S the scale (origin at
# the centre of its weighing plate's top). The cups are 16-sided thin-walled prisms
# (walls of boxes around the axis plus a bottom disc); the bead model treats their
# inside as a cylinder of the inner (apothem) radius.
CUP_SIDES = 16
CUP_WALL = 0.002  # wall thickness
CUP_BOTTOM = 0.003  # bottom thickness
HELD_CUP_RADIUS = 0.028  # inner radius (apothem of the inner walls)
HELD_CUP_HEIGHT = 0.040  # inner depth: rim this far above the inner bottom
HELD_CUP_MASS = 0.030  # kg, the empty cup
FIXED_CUP_RADIUS = 0.024
FIXED_CUP_HEIGHT = 0.080
FIXED_CUP_MASS = 0.040
# The grasp: the TCP lies HELD_GRASP_BELOW_RIM below the rim, HELD_GRASP_BEHIND_AXIS behind
# the axis (away from the lip), and the approach axis (TCP +z) points HELD_GRASP_DIP below
# the cup's horizontal towards the lip, so the hand body clears the back of the rim.
HELD_GRASP_BELOW_RIM = 0.008
HELD_GRASP_BEHIND_AXIS = 0.006
HELD_GRASP_DIP = math.radians(15.0)
# The held cup's two gripped walls (facing +-y) stand this much proud of the others (a
# flat grip band), so each pad touches one flat face only (SAP cost grows with faces).
HELD_GRIP_PROUD = 0.0015
SCALE_SIZE = (0.14, 0.14, 0.030)  # the scale body (x, y, height); weighing plate on top
SCALE_POSITION_W = (0.50, 0.0)  # nominal ("training") position of the scale and cup axis
POUR_TCP_HEIGHT = 0.160  # z of the TCP in W during pouring (no z action)
# 1 mm glass beads (FACTS.md): 1.31 mg each, bulk density of a random packing.
BEAD_DIAMETER = 0.001
BEAD_MASS = 1.31e-6  # kg
BEAD_BULK_DENSITY = 1500.0  # kg/m^3 (particle 2500 x packing fraction 0.6)
BEAD_REPOSE_DEG = 24.0  # angle of repose of glass beads


def cup_capacity_g(radius: float, height: float) -> float:
    """Bead mass (g) that fills a cup of this inner radius and depth to the rim."""
    return 1000.0 * BEAD_BULK_DENSITY * math.pi * radius * radius * height


def cup_boxes(radius: float, height: float, *, material: str = "plastic_plate",
              color: tuple[float, float, float, float] = (0.95, 0.95, 0.95, 1.0),
              grip_proud: float = 0.0) -> list[Box]:
    """The walls of a cup (frame at the inner bottom centre): CUP_SIDES boxes around +z.

    Wall k faces azimuth 2 pi k / CUP_SIDES (k = 0 at +x, the pouring lip; k = 4 and 12
    at +y / -y, where the gel pads grip; those two are ``grip_proud`` thicker outwards).
    Inner faces at ``radius`` (the apothem); each wall is wide enough to close the outer
    corners. The bottom is a disc (see ``modelgen``), not a box.
    """
    t = CUP_WALL
    width = 2.0 * (radius + t) * math.tan(math.pi / CUP_SIDES)
    out = []
    for k in range(CUP_SIDES):
        a = 2.0 * math.pi * k / CUP_SIDES
        tk = t + (grip_proud if k in (CUP_SIDES // 4, 3 * CUP_SIDES // 4) else 0.0)
        c = radius + tk / 2
        out.append(Box(f"wall_{k:02d}", (c * math.cos(a), c * math.sin(a), height / 2),
                       (tk, width, height), material=material, color=color, yaw=a))
    return out
