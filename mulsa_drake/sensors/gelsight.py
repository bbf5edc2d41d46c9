"""GelSight tactile sensor as a Drake LeafSystem (one per fingertip pad).

The sensor reads the plant's hydroelastic contact results, keeps the contact patches that
involve its pad geometry, expresses them in the pad sensing frame S and renders, at its own
periodic rate (30 Hz default, never per physics step), a tactile image, a pressure map, marker
displacements and the net contact wrench. The image model lives in
:mod:`mulsa_drake.sensors.gelsight_render`; the physics is described in ``docs/gelsight.md``.

Sensing frame S: origin So at the centre of the gel's contact surface, +z_S the outward normal
of the gel surface (from the gel towards the touched object), x_S / y_S in the pad plane.

Ports (all outputs read the sample stored in the Context's abstract state):

- ``contact_results`` input, abstract ``ContactResults``
  (connect ``plant.get_contact_results_output_port()``)
- ``body_poses`` input, abstract ``std::vector<RigidTransform>``
  (connect ``plant.get_body_poses_output_port()``)
- ``tactile_image`` output, ``ImageRgb8U`` W x H (columns along +x_S, rows along +y_S)
- ``pressure_map`` output, ``ImageDepth32F`` W x H holding contact pressure in **Pa**
- ``marker_displacement`` output, vector of rows*cols*3, row-major (row, col, [u_x, u_y, u_z]),
  mm, expressed in S (u_z < 0: pressed into the gel)
- ``contact_wrench`` output, vector 6: [torque (N m); force (N)] on the pad at So, in S
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Body, Frame
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgb8U

from mulsa_drake.sensors.gelsight_render import (
    GelSightConfig,
    GelSightFrame,
    GelSightRenderer,
    PadContact,
    config_replace,
    pressure_heatmap,
    rasterize_linear,
    tactile_difference_image,
    write_png,
)

__all__ = [
    "AddGelSightSensor",
    "GelSightConfig",
    "GelSightFrame",
    "GelSightRenderer",
    "GelSightSensor",
    "PadContact",
    "config_replace",
    "extract_pad_contacts",
    "pad_foundation_stiffness",
    "pressure_heatmap",
    "rasterize_linear",
    "tactile_difference_image",
    "write_png",
]


def _polygon_triangles(face_data) -> np.ndarray:
    """Fan-triangulates Drake's PolygonSurfaceMesh face_data ([n, v0..v(n-1), n, ...])."""
    fd_list = list(face_data)  # walking a list of ints is much faster than numpy scalars
    fd = np.asarray(fd_list, dtype=np.int64)
    starts, sizes = [], []
    i, n_fd = 0, len(fd_list)
    while i < n_fd:
        n = fd_list[i]
        starts.append(i + 1)
        sizes.append(n)
        i += n + 1
    starts = np.asarray(starts, dtype=np.int64)
    ntri = np.asarray(sizes, dtype=np.int64) - 2
    ntri = np.maximum(ntri, 0)
    total = int(ntri.sum())
    face = np.repeat(np.arange(len(starts)), ntri)
    k = np.arange(total) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[face]
    return np.stack([fd[s], fd[s + k], fd[s + k + 1]], axis=1)


def _surface_arrays(surface):
    """(vertices_W (n, 3), pressures (n,), triangles (m, 3)) of a hydroelastic ContactSurface."""
    if surface.is_triangle():
        mesh, field = surface.tri_mesh_W(), surface.tri_e_MN()
        tris = np.array([[t.vertex(0), t.vertex(1), t.vertex(2)] for t in mesh.triangles()],
                        dtype=np.int64).reshape(-1, 3)
    else:
        mesh, field = surface.poly_mesh_W(), surface.poly_e_MN()
        tris = _polygon_triangles(mesh.face_data())
    n = mesh.num_vertices()
    V = np.array(list(map(mesh.vertex, range(n))), dtype=np.float64).reshape(n, 3)
    P = np.fromiter(map(field.EvaluateAtVertex, range(n)), dtype=np.float64, count=n)
    return V, P, tris


def _to_S(R_SW: np.ndarray, p_WSo: np.ndarray, torque_W, force_W, p_WAp) -> np.ndarray:
    """Shifts a spatial force applied at point Ap (in W) to So and re-expresses it in S."""
    r = np.asarray(p_WAp) - p_WSo
    f = np.asarray(force_W)
    tau_So_W = np.asarray(torque_W) + np.array([r[1] * f[2] - r[2] * f[1],
                                                r[2] * f[0] - r[0] * f[2],
                                                r[0] * f[1] - r[1] * f[0]])
    out = np.empty(6)
    out[:3] = R_SW @ tau_So_W
    out[3:] = R_SW @ f
    return out


