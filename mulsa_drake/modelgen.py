"""Generates the model files under ``models/`` from :mod:`mulsa_drake.geometry`.

Run ``python -m mulsa_drake.modelgen`` after changing a dimension; a test checks
that the committed files equal what this module writes.

* ``panda/panda_arm.urdf``: the Franka Panda arm from its published modified-DH
  kinematics, joint limits and link masses; link inertias are those of solid
  cylinders (radius 5 cm) along each link's segment. Meshcat draws each link as a
  cylinder with sphere caps; the camera renders ``panda/meshes/link<i>_camera.obj``
  instead, one low-poly capsule of the same size and its joint housing (far cheaper).
* ``panda/panda_hand_gelsight.urdf``: the Panda hand, two prismatic fingers, and a
  GelSight pad on each fingertip (compliant-hydroelastic elastomer on a rigid
  backing) with its sensing frame ``gelsight_left`` / ``gelsight_right``.
* ``packing/peg.sdf`` and ``packing/base_<name>.sdf`` for the four printed bases.
* ``pouring/held_cup.sdf``, ``pouring/fixed_cup.sdf`` (thin-walled 16-sided cups) and
  ``pouring/scale.sdf`` for the pouring task.
* ``*/meshes/*_camera.obj`` (with an MTL and PNG palette where a body has several
  colours): what the camera renders, one mesh per body (the arm's links, hand, fingers,
  bases, cups, scale); Meshcat draws the primitives (see CameraMesh).
"""

from __future__ import annotations

import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix

from mulsa_drake import geometry as g
from mulsa_drake.paths import SOURCE_MODELS_DIR

MODELS_DIR = SOURCE_MODELS_DIR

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


# The camera's meshes. The camera renders each body as one mesh (``*_camera.obj``,
# perception only) while Meshcat draws its primitives (illustration only). SceneGraph moves
# every dynamic perception geometry in RenderEngineVtk at each pose update (each plant step,
# whether or not a frame is rendered) and VTK draws each as its own actor: the pouring cups'
# 2 x 17 boxes cost the camera-on pouring episode 1.2 s of 11.4 s (merging the arm's, hand's
# and scale's 13 geometries saved only ~1.5 % more). A body of several
# colours gets a palette texture (``*_camera.png``, one swatch per colour, and an MTL
# file): every face takes one swatch's centre as its texture coordinate, so it renders in
# exactly that colour. The arm's links are smooth capsules (VTK tessellates every sphere
# finely, about 0.6 ms a frame each on llvmpipe; 32 x 18 facets look the same at the
# camera's resolution) with their dark joint housing in the same mesh.
CAMERA_MESH_SEGMENTS = 32  # around a capsule's axis
CAMERA_MESH_CAP_RINGS = 8  # per hemisphere, pole excluded
CAMERA_DISC_SEGMENTS = 32  # sides of a cylinder (disc)
_SWATCH_PX = 8  # palette swatch edge, pixels


def capsule_vertex_count() -> int:
    """Vertices of a camera capsule (they come first in its mesh)."""
    return 2 + 2 * CAMERA_MESH_CAP_RINGS * CAMERA_MESH_SEGMENTS


def _rgba(color) -> tuple[float, float, float, float]:
    if isinstance(color, str):
        color = [float(c) for c in color.split()]
    return tuple(float(c) for c in color)


def _png_rgb(rgb: np.ndarray) -> bytes:
    """An uncompressed (stored) PNG of an (h, w, 3) uint8 image: the same bytes wherever
    it is written."""
    import struct
    import zlib

    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 0)) + chunk(b"IEND", b""))


