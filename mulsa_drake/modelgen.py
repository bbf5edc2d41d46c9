"""Generates the model files under ``models/`` from :mod:`mulsa_drake.geometry`.

Run ``python -m mulsa_drake.modelgen`` after changing a dimension; a test checks
that the committed files equal what this module writes.

* ``panda/panda_arm.urdf``: the Franka Panda arm from its published modified-DH
  kinematics, joint limits and link masses; link inertias are those of solid
  cylinders (radius 5 cm) along each link's segment. Meshcat draws each link as a
  cylinder with sphere caps; the camera renders ``panda/meshes/link<i>_camera.obj``
  instead, one low-poly capsule of the same size (far cheaper to render).
* ``panda/panda_hand_gelsight.urdf``: the Panda hand, two prismatic fingers, and a
  GelSight pad on each fingertip (compliant-hydroelastic elastomer on a rigid
  backing) with its sensing frame ``gelsight_left`` / ``gelsight_right``.
* ``packing/peg.sdf`` and ``packing/base_<name>.sdf`` for the four printed bases.
* ``pouring/held_cup.sdf``, ``pouring/fixed_cup.sdf`` (thin-walled 16-sided cups) and
  ``pouring/scale.sdf`` for the pouring task.
* ``packing/meshes/base_<name>_visual_<k>.obj`` and ``pouring/meshes/<cup>_visual_0.obj``:
  the bases and cups are collision boxes, drawn as one flat-shaded mesh of the same faces
  per colour (the renderer's cost grows with the number of geometries, not faces).
"""

from __future__ import annotations

import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix

from mulsa_drake import geometry as g

MODELS_DIR = Path(__file__).resolve().parent.parent / "models"

_WHITE = "0.93 0.93 0.93 1"
_DARK = "0.25 0.25 0.27 1"


def _f(x: float) -> str:
    return f"{x:.9g}"


def _v(xs) -> str:
    return " ".join(_f(float(x)) for x in xs)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rpy_of(R: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw (URDF convention, R = Rz(y) Ry(p) Rx(r)); robust at gimbal lock."""
    rpy = RollPitchYaw(RotationMatrix(np.asarray(R, float)))
    return rpy.roll_angle(), rpy.pitch_angle(), rpy.yaw_angle()


def _cylinder_inertia(m: float, r: float, p0, p1) -> tuple[np.ndarray, np.ndarray]:
    """COM and rotational inertia (about COM) of a solid cylinder from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    seg = p1 - p0
    L = float(np.linalg.norm(seg))
    u = seg / L if L > 1e-9 else np.array([0.0, 0.0, 1.0])
    L = max(L, 0.08)
    i_perp = m * (3 * r * r + L * L) / 12.0
    i_axial = m * r * r / 2.0
    Ic = i_perp * (np.eye(3) - np.outer(u, u)) + i_axial * np.outer(u, u)
    return 0.5 * (p0 + p1), Ic


# Visual elements the camera does not render (Meshcat shows them) and the ones only
# the camera renders (see _capsule_obj).
_NO_PERCEPTION = '      <drake:perception_properties enabled="false"/>\n'
_NO_ILLUSTRATION = '      <drake:illustration_properties enabled="false"/>\n'


def _capsule_visual(name: str, p0, p1, r: float, color: str, perception: bool = True) -> str:
    """A cylinder (with sphere caps) from p0 to p1 as URDF visual elements.

    ``perception=False`` keeps them out of the camera (illustration only)."""
    extra = "" if perception else _NO_PERCEPTION
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    seg = p1 - p0
    L = float(np.linalg.norm(seg))
    out = []
    if L > 1e-6:
        z = seg / L
        x = np.cross([0, 0, 1.0], z) if abs(z[2]) < 0.99 else np.array([1.0, 0, 0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.column_stack([x, y, z])
        rpy = _rpy_of(R)
        mid = 0.5 * (p0 + p1)
        out.append(
            f'    <visual name="{name}_body">\n'
            f'      <origin xyz="{_v(mid)}" rpy="{_v(rpy)}"/>\n'
            f'      <geometry><cylinder radius="{_f(r)}" length="{_f(L)}"/></geometry>\n'
            f'      <material name="{name}_mat"><color rgba="{color}"/></material>\n'
            f"{extra}    </visual>\n"
        )
    for k, p in enumerate((p0, p1)):
        out.append(
            f'    <visual name="{name}_cap{k}">\n'
            f'      <origin xyz="{_v(p)}"/>\n'
            f'      <geometry><sphere radius="{_f(r)}"/></geometry>\n'
            f'      <material name="{name}_cap_mat"><color rgba="{color}"/></material>\n'
            f"{extra}    </visual>\n"
        )
    return "".join(out)


def _segment_frame(p0, p1) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation whose z is along p0 -> p1, the midpoint and the length."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    seg = p1 - p0
    L = float(np.linalg.norm(seg))
    z = seg / L if L > 1e-6 else np.array([0.0, 0.0, 1.0])
    x = np.cross([0, 0, 1.0], z) if abs(z[2]) < 0.99 else np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z]), 0.5 * (p0 + p1), L


# The camera's arm: one smooth capsule mesh per link in place of a cylinder and two
# spheres. VTK tessellates every sphere finely (about 0.6 ms a frame each on llvmpipe),
# so the 16 caps cost more than the rest of the arm; 32 x 18 facets look the same at the
# camera's resolution.
CAMERA_MESH_SEGMENTS = 32  # around the axis
CAMERA_MESH_CAP_RINGS = 8  # per hemisphere, pole excluded


def _capsule_obj(p0, p1, r: float, comment: str) -> str:
    """Wavefront OBJ of a capsule (radius r) from p0 to p1, with smooth vertex normals."""
    R, mid, L = _segment_frame(p0, p1)
    n, k = CAMERA_MESH_SEGMENTS, CAMERA_MESH_CAP_RINGS
    # Latitude rings from the -z pole to the +z pole; the two equators are the
    # cylinder's ends (same normals, so the shading is continuous).
    rings = [(-L / 2, -math.pi / 2 + math.pi / 2 * j / k) for j in range(1, k + 1)]
    rings += [(L / 2, math.pi / 2 * j / k) for j in range(k)]
    normals = [np.array([0.0, 0.0, -1.0])]
    points = [np.array([0.0, 0.0, -L / 2 - r])]
    for zc, lat in rings:
        for a in range(n):
            phi = 2 * math.pi * a / n
            nv = np.array([math.cos(lat) * math.cos(phi), math.cos(lat) * math.sin(phi), math.sin(lat)])
            normals.append(nv)
            points.append(np.array([0.0, 0.0, zc]) + r * nv)
    normals.append(np.array([0.0, 0.0, 1.0]))
    points.append(np.array([0.0, 0.0, L / 2 + r]))

    def ring(i: int, a: int) -> int:  # 1-based OBJ index
        return 2 + i * n + a % n

    top = len(points)
    faces = [(1, ring(0, a + 1), ring(0, a)) for a in range(n)]
    for i in range(len(rings) - 1):
        for a in range(n):
            q = (ring(i, a), ring(i, a + 1), ring(i + 1, a + 1), ring(i + 1, a))
            faces += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
    faces += [(ring(len(rings) - 1, a), ring(len(rings) - 1, a + 1), top) for a in range(n)]
    out = [f"# Generated by mulsa_drake.modelgen: {comment} (link frame, m)."]
    out += ["v " + " ".join(f"{round(c, 6) + 0.0:.6f}" for c in mid + R @ pt) for pt in points]
    out += ["vn " + " ".join(f"{round(c, 5) + 0.0:.5f}" for c in R @ nv) for nv in normals]
    out += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in faces]
    return "\n".join(out) + "\n"