def extract_pad_contacts(contact_results, pad_geometry_id, X_WS: RigidTransform
                         ) -> list[PadContact]:
    """Collects every contact that involves `pad_geometry_id` as :class:`PadContact` in S.

    Hydroelastic contacts give the surface mesh and pressure field; `info.F_Ac_W()` is the
    spatial force on the body of `id_M` at the surface centroid (negated when the pad is N).
    Point-pair (fallback) contacts give the force on body B at the contact point.
    """
    R_SW = X_WS.rotation().matrix().T
    p_WSo = X_WS.translation()
    out: list[PadContact] = []
    for i in range(contact_results.num_hydroelastic_contacts()):
        info = contact_results.hydroelastic_contact_info(i)
        s = info.contact_surface()
        if s.id_M() == pad_geometry_id:
            sign = 1.0
        elif s.id_N() == pad_geometry_id:
            sign = -1.0
        else:
            continue
        F = info.F_Ac_W()
        F_So_S = sign * _to_S(R_SW, p_WSo, F.rotational(), F.translational(), s.centroid())
        V_W, P, T = _surface_arrays(s)
        V_S = (V_W - p_WSo) @ R_SW.T
        out.append(PadContact(F_So_S=F_So_S, vertices_S=V_S, pressures=P, triangles=T))
    for i in range(contact_results.num_point_pair_contacts()):
        info = contact_results.point_pair_contact_info(i)
        pp = info.point_pair()
        if pp.id_B == pad_geometry_id:
            sign = 1.0
        elif pp.id_A == pad_geometry_id:
            sign = -1.0
        else:
            continue
        p_WC = info.contact_point()
        f = sign * np.asarray(info.contact_force())
        F_So_S = _to_S(R_SW, p_WSo, np.zeros(3), f, p_WC)
        out.append(PadContact(F_So_S=F_So_S, p_SC=R_SW @ (np.asarray(p_WC) - p_WSo)))
    return out