class CameraMesh:
    """Accumulates pieces (boxes, cylinders, capsules), each in one colour, into one
    Wavefront OBJ in the body frame (m)."""

    def __init__(self, comment: str):
        self.comment = comment
        self.v: list[np.ndarray] = []
        self.vn: list[np.ndarray] = []
        self.f: list[tuple[tuple[int, int], ...]] = []  # ((v, vn), ...) per triangle
        self.f_color: list[int] = []
        self.colors: list[tuple] = []

    def _color(self, color) -> int:
        c = _rgba(color)
        if c not in self.colors:
            self.colors.append(c)
        return self.colors.index(c)

    def _flat_face(self, idx: list[int], normal: np.ndarray, ci: int) -> None:
        self.vn.append(normal / np.linalg.norm(normal))
        n = len(self.vn)
        for k in range(1, len(idx) - 1):  # a fan of triangles (the face is convex)
            self.f.append(((idx[0], n), (idx[k], n), (idx[k + 1], n)))
            self.f_color.append(ci)

    def _prism(self, bottom: np.ndarray, top: np.ndarray, centre: np.ndarray, color,
               smooth_sides: bool = False) -> None:
        """A convex prism from its bottom and top rings (m x 3), flat faces with outward
        normals (found against the prism's centre); ``smooth_sides``: side normals per
        vertex, radial from the axis (a cylinder)."""
        ci = self._color(color)
        m = len(bottom)
        i0 = len(self.v) + 1
        self.v += list(bottom) + list(top)
        b = list(range(i0, i0 + m))
        t = list(range(i0 + m, i0 + 2 * m))

        def outward(idx, pts):
            nrm = np.cross(pts[1] - pts[0], pts[2] - pts[0])
            if np.dot(nrm, np.mean(pts, axis=0) - centre) < 0:
                return idx[::-1], -nrm
            return idx, nrm

        for idx, pts in ((b, bottom), (t, top)):
            self._flat_face(*outward(idx, pts), ci)
        if smooth_sides:
            c_bottom = np.mean(bottom, axis=0)
            axis = np.mean(top, axis=0) - c_bottom
            axis /= np.linalg.norm(axis)
            n0 = len(self.vn) + 1
            for p in bottom:
                r = p - c_bottom
                r -= axis * (r @ axis)
                self.vn.append(r / np.linalg.norm(r))
        for a in range(m):
            c = (a + 1) % m
            quad = [b[a], b[c], t[c], t[a]]
            pts = np.array([bottom[a], bottom[c], top[c], top[a]])
            if not smooth_sides:
                self._flat_face(*outward(quad, pts), ci)
                continue
            quad_n = [n0 + a, n0 + c, n0 + c, n0 + a]
            idx, _ = outward(list(range(4)), pts)
            tri = [(quad[i], quad_n[i]) for i in idx]
            self.f += [(tri[0], tri[1], tri[2]), (tri[0], tri[2], tri[3])]
            self.f_color += [ci, ci]

    def box(self, box: g.Box) -> None:
        R = RollPitchYaw(0.0, box.pitch, box.yaw).ToRotationMatrix().matrix()
        self.box_at(R, box.center, box.size, box.color)

    def box_at(self, R, center, size, color) -> None:
        c, h = np.asarray(center, float), 0.5 * np.asarray(size, float)
        ring = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
        bottom = np.array([c + R @ (h * np.array([x, y, -1.0])) for x, y in ring])
        top = np.array([c + R @ (h * np.array([x, y, 1.0])) for x, y in ring])
        self._prism(bottom, top, c, color)

    def cylinder(self, radius: float, z0: float, z1: float, color) -> None:
        """A cylinder about the body's z axis from z0 to z1 (CAMERA_DISC_SEGMENTS sides,
        smooth normals)."""
        a = 2 * np.pi * np.arange(CAMERA_DISC_SEGMENTS) / CAMERA_DISC_SEGMENTS
        xy = radius * np.column_stack([np.cos(a), np.sin(a)])
        self._prism(np.column_stack([xy, np.full(len(a), z0)]), np.column_stack([xy, np.full(len(a), z1)]),
                    np.array([0.0, 0.0, 0.5 * (z0 + z1)]), color, smooth_sides=True)

    def capsule(self, p0, p1, r: float, color) -> None:
        """A capsule (radius r) from p0 to p1 with smooth vertex normals."""
        ci = self._color(color)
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
        v0, n0 = len(self.v), len(self.vn)
        self.v += [mid + R @ pt for pt in points]
        self.vn += [R @ nv for nv in normals]

        def ring(i: int, a: int) -> tuple[int, int]:  # 1-based OBJ indices (vertex, normal)
            j = 2 + i * n + a % n
            return v0 + j, n0 + j

        pole0, pole1 = (v0 + 1, n0 + 1), (v0 + len(points), n0 + len(points))
        faces = [(pole0, ring(0, a + 1), ring(0, a)) for a in range(n)]
        for i in range(len(rings) - 1):
            for a in range(n):
                q = (ring(i, a), ring(i, a + 1), ring(i + 1, a + 1), ring(i + 1, a))
                faces += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
        faces += [(ring(len(rings) - 1, a), ring(len(rings) - 1, a + 1), pole1) for a in range(n)]
        self.f += faces
        self.f_color += [ci] * len(faces)

    @property
    def single_color(self):
        """The colour when there is one (the visual then sets it), else None (palette)."""
        return self.colors[0] if len(self.colors) == 1 else None

    def files(self, rel_obj: str) -> dict[str, str | bytes]:
        """models/ path -> contents: the OBJ, and with several colours its MTL and palette."""
        stem = Path(rel_obj).stem
        out = [f"# Generated by mulsa_drake.modelgen: {self.comment} (body frame, m)."]
        palette = self.single_color is None
        if palette:
            out += [f"mtllib {stem}.mtl", "usemtl palette"]
        out += ["v " + " ".join(f"{round(x, 6) + 0.0:.6f}" for x in p) for p in self.v]
        out += ["vn " + " ".join(f"{round(x, 5) + 0.0:.5f}" for x in nv) for nv in self.vn]
        nc = len(self.colors)
        if palette:
            out += [f"vt {(i + 0.5) / nc:.6f} 0.500000" for i in range(nc)]
        for tri, ci in zip(self.f, self.f_color, strict=True):
            t = str(ci + 1) if palette else ""
            out.append("f " + " ".join(f"{v}/{t}/{nv}" for v, nv in tri))
        files: dict[str, str | bytes] = {rel_obj: "\n".join(out) + "\n"}
        if palette:
            d = str(Path(rel_obj).parent)
            files[f"{d}/{stem}.mtl"] = (f"# Generated by mulsa_drake.modelgen: the palette of {stem}.obj.\n"
                                        f"newmtl palette\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {stem}.png\n")
            img = np.zeros((_SWATCH_PX, _SWATCH_PX * nc, 3), np.uint8)
            for i, c in enumerate(self.colors):
                img[:, i * _SWATCH_PX:(i + 1) * _SWATCH_PX] = np.rint(np.asarray(c[:3]) * 255.0)
            files[f"{d}/{stem}.png"] = _png_rgb(img)
        return files