def _camera_mesh_visual(name: str, color: str) -> str:
    """A perception-only visual: the camera's mesh models/panda/meshes/<name>.obj."""
    return (
        f'    <visual name="{name}">\n'
        f'      <geometry><mesh filename="package://mulsa_drake_models/panda/meshes/{name}.obj"/></geometry>\n'
        f'      <material name="{name}_mat"><color rgba="{color}"/></material>\n'
        f"{_NO_ILLUSTRATION}    </visual>\n"
    )


def _housing_visual(name: str, r: float, length: float, color: str = _DARK, z: float = 0.0) -> str:
    return (
        f'    <visual name="{name}">\n'
        f'      <origin xyz="0 0 {_f(z)}"/>\n'
        f'      <geometry><cylinder radius="{_f(r)}" length="{_f(length)}"/></geometry>\n'
        f'      <material name="{name}_mat"><color rgba="{color}"/></material>\n'
        "    </visual>\n"
    )


def _inertial(m: float, com, I: np.ndarray) -> str:
    return (
        "    <inertial>\n"
        f'      <origin xyz="{_v(com)}"/>\n'
        f'      <mass value="{_f(m)}"/>\n'
        f'      <inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
        f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>\n'
        "    </inertial>\n"
    )


def _joint_origin(a: float, d: float, alpha: float) -> tuple[np.ndarray, tuple]:
    """Pose of joint frame i in link i-1 for modified DH (theta = 0)."""
    xyz = np.array([a, -d * math.sin(alpha), d * math.cos(alpha)])
    return xyz, (alpha, 0.0, 0.0)


def _arm_capsules() -> dict[int, tuple[tuple, tuple, float]]:
    """Per link i (0 = base): the visual capsule's segment (link frame) and radius."""
    mdh = g.PANDA_MDH
    # Segment (in link i) from its origin to the next joint's origin.
    nxt = []
    for i in range(7):
        if i < 6:
            a, d, al = mdh[i + 1]
            xyz, _ = _joint_origin(a, d, al)
        else:
            xyz = np.array([0.0, 0.0, g.PANDA_FLANGE_D])
        nxt.append(xyz)
    # Visual segments per link, chosen so that the chain reads as a Panda.
    segs = {
        1: ((0, 0, -0.19), (0, 0, 0.0)),
        2: ((0, 0, 0), (0, -0.19, 0)),
        3: ((0, 0, -0.12), tuple(nxt[2])),
        4: ((0, 0, 0), (-0.0825, 0.12, 0)),
        5: ((0, 0, -0.26), (0, 0, 0)),
        6: ((0, 0, 0), tuple(nxt[5])),
        7: ((0, 0, 0), (0, 0, 0.075)),
    }
    radii = {1: 0.06, 2: 0.06, 3: 0.055, 4: 0.055, 5: 0.05, 6: 0.045, 7: 0.04}
    caps = {0: ((-0.03, 0, 0.05), (0, 0, 0.14), 0.07)}
    caps.update({i: (*segs[i], radii[i]) for i in range(1, 8)})
    return caps