class GelSightSensor(LeafSystem):
    """GelSight tactile sensor on one pad geometry of a MultibodyPlant (like RgbdSensor).

    Args:
      plant: the finalized MultibodyPlant that owns the pad (used for port types and for the
        sensing frame's body and fixed offset; not stored beyond construction).
      pad_geometry_id: GeometryId of the pad's proximity (collision) geometry; declare it
        compliant hydroelastic (see docs/gelsight.md).
      sensing_frame: frame S fixed to a body (origin at the gel surface centre, +z outward).
      config: GelSightConfig (defaults: 400 x 300 at 30 Hz).
    """

    def __init__(self, plant: MultibodyPlant, pad_geometry_id, sensing_frame: Frame,
                 config: GelSightConfig | None = None):
        super().__init__()
        if not plant.is_finalized():
            raise ValueError("GelSightSensor needs a finalized MultibodyPlant")
        self.config = config = GelSightConfig() if config is None else config
        config.validate()
        self._pad_id = pad_geometry_id
        self._body_index = int(sensing_frame.body().index())
        self._X_BS = sensing_frame.GetFixedPoseInBodyFrame()
        self.sensing_frame_name = sensing_frame.name()
        self.renderer = GelSightRenderer(config)
        self._period = 1.0 / config.update_rate_hz
        W, H = config.image_width, config.image_height
        n_markers = config.marker_rows * config.marker_cols

        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", plant.get_contact_results_output_port().Allocate())
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", plant.get_body_poses_output_port().Allocate())
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(self.renderer.no_contact_frame(0, 0.0)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._sample)
        ticket = {self.abstract_state_ticket(self._state_index)}
        self.DeclareAbstractOutputPort(
            "tactile_image", lambda: AbstractValue.Make(ImageRgb8U(W, H)),
            self._calc_image, prerequisites_of_calc=ticket)
        self.DeclareAbstractOutputPort(
            "pressure_map", lambda: AbstractValue.Make(ImageDepth32F(W, H)),
            self._calc_pressure, prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort(
            "marker_displacement", n_markers * 3, self._calc_markers,
            prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort(
            "contact_wrench", 6, self._calc_wrench, prerequisites_of_calc=ticket)

    # --------------------------------------------------------------------------- accessors
    @property
    def pad_geometry_id(self):
        return self._pad_id

    def get_contact_results_input_port(self):
        return self._contact_port

    def get_body_poses_input_port(self):
        return self._poses_port

    def get_tactile_image_output_port(self):
        return self.GetOutputPort("tactile_image")

    def get_pressure_map_output_port(self):
        return self.GetOutputPort("pressure_map")

    def get_marker_displacement_output_port(self):
        return self.GetOutputPort("marker_displacement")

    def get_contact_wrench_output_port(self):
        return self.GetOutputPort("contact_wrench")

    def get_frame(self, context) -> GelSightFrame:
        """The latest sample (image, pressure, markers, wrench, sample index, diagnostics)."""
        return context.get_abstract_state(self._state_index).get_value()

    @property
    def pixel_size_mm(self) -> float:
        return self.config.pixel_size_mm

    # ------------------------------------------------------------------------------ update
    def pad_contacts(self, context) -> list[PadContact]:
        """Contacts on the pad, in S, from the current inputs (what a sample uses)."""
        contact_results = self._contact_port.Eval(context)
        X_WB = self._poses_port.Eval(context)[self._body_index]
        return extract_pad_contacts(contact_results, self._pad_id, X_WB @ self._X_BS)

    def _sample(self, context, state):
        t = context.get_time()
        k = int(round(t / self._period))
        if k % self.config.frame_stride:
            return  # not a computed frame: the outputs hold the latest one (config.frame_stride)
        frame = self.renderer.render(self.pad_contacts(context), sample_index=k, t=t)
        state.get_mutable_abstract_state(self._state_index).set_value(frame)

    def render_timed(self, context, timings: dict) -> GelSightFrame:
        """Renders a frame from the current inputs, accumulating stage times in `timings`
        ('extract', 'rasterise', 'shading' (incl. the RGB image and the full-resolution
        pressure map, which a sample otherwise makes on first use), seconds). For benchmarks;
        the periodic update does the same work untimed."""
        t0 = time.perf_counter()
        contacts = self.pad_contacts(context)
        timings["extract"] = timings.get("extract", 0.0) + time.perf_counter() - t0
        t = context.get_time()
        frame = self.renderer.render(contacts, int(round(t / self._period)), t, timings)
        t1 = time.perf_counter()
        _ = frame.image
        _ = frame.pressure
        timings["shading"] = timings.get("shading", 0.0) + time.perf_counter() - t1
        return frame

    # ----------------------------------------------------------------------------- outputs
    def _calc_image(self, context, value):
        value.get_mutable_value().mutable_data[:] = self.get_frame(context).image

    def _calc_pressure(self, context, value):
        value.get_mutable_value().mutable_data[..., 0] = self.get_frame(context).pressure

    def _calc_markers(self, context, output):
        output.SetFromVector(self.get_frame(context).markers.ravel())

    def _calc_wrench(self, context, output):
        output.SetFromVector(self.get_frame(context).wrench)


def _scoped_tail(name: str) -> str:
    return name.rsplit("::", 1)[-1]


def find_pad_geometry(plant, scene_graph, body, geometry_name: str, caller: str = "find_pad_geometry"):
    """The id of the collision geometry `geometry_name` on `body` (full SceneGraph name or its
    last '::' component); ValueError listing the body's geometries when none or several match."""
    inspector = scene_graph.model_inspector()
    geometry_ids = plant.GetCollisionGeometriesForBody(body)
    names = [inspector.GetName(g) for g in geometry_ids]
    matches = [g for g, n in zip(geometry_ids, names, strict=True)
               if n == geometry_name or _scoped_tail(n) == geometry_name]
    if len(matches) != 1:
        what = "unknown" if not matches else "ambiguous"
        raise ValueError(f"{caller}: {what} pad geometry {geometry_name!r} on body "
                         f"{body.name()!r}; available proximity geometries: {names}")
    return matches[0]


def AddGelSightSensor(builder, plant: MultibodyPlant, scene_graph, body_name_or_body,
                      geometry_name: str, sensing_frame_name: str,
                      config: GelSightConfig | None = None, name: str | None = None,
                      model_instance=None) -> GelSightSensor:
    """Adds a GelSightSensor for the proximity geometry `geometry_name` on a body and wires
    ``plant.contact_results`` and ``plant.body_poses`` into it. The plant must be finalized.

    `body_name_or_body` is a Body or a body name (looked up in `model_instance` when given).
    `sensing_frame_name` is looked up in `model_instance`, else in the body's model instance,
    else anywhere. Geometry names match the full SceneGraph name or its last '::' component.
    Raises ValueError listing the available names when a body, geometry or frame is unknown.
    """
    if isinstance(body_name_or_body, Body):
        body = body_name_or_body
    else:
        bname = str(body_name_or_body)
        found = (plant.HasBodyNamed(bname, model_instance) if model_instance is not None
                 else plant.HasBodyNamed(bname))
        if not found:
            names = sorted({plant.get_body(i).name() for i in plant.GetBodyIndices(
                model_instance)} if model_instance is not None else
                {plant.get_body(b).name() for m in range(plant.num_model_instances())
                 for b in plant.GetBodyIndices(_model_instance(m))})
            raise ValueError(f"AddGelSightSensor: unknown body {bname!r}; available bodies: "
                             f"{names}")
        body = (plant.GetBodyByName(bname, model_instance) if model_instance is not None
                else plant.GetBodyByName(bname))
    inspector = scene_graph.model_inspector()
    pad = find_pad_geometry(plant, scene_graph, body, geometry_name, caller="AddGelSightSensor")
    frame = _find_frame(plant, sensing_frame_name, model_instance, body.model_instance())
    config = GelSightConfig() if config is None else config
    _check_pad_stiffness(inspector, pad, config, geometry_name)
    sensor = builder.AddSystem(GelSightSensor(plant, pad, frame, config))
    sensor.set_name(name or f"gelsight_{sensing_frame_name}")
    builder.Connect(plant.get_contact_results_output_port(),
                    sensor.get_contact_results_input_port())
    builder.Connect(plant.get_body_poses_output_port(), sensor.get_body_poses_input_port())
    return sensor


def pad_foundation_stiffness(inspector, pad_geometry_id) -> float | None:
    """E / H (Pa/m) of a compliant-hydroelastic Box pad as Drake models it: pressure field
    p = E d / H with H = half the smallest box dimension. None for other shapes/properties."""
    props = inspector.GetProximityProperties(pad_geometry_id)
    if props is None or not props.HasProperty("hydroelastic", "hydroelastic_modulus"):
        return None
    shape = inspector.GetShape(pad_geometry_id)
    if not isinstance(shape, Box):
        return None
    E = float(props.GetProperty("hydroelastic", "hydroelastic_modulus"))
    return E / (0.5 * min(shape.width(), shape.depth(), shape.height()))


def _check_pad_stiffness(inspector, pad_geometry_id, config: GelSightConfig, name: str):
    k_pad = pad_foundation_stiffness(inspector, pad_geometry_id)
    if k_pad is None:
        return
    k_gel = config.gel_modulus_pa / config.gel_thickness_m
    if abs(math.log(k_gel / k_pad)) > math.log(1.2):
        warnings.warn(
            f"GelSight pad {name!r}: gel stiffness E/H = {k_gel:.3g} Pa/m "
            f"(gel_modulus_pa={config.gel_modulus_pa:g}, gel_thickness_m="
            f"{config.gel_thickness_m:g}) differs from the Drake pad's hydroelastic "
            f"E/H = {k_pad:.3g} Pa/m (H = half the box's smallest side); rendered "
            f"indentation will not match the simulated one. Set gel_modulus_pa = "
            f"{k_pad * config.gel_thickness_m:.3g} or the pad's hydroelastic_modulus "
            f"accordingly.", UserWarning, stacklevel=3)


def _model_instance(i: int):
    from pydrake.multibody.tree import ModelInstanceIndex

    return ModelInstanceIndex(i)


def _find_frame(plant, frame_name, model_instance, body_instance) -> Frame:
    for inst in (model_instance, body_instance):
        if inst is not None and plant.HasFrameNamed(frame_name, inst):
            return plant.GetFrameByName(frame_name, inst)
    if model_instance is None:
        hits = [plant.get_frame(f) for m in range(plant.num_model_instances())
                for f in plant.GetFrameIndices(_model_instance(m))
                if plant.get_frame(f).name() == frame_name]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise ValueError(f"AddGelSightSensor: sensing frame {frame_name!r} is ambiguous "
                             "(several model instances); pass model_instance")
    insts = [model_instance] if model_instance is not None else [
        _model_instance(m) for m in range(plant.num_model_instances())]
    names = sorted({plant.get_frame(f).name() for m in insts for f in plant.GetFrameIndices(m)})
    raise ValueError(f"AddGelSightSensor: unknown sensing frame {frame_name!r}; available "
                     f"frames: {names}")