def _camera_mesh_visual(name: str, rel: str, mesh: CameraMesh, sdf: bool = False) -> str:
    """A perception-only visual (URDF, or SDFormat with ``sdf``): the camera's mesh
    models/<rel>; its colour from the material, or the mesh's palette."""
    c = mesh.single_color
    if sdf:
        geom = f"<geometry><mesh><uri>package://mulsa_drake_models/{rel}</uri></mesh></geometry>"
        mat = "" if c is None else f"        <material><diffuse>{_v(c)}</diffuse></material>\n"
        return (f'      <visual name="{name}">\n        {geom}\n{mat}'
                f"  {_NO_ILLUSTRATION}      </visual>\n")
    mat = "" if c is None else f'      <material name="{name}_mat"><color rgba="{_v(c)}"/></material>\n'
    return (
        f'    <visual name="{name}">\n'
        f'      <geometry><mesh filename="package://mulsa_drake_models/{rel}"/></geometry>\n'
        f"{mat}{_NO_ILLUSTRATION}    </visual>\n"
    )


_HOUSING_LENGTH = 0.04
_HOUSING_PROUD = 0.004  # housing radius over the link's


def _housing_visual(name: str, r: float, length: float, color: str = _DARK, z: float = 0.0) -> str:
    """A joint housing for Meshcat (the camera's link mesh includes it)."""
    return (
        f'    <visual name="{name}">\n'
        f'      <origin xyz="0 0 {_f(z)}"/>\n'
        f'      <geometry><cylinder radius="{_f(r)}" length="{_f(length)}"/></geometry>\n'
        f'      <material name="{name}_mat"><color rgba="{color}"/></material>\n'
        f"{_NO_PERCEPTION}    </visual>\n"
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


_LINK0_PLATE = ((0.0, 0.0, 0.005), (0.24, 0.2, 0.01))  # centre, size (m)


def arm_camera_meshes() -> dict[int, CameraMesh]:
    """Arm link -> the camera's mesh: the link's capsule and its joint housing (link 0: its
    base plate)."""
    out = {}
    for i, (p0, p1, r) in _arm_capsules().items():
        m = CameraMesh(f"the camera's panda_link{i}")
        m.capsule(p0, p1, r, _WHITE)
        if i == 0:
            m.box_at(np.eye(3), *_LINK0_PLATE, _DARK)
        else:
            m.cylinder(r + _HOUSING_PROUD, -_HOUSING_LENGTH / 2, _HOUSING_LENGTH / 2, _DARK)
        out[i] = m
    return out


def _arm_mesh_path(i: int) -> str:
    return f"panda/meshes/link{i}_camera.obj"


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
    meshes = arm_camera_meshes()
    out.append(_capsule_visual("link0", p0, p1, r, _WHITE, perception=False))
    out.append(_camera_mesh_visual("link0_camera", _arm_mesh_path(0), meshes[0]))
    out.append(
        f'    <visual name="link0_plate">\n      <origin xyz="{_v(_LINK0_PLATE[0])}"/>\n'
        f'      <geometry><box size="{_v(_LINK0_PLATE[1])}"/></geometry>\n'
        f'      <material name="link0_plate_mat"><color rgba="{_DARK}"/></material>\n'
        f"{_NO_PERCEPTION}    </visual>\n"
    )
    out.append("  </link>\n")
    for i in range(1, 8):
        m = g.PANDA_LINK_MASSES[i - 1]
        p0, p1, r = capsules[i]
        com, I = _cylinder_inertia(m, 0.05, p0, p1)
        out.append(f'  <link name="panda_link{i}">\n')
        out.append(_inertial(m, com, I))
        out.append(_capsule_visual(f"link{i}", p0, p1, r, _WHITE, perception=False))
        out.append(_camera_mesh_visual(f"link{i}_camera", _arm_mesh_path(i), meshes[i]))
        out.append(_housing_visual(f"link{i}_joint", r + _HOUSING_PROUD, _HOUSING_LENGTH))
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


_HAND_SIZE = (0.06, 0.20, 0.07)
_HAND_BODY_Z = 0.035
_HAND_MOUNT = (0.04, 0.01, 0.005)  # radius, length, centre z (m)
_GEL_COLOR = "0.75 0.78 0.85 1"


def hand_camera_mesh() -> CameraMesh:
    m = CameraMesh("the camera's panda_hand")
    m.box_at(np.eye(3), (0, 0, _HAND_BODY_Z), _HAND_SIZE, _WHITE)
    r, length, z = _HAND_MOUNT
    m.cylinder(r, z - length / 2, z + length / 2, _DARK)
    return m


def finger_camera_mesh() -> CameraMesh:
    """Either finger in its own frame (the right one is the left one turned about z)."""
    _, fy, fz = g.FINGER_SIZE
    t = g.GEL_THICKNESS
    m = CameraMesh("the camera's finger (either side) with its gel pad")
    m.box_at(np.eye(3), (0, t + fy / 2, fz / 2), g.FINGER_SIZE, _DARK)
    m.box_at(np.eye(3), (0, t / 2, g.PAD_CENTER_IN_FINGER_Z), (g.GEL_WIDTH, t, g.GEL_LENGTH), _GEL_COLOR)
    return m


_HAND_MESH, _FINGER_MESH = "panda/meshes/hand_camera.obj", "panda/meshes/finger_camera.obj"


def panda_hand_urdf() -> str:
    hand_size = _HAND_SIZE
    out = ['<?xml version="1.0"?>\n',
           "<!-- Generated by mulsa_drake.modelgen: Panda hand with GelSight fingertips. -->\n",
           '<robot name="panda_hand" xmlns:drake="http://drake.mit.edu">\n']
    out.append('  <link name="panda_hand">\n')
    out.append(_inertial(g.HAND_MASS, (0, 0, _HAND_BODY_Z), _box_inertia(g.HAND_MASS, hand_size)))
    out.append(
        f'    <visual name="hand_body">\n      <origin xyz="0 0 {_f(_HAND_BODY_Z)}"/>\n'
        f'      <geometry><box size="{_v(hand_size)}"/></geometry>\n'
        f'      <material name="hand_mat"><color rgba="{_WHITE}"/></material>\n{_NO_PERCEPTION}    </visual>\n'
        f'    <visual name="hand_mount">\n      <origin xyz="0 0 {_f(_HAND_MOUNT[2])}"/>\n'
        f'      <geometry><cylinder radius="{_f(_HAND_MOUNT[0])}" length="{_f(_HAND_MOUNT[1])}"/></geometry>\n'
        f'      <material name="hand_mount_mat"><color rgba="{_DARK}"/></material>\n{_NO_PERCEPTION}    </visual>\n'
        + _camera_mesh_visual("hand_camera", _HAND_MESH, hand_camera_mesh())
        + f'    <collision name="hand_collision">\n      <origin xyz="0 0 {_f(_HAND_BODY_Z)}"/>\n'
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
            f'      <material name="{side}_finger_mat"><color rgba="{_DARK}"/></material>\n'
            f"{_NO_PERCEPTION}    </visual>\n"
            f'    <visual name="{side}_gel">\n'
            f'      <origin xyz="0 {_f(t / 2)} {_f(g.PAD_CENTER_IN_FINGER_Z)}"/>\n'
            f'      <geometry><box size="{_f(g.GEL_WIDTH)} {_f(t)} {_f(g.GEL_LENGTH)}"/></geometry>\n'
            f'      <material name="{side}_gel_mat"><color rgba="{_GEL_COLOR}"/></material>\n'
            f"{_NO_PERCEPTION}    </visual>\n"
            + _camera_mesh_visual(f"{side}_finger_camera", _FINGER_MESH, finger_camera_mesh())
            + f'    <collision name="{side}_finger_collision">\n'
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


def _sdf_box(box: g.Box) -> str:
    """The box's collision element and its visual, for Meshcat only (the body's camera mesh
    draws it for the camera, see CameraMesh)."""
    pose = f"{_v(box.center)} 0 {_f(box.pitch)} {_f(box.yaw)}"
    geom = f"<geometry><box><size>{_v(box.size)}</size></box></geometry>"
    return (
        f'      <collision name="{escape(box.name)}">\n        <pose>{pose}</pose>\n'
        f"        {geom}\n" + _sdf_proximity(box.material) + "      </collision>\n"
        f'      <visual name="{escape(box.name)}_visual">\n        <pose>{pose}</pose>\n'
        f"        {geom}\n"
        f"        <material><diffuse>{_v(box.color)}</diffuse></material>\n"
        f"  {_NO_PERCEPTION}      </visual>\n"
    )


def _boxes_camera_mesh(boxes: list[g.Box], what: str) -> CameraMesh:
    m = CameraMesh(f"the camera's {what}")
    for b in boxes:
        m.box(b)
    return m


def base_boxes(base: str) -> list[g.Box]:
    """All boxes of a packing base's single body ``packing_base``."""
    if base == "real_objects":
        return g.real_objects_boxes()
    return g.base_shell_boxes() + g.bump_boxes(base)


def base_camera_mesh(base: str) -> CameraMesh:
    return _boxes_camera_mesh(base_boxes(base), f"dense-packing base '{base}'")


def _base_mesh_path(base: str) -> str:
    return f"packing/meshes/base_{base}_camera.obj"


def packing_base_sdf(base: str) -> str:
    body = "".join(_sdf_box(b) for b in base_boxes(base))
    body += _camera_mesh_visual("camera_mesh", _base_mesh_path(base), base_camera_mesh(base), sdf=True)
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


def _cup_mesh_path(name: str) -> str:
    return f"pouring/meshes/{name}_camera.obj"


_SCALE_MESH = "pouring/meshes/scale_camera.obj"


def cup_camera_mesh(name: str) -> CameraMesh:
    m = _boxes_camera_mesh(_cup_walls(name), f"{name}")
    m.cylinder(_cup_dims(name)[0] + g.CUP_WALL, -g.CUP_BOTTOM, 0.0, _CUP_COLORS[name])
    return m


def cup_sdf(name: str) -> str:
    """A thin-walled cup: CUP_SIDES rigid-hydroelastic wall boxes and a bottom disc
    (opaque visuals of the same shapes; one camera mesh). Frame at the inner bottom
    centre."""
    radius, height, mass = _cup_dims(name)
    color = _CUP_COLORS[name]
    com, I = cup_inertia(radius, height, mass)
    body = "".join(_sdf_box(b) for b in _cup_walls(name))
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
        '      <visual name="bottom_visual">\n'
        f"        <pose>0 0 {_f(-b / 2)} 0 0 0</pose>\n        {geom}\n"
        f"        <material><diffuse>{_v(color)}</diffuse></material>\n"
        f"  {_NO_PERCEPTION}      </visual>\n"
    ) + _camera_mesh_visual("camera_mesh", _cup_mesh_path(name), cup_camera_mesh(name), sdf=True)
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


def scale_camera_mesh() -> CameraMesh:
    return _boxes_camera_mesh(scale_boxes(), "scale")


def scale_sdf() -> str:
    body = "".join(_sdf_box(b) for b in scale_boxes())
    body += _camera_mesh_visual("camera_mesh", _SCALE_MESH, scale_camera_mesh(), sdf=True)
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


def camera_meshes() -> dict[str, CameraMesh]:
    """models/ path of each camera mesh's OBJ -> the mesh."""
    out = {_arm_mesh_path(i): m for i, m in arm_camera_meshes().items()}
    out[_HAND_MESH] = hand_camera_mesh()
    out[_FINGER_MESH] = finger_camera_mesh()
    for base in g.PACKING_BASES:
        out[_base_mesh_path(base)] = base_camera_mesh(base)
    for cup in ("held_cup", "fixed_cup"):
        out[_cup_mesh_path(cup)] = cup_camera_mesh(cup)
    out[_SCALE_MESH] = scale_camera_mesh()
    return out


def generated_files() -> dict[str, str | bytes]:
    """Relative path under models/ -> file text (bytes for the PNG palettes)."""
    files = {
        "package.xml": PACKAGE_XML,
        "panda/panda_arm.urdf": panda_arm_urdf(),
        "panda/panda_hand_gelsight.urdf": panda_hand_urdf(),
        "packing/peg.sdf": peg_sdf(),
        "packing/glass.sdf": glass_sdf(),
        "materials.yaml": materials_yaml(),
    }
    for base in g.PACKING_BASES:
        files[f"packing/base_{base}.sdf"] = packing_base_sdf(base)
    files["pouring/held_cup.sdf"] = cup_sdf("held_cup")
    files["pouring/fixed_cup.sdf"] = cup_sdf("fixed_cup")
    files["pouring/scale.sdf"] = scale_sdf()
    for rel, mesh in camera_meshes().items():
        files.update(mesh.files(rel))
    return files


def write_all(models_dir: Path = MODELS_DIR) -> list[Path]:
    written = []
    for rel, text in generated_files().items():
        path = models_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text)
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_all():
        print(p)