def arm_camera_meshes() -> dict[str, str]:
    """models/ path -> OBJ text of the camera's capsule for each arm link."""
    return {f"panda/meshes/link{i}_camera.obj": _capsule_obj(p0, p1, r, f"the camera's panda_link{i}")
            for i, (p0, p1, r) in _arm_capsules().items()}


def panda_arm_urdf() -> str:
    mdh = g.PANDA_MDH
    capsules = _arm_capsules()
    out = ['<?xml version="1.0"?>\n',
           "<!-- Generated by mulsa_drake.modelgen from the published Panda MDH table. -->\n",
           '<robot name="panda" xmlns:drake="http://drake.mit.edu">\n']
    # Base link 0.
    com, I = _cylinder_inertia(g.PANDA_BASE_MASS, 0.08, (0, 0, 0), (0, 0, 0.14))
    out.append('  <link name="panda_link0">\n')
    out.append(_inertial(g.PANDA_BASE_MASS, com, I))
    p0, p1, r = capsules[0]
    out.append(_capsule_visual("link0", p0, p1, r, _WHITE, perception=False))
    out.append(_camera_mesh_visual("link0_camera", _WHITE))
    out.append(
        '    <visual name="link0_plate">\n      <origin xyz="0 0 0.005"/>\n'
        '      <geometry><box size="0.24 0.2 0.01"/></geometry>\n'
        f'      <material name="link0_plate_mat"><color rgba="{_DARK}"/></material>\n    </visual>\n'
    )
    out.append("  </link>\n")
    for i in range(1, 8):
        m = g.PANDA_LINK_MASSES[i - 1]
        p0, p1, r = capsules[i]
        com, I = _cylinder_inertia(m, 0.05, p0, p1)
        out.append(f'  <link name="panda_link{i}">\n')
        out.append(_inertial(m, com, I))
        out.append(_capsule_visual(f"link{i}", p0, p1, r, _WHITE, perception=False))
        out.append(_camera_mesh_visual(f"link{i}_camera", _WHITE))
        out.append(_housing_visual(f"link{i}_joint", r + 0.004, 0.04))
        out.append("  </link>\n")
    for i in range(1, 8):
        a, d, al = mdh[i - 1]
        xyz, rpy = _joint_origin(a, d, al)
        lo, hi = g.PANDA_JOINT_LIMITS[i - 1]
        out.append(
            f'  <joint name="panda_joint{i}" type="revolute">\n'
            f'    <parent link="panda_link{i - 1}"/>\n    <child link="panda_link{i}"/>\n'
            f'    <origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" '
            f'effort="{_f(g.PANDA_MAX_TORQUE[i - 1])}" velocity="{_f(g.PANDA_MAX_VELOCITY[i - 1])}"/>\n'
            '    <dynamics damping="0.5"/>\n'
            "  </joint>\n"
        )
        out.append(
            f'  <transmission name="panda_tran{i}">\n'
            '    <type>transmission_interface/SimpleTransmission</type>\n'
            f'    <joint name="panda_joint{i}">\n'
            '      <hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface>\n'
            "    </joint>\n"
            f'    <actuator name="panda_motor{i}">\n      <mechanicalReduction>1</mechanicalReduction>\n'
            "    </actuator>\n  </transmission>\n"
        )
    # Flange link 8 (massless frame body).
    out.append('  <link name="panda_link8"/>\n')
    out.append(
        '  <joint name="panda_joint8" type="fixed">\n'
        '    <parent link="panda_link7"/>\n    <child link="panda_link8"/>\n'
        f'    <origin xyz="0 0 {_f(g.PANDA_FLANGE_D)}" rpy="0 0 0"/>\n  </joint>\n'
    )
    out.append("</robot>\n")
    return "".join(out)


def _proximity(
    *, compliant: bool, modulus: float | None = None, dissipation: float = 5.0,
    mu: float = 0.5, resolution: float | None = None,
) -> str:
    """Drake URDF proximity properties (values as ``value`` attributes)."""
    lines = ["      <drake:proximity_properties>\n"]
    lines.append("        <drake:compliant_hydroelastic/>\n" if compliant else "        <drake:rigid_hydroelastic/>\n")
    if compliant:
        lines.append(f'        <drake:hydroelastic_modulus value="{_f(modulus)}"/>\n')
    if resolution is not None:
        lines.append(f'        <drake:mesh_resolution_hint value="{_f(resolution)}"/>\n')
    lines.append(f'        <drake:hunt_crossley_dissipation value="{_f(dissipation)}"/>\n')
    lines.append(f'        <drake:mu_dynamic value="{_f(mu)}"/>\n')
    lines.append(f'        <drake:mu_static value="{_f(mu)}"/>\n')
    lines.append("      </drake:proximity_properties>\n")
    return "".join(lines)


def _box_inertia(m: float, size) -> np.ndarray:
    x, y, z = size
    return np.diag([m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12])


def panda_hand_urdf() -> str:
    hand_size = (0.06, 0.20, 0.07)
    out = ['<?xml version="1.0"?>\n',
           "<!-- Generated by mulsa_drake.modelgen: Panda hand with GelSight fingertips. -->\n",
           '<robot name="panda_hand" xmlns:drake="http://drake.mit.edu">\n']
    out.append('  <link name="panda_hand">\n')
    out.append(_inertial(g.HAND_MASS, (0, 0, 0.035), _box_inertia(g.HAND_MASS, hand_size)))
    out.append(
        '    <visual name="hand_body">\n      <origin xyz="0 0 0.035"/>\n'
        f'      <geometry><box size="{_v(hand_size)}"/></geometry>\n'
        f'      <material name="hand_mat"><color rgba="{_WHITE}"/></material>\n    </visual>\n'
        '    <visual name="hand_mount">\n      <origin xyz="0 0 0.005"/>\n'
        '      <geometry><cylinder radius="0.04" length="0.01"/></geometry>\n'
        f'      <material name="hand_mount_mat"><color rgba="{_DARK}"/></material>\n    </visual>\n'
        '    <collision name="hand_collision">\n      <origin xyz="0 0 0.035"/>\n'
        f'      <geometry><box size="{_v(hand_size)}"/></geometry>\n'
        + _proximity(compliant=False, mu=0.5)
        + "    </collision>\n"
    )
    out.append("  </link>\n")
    # Tool centre point: the fingertip (pad) centre.
    out.append(f'  <frame name="panda_hand_tcp" link="panda_hand" xyz="0 0 {_f(g.FINGERTIP_Z)}" rpy="0 0 0"/>\n')
    fx, fy, fz = g.FINGER_SIZE
    t = g.GEL_THICKNESS
    # Sensing frame S in finger frame F: x_S = z_F, y_S = -x_F, z_S = -y_F.
    R_FS = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    rpy_FS = _rpy_of(R_FS)
    for side, yaw in (("left", 0.0), ("right", math.pi)):
        link = f"panda_{side}finger"
        out.append(f'  <link name="{link}">\n')
        out.append(_inertial(g.FINGER_MASS, (0, t + fy / 2, fz / 2), _box_inertia(g.FINGER_MASS, g.FINGER_SIZE)))
        out.append(
            f'    <visual name="{side}_finger_body">\n'
            f'      <origin xyz="0 {_f(t + fy / 2)} {_f(fz / 2)}"/>\n'
            f'      <geometry><box size="{_v(g.FINGER_SIZE)}"/></geometry>\n'
            f'      <material name="{side}_finger_mat"><color rgba="{_DARK}"/></material>\n    </visual>\n'
            f'    <visual name="{side}_gel">\n'
            f'      <origin xyz="0 {_f(t / 2)} {_f(g.PAD_CENTER_IN_FINGER_Z)}"/>\n'
            f'      <geometry><box size="{_f(g.GEL_WIDTH)} {_f(t)} {_f(g.GEL_LENGTH)}"/></geometry>\n'
            f'      <material name="{side}_gel_mat"><color rgba="0.75 0.78 0.85 1"/></material>\n'
            "    </visual>\n"
            f'    <collision name="{side}_finger_collision">\n'
            f'      <origin xyz="0 {_f(t + fy / 2)} {_f(fz / 2)}"/>\n'
            f'      <geometry><box size="{_v(g.FINGER_SIZE)}"/></geometry>\n'
            + _proximity(compliant=False, mu=0.5)
            + "    </collision>\n"
            # The gel: a box 2H thick centred on the backing surface, so its pressure
            # field rises from 0 at the gel surface (y = 0) to E at the backing
            # (y = H): p = E * delta / H, the elastic-foundation law.
            '    <collision name="gelsight_pad">\n'
            f'      <origin xyz="0 {_f(t)} {_f(g.PAD_CENTER_IN_FINGER_Z)}"/>\n'
            f'      <geometry><box size="{_f(g.GEL_WIDTH)} {_f(2 * t)} {_f(g.GEL_LENGTH)}"/></geometry>\n'
            + _proximity(compliant=True, modulus=g.GEL_MODULUS, dissipation=g.GEL_DISSIPATION,
                         mu=g.GEL_FRICTION, resolution=0.003)
            + "    </collision>\n"
        )
        out.append("  </link>\n")
        out.append(
            f'  <frame name="gelsight_{side}" link="{link}" '
            f'xyz="0 0 {_f(g.PAD_CENTER_IN_FINGER_Z)}" rpy="{_v(rpy_FS)}"/>\n'
        )
        j = 1 if side == "left" else 2
        out.append(
            f'  <joint name="panda_finger_joint{j}" type="prismatic">\n'
            f'    <parent link="panda_hand"/>\n    <child link="{link}"/>\n'
            f'    <origin xyz="0 0 {_f(g.FINGER_JOINT_Z)}" rpy="0 0 {_f(yaw)}"/>\n'
            '    <axis xyz="0 1 0"/>\n'
            f'    <limit lower="0" upper="{_f(g.FINGER_TRAVEL)}" effort="100" velocity="0.2"/>\n'
            '    <dynamics damping="2.0"/>\n'
            "  </joint>\n"
            f'  <transmission name="panda_finger_tran{j}">\n'
            '    <type>transmission_interface/SimpleTransmission</type>\n'
            f'    <joint name="panda_finger_joint{j}">\n'
            '      <hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface>\n'
            "    </joint>\n"
            f'    <actuator name="panda_finger_motor{j}">\n      <mechanicalReduction>1</mechanicalReduction>\n'
            "    </actuator>\n  </transmission>\n"
        )
    out.append("</robot>\n")
    return "".join(out)


# Soft materials are compliant-hydroelastic (modulus in Pa, Hunt-Crossley s/m);
# everything else in the scenes is rigid (the held objects are compliant "hard").
SOFT_MATERIALS = {
    "sponge": (g.SPONGE_MODULUS, g.SPONGE_DISSIPATION, 0.8),
    "stuffed_toy": (g.TOY_MODULUS, g.SOFT_DISSIPATION, 0.8),
    "fabric": (g.TOWEL_MODULUS, g.SOFT_DISSIPATION, 0.8),
}


def _sdf_proximity(material: str) -> str:
    if material in SOFT_MATERIALS:
        modulus, dissipation, mu = SOFT_MATERIALS[material]
        return (
            "        <drake:proximity_properties>\n"
            "          <drake:compliant_hydroelastic/>\n"
            f"          <drake:hydroelastic_modulus>{_f(modulus)}</drake:hydroelastic_modulus>\n"
            "          <drake:mesh_resolution_hint>0.01</drake:mesh_resolution_hint>\n"
            f"          <drake:hunt_crossley_dissipation>{_f(dissipation)}</drake:hunt_crossley_dissipation>\n"
            f"          <drake:mu_dynamic>{_f(mu)}</drake:mu_dynamic>\n"
            f"          <drake:mu_static>{_f(mu)}</drake:mu_static>\n"
            "        </drake:proximity_properties>\n"
        )
    return (
        "        <drake:proximity_properties>\n"
        "          <drake:rigid_hydroelastic/>\n"
        "          <drake:hunt_crossley_dissipation>2</drake:hunt_crossley_dissipation>\n"
        "          <drake:mu_dynamic>0.4</drake:mu_dynamic>\n"
        "          <drake:mu_static>0.4</drake:mu_static>\n"
        "        </drake:proximity_properties>\n"
    )


def _sdf_box(box: g.Box, visual: bool = True) -> str:
    """The box's collision element and, unless ``visual=False`` (the box is part of a
    merged visual mesh, see _merged_visuals), a visual of the same box."""
    pose = f"{_v(box.center)} 0 {_f(box.pitch)} {_f(box.yaw)}"
    geom = f"<geometry><box><size>{_v(box.size)}</size></box></geometry>"
    out = (
        f'      <collision name="{escape(box.name)}">\n        <pose>{pose}</pose>\n'
        f"        {geom}\n" + _sdf_proximity(box.material) + "      </collision>\n"
    )
    if visual:
        out += (
            f'      <visual name="{escape(box.name)}_visual">\n        <pose>{pose}</pose>\n'
            f"        {geom}\n"
            f"        <material><diffuse>{_v(box.color)}</diffuse></material>\n      </visual>\n"
        )
    return out


# Merged visuals: a body built of many boxes is drawn as one flat-shaded mesh per colour
# (the same faces). The renderer pays per geometry: SceneGraph moves every dynamic
# perception geometry in RenderEngineVtk at each pose update (each plant step, whether or
# not a frame is rendered) and VTK draws each as its own actor. The pouring cups' 2 x 17
# visuals cost the camera-on pouring episode 1.2 s of 11.4 s (RTF 2.16 -> 2.41 merged).
DISC_SEGMENTS = 32  # sides of a merged visual's cylinder (disc)


class _ObjWriter:
    """Accumulates flat-shaded convex pieces into one Wavefront OBJ (body frame, m)."""

    def __init__(self):
        self.v: list[np.ndarray] = []
        self.vn: list[np.ndarray] = []
        self.f: list[str] = []

    def _face(self, idx: list[int], normal: np.ndarray) -> None:
        self.vn.append(normal / np.linalg.norm(normal))
        n = len(self.vn)
        for k in range(1, len(idx) - 1):  # a fan of triangles (the face is convex)
            self.f.append(" ".join(f"{i}//{n}" for i in (idx[0], idx[k], idx[k + 1])))

    def _prism(self, bottom: np.ndarray, top: np.ndarray, centre: np.ndarray) -> None:
        """A convex prism from its bottom and top rings (m x 3, counter-clockwise seen from
        the top); outward normals, found against the prism's centre."""
        m = len(bottom)
        i0 = len(self.v) + 1
        self.v += list(bottom) + list(top)
        b = list(range(i0, i0 + m))
        t = list(range(i0 + m, i0 + 2 * m))

        def add(idx, pts):
            nrm = np.cross(pts[1] - pts[0], pts[2] - pts[0])
            if np.dot(nrm, np.mean(pts, axis=0) - centre) < 0:
                idx, nrm = idx[::-1], -nrm
            self._face(idx, nrm)

        add(b, bottom)
        add(t, top)
        for a in range(m):
            c = (a + 1) % m
            add([b[a], b[c], t[c], t[a]], np.array([bottom[a], bottom[c], top[c], top[a]]))

    def box(self, box: g.Box) -> None:
        R = RollPitchYaw(0.0, box.pitch, box.yaw).ToRotationMatrix().matrix()
        c, h = np.asarray(box.center, float), 0.5 * np.asarray(box.size, float)
        ring = [np.array([-1, -1]), np.array([1, -1]), np.array([1, 1]), np.array([-1, 1])]
        bottom = np.array([c + R @ (h * np.array([x, y, -1])) for x, y in ring])
        top = np.array([c + R @ (h * np.array([x, y, 1])) for x, y in ring])
        self._prism(bottom, top, c)

    def disc(self, radius: float, z0: float, z1: float) -> None:
        """A cylinder about z from z0 to z1 (DISC_SEGMENTS sides)."""
        a = 2 * np.pi * np.arange(DISC_SEGMENTS) / DISC_SEGMENTS
        xy = radius * np.column_stack([np.cos(a), np.sin(a)])
        self._prism(np.column_stack([xy, np.full(len(a), z0)]), np.column_stack([xy, np.full(len(a), z1)]),
                    np.array([0.0, 0.0, 0.5 * (z0 + z1)]))

    def text(self, comment: str) -> str:
        out = [f"# Generated by mulsa_drake.modelgen: {comment} (body frame, m; flat-shaded)."]
        out += ["v " + " ".join(f"{round(x, 6) + 0.0:.6f}" for x in p) for p in self.v]
        out += ["vn " + " ".join(f"{round(x, 5) + 0.0:.5f}" for x in n) for n in self.vn]
        out += [f"f {f}" for f in self.f]
        return "\n".join(out) + "\n"


def _colour_groups(boxes: list[g.Box]) -> list[tuple[tuple, list[g.Box]]]:
    groups: dict[tuple, list[g.Box]] = {}
    for b in boxes:
        groups.setdefault(tuple(b.color), []).append(b)
    return list(groups.items())


def merged_visual_meshes(rel_dir: str, stem: str, boxes: list[g.Box], what: str,
                         discs: tuple = ()) -> dict[str, tuple[str, tuple]]:
    """models/ path -> (OBJ text, colour): one mesh per colour of ``boxes``; ``discs``
    (radius, z0, z1) join the first colour's mesh."""
    out = {}
    for k, (color, group) in enumerate(_colour_groups(boxes)):
        w = _ObjWriter()
        for b in group:
            w.box(b)
        if k == 0:
            for d in discs:
                w.disc(*d)
        out[f"{rel_dir}/{stem}_visual_{k}.obj"] = (w.text(f"{what}, colour {k}"), color)
    return out


def _mesh_visuals(meshes: dict[str, tuple[str, tuple]]) -> str:
    """The SDF visuals of merged_visual_meshes' meshes."""
    out = ""
    for rel, (_, color) in meshes.items():
        name = Path(rel).stem
        out += (
            f'      <visual name="{name}">\n'
            f'        <geometry><mesh><uri>package://mulsa_drake_models/{rel}</uri></mesh></geometry>\n'
            f"        <material><diffuse>{_v(color)}</diffuse></material>\n      </visual>\n"
        )
    return out


def base_boxes(base: str) -> list[g.Box]:
    """All boxes of a packing base's single body ``packing_base``."""
    if base == "real_objects":
        return g.real_objects_boxes()
    return g.base_shell_boxes() + g.bump_boxes(base)


def base_visual_meshes(base: str) -> dict[str, tuple[str, tuple]]:
    return merged_visual_meshes("packing/meshes", f"base_{base}", base_boxes(base),
                                f"the visual of dense-packing base '{base}'")


def packing_base_sdf(base: str) -> str:
    body = "".join(_sdf_box(b, visual=False) for b in base_boxes(base)) + _mesh_visuals(base_visual_meshes(base))
    return (
        '<?xml version="1.0"?>\n'
        f"<!-- Generated by mulsa_drake.modelgen: dense-packing base '{base}'. -->\n"
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n'
        '  <model name="packing_base">\n'
        '    <link name="packing_base">\n'
        "      <inertial><mass>2.0</mass><inertia><ixx>0.01</ixx><iyy>0.01</iyy><izz>0.01</izz>"
        "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>\n"
        f"{body}"
        "    </link>\n"
        "  </model>\n"
        "</sdf>\n"
    )


def _held_cylinder_sdf(name: str, radius: float, length: float, mass: float, modulus: float,
                       mu: float, color: str, comment: str) -> str:
    ixx = mass * (3 * radius * radius + length * length) / 12
    izz = mass * radius * radius / 2
    geom = f"<geometry><cylinder><radius>{_f(radius)}</radius><length>{_f(length)}</length></cylinder></geometry>"
    return (
        '<?xml version="1.0"?>\n'
        f"<!-- Generated by mulsa_drake.modelgen: {comment} (frame at its centre). -->\n"
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n'
        f'  <model name="{name}">\n'
        f'    <link name="{name}">\n'
        f"      <inertial><mass>{_f(mass)}</mass><inertia><ixx>{_f(ixx)}</ixx><iyy>{_f(ixx)}</iyy>"
        f"<izz>{_f(izz)}</izz><ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>\n"
        f'      <collision name="{name}">\n'
        f"        {geom}\n"
        "        <drake:proximity_properties>\n"
        "          <drake:compliant_hydroelastic/>\n"
        f"          <drake:hydroelastic_modulus>{_f(modulus)}</drake:hydroelastic_modulus>\n"
        f"          <drake:mesh_resolution_hint>{_f(min(0.008, radius / 2))}</drake:mesh_resolution_hint>\n"
        "          <drake:hunt_crossley_dissipation>2</drake:hunt_crossley_dissipation>\n"
        f"          <drake:mu_dynamic>{_f(mu)}</drake:mu_dynamic>\n"
        f"          <drake:mu_static>{_f(mu)}</drake:mu_static>\n"
        "        </drake:proximity_properties>\n"
        "      </collision>\n"
        f'      <visual name="{name}_visual">\n'
        f"        {geom}\n"
        f"        <material><diffuse>{color}</diffuse></material>\n"
        "      </visual>\n"
        "    </link>\n"
        "  </model>\n"
        "</sdf>\n"
    )


def peg_sdf() -> str:
    return _held_cylinder_sdf("peg", g.PEG_RADIUS, g.PEG_LENGTH, g.PEG_MASS, g.PEG_MODULUS,
                              g.PEG_FRICTION, "0.20 0.45 0.85 1", "the printed cylinder peg")


def glass_sdf() -> str:
    return _held_cylinder_sdf("glass", g.GLASS_RADIUS, g.GLASS_HEIGHT, g.GLASS_MASS, g.GLASS_MODULUS,
                              g.PEG_FRICTION, "0.80 0.90 0.95 0.6", "a drinking glass")


def materials_yaml() -> str:
    """Material of every collision geometry in the scenes: held objects and each base."""
    lines = ["# Generated by mulsa_drake.modelgen: the material each collision geometry is made of",
             "# (the contact microphone's modal sound and the scene's compliance follow it).",
             "held_objects:", "  peg: pla", "  glass: glass", "bases:"]
    for base in g.PACKING_BASES:
        lines.append(f"  {base}:  # models/packing/base_{base}.sdf, body packing_base")
        lines.extend(f"    {b.name}: {b.material}" for b in base_boxes(base))
    lines.append("pouring:")
    for model, geoms in pouring_geometries().items():
        lines.append(f"  {model}:  # models/pouring/{model}.sdf, body {model}")
        lines.extend(f"    {n}: {mat}" for n, mat in geoms)
    return "\n".join(lines) + "\n"


def scene_materials(base: str, held_object: str) -> dict[str, str]:
    """``{"<model>::<geometry>": material}`` for a packing scene (microphone lookup)."""
    table = {f"packing_base::{b.name}": b.material for b in base_boxes(base)}
    table[f"{held_object}::{held_object}"] = "glass" if held_object == "glass" else "pla"
    return table


# --------------------------------------------------------------------------------------
# Pouring: the held cup, the fixed cup and the scale.

POURING_MODELS = ("held_cup", "fixed_cup", "scale")
_CUP_COLORS = {"held_cup": (0.55, 0.72, 0.92, 1.0), "fixed_cup": (0.93, 0.93, 0.93, 1.0)}


def _cup_dims(name: str) -> tuple[float, float, float]:
    if name == "held_cup":
        return g.HELD_CUP_RADIUS, g.HELD_CUP_HEIGHT, g.HELD_CUP_MASS
    return g.FIXED_CUP_RADIUS, g.FIXED_CUP_HEIGHT, g.FIXED_CUP_MASS


def cup_inertia(radius: float, height: float, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """COM and central rotational inertia of an empty cup (frame at the inner bottom centre):
    a thin cylindrical wall of mid radius r + t/2 over [0, height] and a bottom disc of
    radius r + t, thickness CUP_BOTTOM, below z = 0; mass shared by volume."""
    t, b = g.CUP_WALL, g.CUP_BOTTOM
    rm, rb = radius + t / 2, radius + t
    v_wall = 2 * math.pi * rm * t * height
    v_bot = math.pi * rb * rb * b
    m_w, m_b = mass * v_wall / (v_wall + v_bot), mass * v_bot / (v_wall + v_bot)
    z_w, z_b = height / 2, -b / 2
    z_c = (m_w * z_w + m_b * z_b) / mass
    ixx = (m_w * (rm * rm / 2 + height * height / 12) + m_w * (z_w - z_c) ** 2
           + m_b * (rb * rb / 4 + b * b / 12) + m_b * (z_b - z_c) ** 2)
    izz = m_w * rm * rm + m_b * rb * rb / 2
    return np.array([0.0, 0.0, z_c]), np.diag([ixx, ixx, izz])


def _cup_walls(name: str) -> list[g.Box]:
    radius, height, _ = _cup_dims(name)
    return g.cup_boxes(radius, height, color=_CUP_COLORS[name],
                       grip_proud=g.HELD_GRIP_PROUD if name == "held_cup" else 0.0)


def cup_visual_meshes(name: str) -> dict[str, tuple[str, tuple]]:
    radius = _cup_dims(name)[0]
    return merged_visual_meshes("pouring/meshes", name, _cup_walls(name), f"the visual of the {name}",
                                discs=((radius + g.CUP_WALL, -g.CUP_BOTTOM, 0.0),))


def cup_sdf(name: str) -> str:
    """A thin-walled cup: CUP_SIDES rigid-hydroelastic wall boxes and a bottom disc, drawn
    as one opaque mesh of the same shapes (cup_visual_meshes). Frame at the inner bottom
    centre."""
    radius, height, mass = _cup_dims(name)
    com, I = cup_inertia(radius, height, mass)
    body = "".join(_sdf_box(b, visual=False) for b in _cup_walls(name))
    rb, b = radius + g.CUP_WALL, g.CUP_BOTTOM
    geom = f"<geometry><cylinder><radius>{_f(rb)}</radius><length>{_f(b)}</length></cylinder></geometry>"
    body += (
        '      <collision name="bottom">\n'
        f"        <pose>0 0 {_f(-b / 2)} 0 0 0</pose>\n        {geom}\n"
        "        <drake:proximity_properties>\n"
        "          <drake:rigid_hydroelastic/>\n"
        "          <drake:mesh_resolution_hint>0.01</drake:mesh_resolution_hint>\n"
        "          <drake:hunt_crossley_dissipation>2</drake:hunt_crossley_dissipation>\n"
        "          <drake:mu_dynamic>0.4</drake:mu_dynamic>\n"
        "          <drake:mu_static>0.4</drake:mu_static>\n"
        "        </drake:proximity_properties>\n"
        "      </collision>\n"
    ) + _mesh_visuals(cup_visual_meshes(name))
    what = "the cup the Panda holds" if name == "held_cup" else "the cup standing on the scale"
    return (
        '<?xml version="1.0"?>\n'
        f"<!-- Generated by mulsa_drake.modelgen: {what}, empty (the beads are a reduced-order\n"
        "     model, mulsa_drake.tasks.beads); frame at the centre of the inner bottom. -->\n"
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n'
        f'  <model name="{name}">\n'
        f'    <link name="{name}">\n'
        f"      <inertial><pose>{_v(com)} 0 0 0</pose><mass>{_f(mass)}</mass><inertia>"
        f"<ixx>{_f(I[0, 0])}</ixx><iyy>{_f(I[1, 1])}</iyy><izz>{_f(I[2, 2])}</izz>"
        "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>\n"
        f"{body}"
        "    </link>\n"
        "  </model>\n"
        "</sdf>\n"
    )


def scale_boxes() -> list[g.Box]:
    """The electronic scale (frame S at the centre of the weighing plate's top)."""
    sx, sy, sz = g.SCALE_SIZE
    plate = 0.004
    return [
        g._span_box("housing", -sx / 2, sx / 2, -sy / 2, sy / 2, -sz, -plate, material="pla",
                    color=(0.18, 0.18, 0.20, 1.0)),
        g._span_box("plate", -0.9 * sx / 2, 0.9 * sx / 2, -0.9 * sy / 2, 0.9 * sy / 2, -plate, 0.0,
                    material="steel", color=(0.72, 0.74, 0.76, 1.0)),
        g._span_box("display", -sx / 2 - 0.012, -sx / 2, -0.03, 0.03, -sz, -0.008, material="pla",
                    color=(0.10, 0.30, 0.12, 1.0)),
    ]


def scale_sdf() -> str:
    body = "".join(_sdf_box(b) for b in scale_boxes())
    return (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by mulsa_drake.modelgen: the electronic scale under the fixed cup\n"
        "     (frame at the centre of the weighing plate's top). -->\n"
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n'
        '  <model name="scale">\n'
        '    <link name="scale">\n'
        "      <inertial><pose>0 0 -0.015 0 0 0</pose><mass>1.0</mass><inertia><ixx>0.002</ixx>"
        "<iyy>0.002</iyy><izz>0.003</izz><ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>\n"
        f"{body}"
        "    </link>\n"
        "  </model>\n"
        "</sdf>\n"
    )


def pouring_geometries() -> dict[str, list[tuple[str, str]]]:
    """Model -> [(geometry name, material)] of the pouring scene's collision geometries."""
    out = {}
    for name in ("held_cup", "fixed_cup"):
        radius, height, _ = _cup_dims(name)
        out[name] = [(b.name, b.material) for b in g.cup_boxes(radius, height)] + [("bottom", "plastic_plate")]
    out["scale"] = [(b.name, b.material) for b in scale_boxes()]
    return out


def pouring_materials() -> dict[str, str]:
    """``{"<model>::<geometry>": material}`` for the pouring scene (microphone lookup)."""
    return {f"{m}::{n}": mat for m, geoms in pouring_geometries().items() for n, mat in geoms}


PACKAGE_XML = """<?xml version="1.0"?>
<package format="2">
  <name>mulsa_drake_models</name>
  <version>0.1.0</version>
  <description>Models for mulsa_drake: Panda with GelSight fingertips, dense-packing and pouring scenes.</description>
  <maintainer email="mulsa@example.org">mulsa_drake</maintainer>
  <license>BSD-3-Clause</license>
</package>
"""


def generated_files() -> dict[str, str]:
    """Relative path under models/ -> file text."""
    files = {
        "package.xml": PACKAGE_XML,
        "panda/panda_arm.urdf": panda_arm_urdf(),
        "panda/panda_hand_gelsight.urdf": panda_hand_urdf(),
        **arm_camera_meshes(),
        "packing/peg.sdf": peg_sdf(),
        "packing/glass.sdf": glass_sdf(),
        "materials.yaml": materials_yaml(),
    }
    for base in g.PACKING_BASES:
        files[f"packing/base_{base}.sdf"] = packing_base_sdf(base)
        files.update({rel: text for rel, (text, _) in base_visual_meshes(base).items()})
    for cup in ("held_cup", "fixed_cup"):
        files[f"pouring/{cup}.sdf"] = cup_sdf(cup)
        files.update({rel: text for rel, (text, _) in cup_visual_meshes(cup).items()})
    files["pouring/scale.sdf"] = scale_sdf()
    return files


def write_all(models_dir: Path = MODELS_DIR) -> list[Path]:
    written = []
    for rel, text in generated_files().items():
        path = models_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_all():
        print(p)
