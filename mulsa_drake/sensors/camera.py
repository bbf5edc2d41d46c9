"""The third-person RGB camera: Drake's RgbdSensor on RenderEngineVtk, colour sampled by a ZeroOrderHold."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import ColorRenderCamera, DepthRenderCamera, RenderCameraCore
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.primitives import ZeroOrderHold
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor


def look_at(p_WC: np.ndarray, p_WTarget: np.ndarray) -> RigidTransform:
    """Pose X_WC of a camera at p_WC looking at p_WTarget (camera: +z forward, +y down)."""
    p_WC, p_WTarget = np.asarray(p_WC, float), np.asarray(p_WTarget, float)
    z = p_WTarget - p_WC
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        raise ValueError("camera position and target coincide")
    z /= norm
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("camera must not look straight up or down")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p_WC)


class CameraHandles:
    """The camera's systems: the RgbdSensor and the hold that samples its colour image."""

    def __init__(self, sensor: RgbdSensor, hold: ZeroOrderHold):
        self.sensor = sensor
        self.hold = hold

    def color_image_output_port(self):
        return self.hold.get_output_port()


def add_rgb_camera(builder, scene_graph, params, renderer: str = "vtk", name: str = "camera"):
    """Adds an RgbdSensor whose colour image is sampled at ``params.fps``.

    Only the colour image is rendered (a ZeroOrderHold samples it at each period,
    so the renderer runs once per frame, never per physics step).
    """
    info = CameraInfo(width=params.width, height=params.height, fov_y=np.deg2rad(params.fov_y_deg))
    core = RenderCameraCore(renderer, info, _clipping(), RigidTransform())
    color = ColorRenderCamera(core, show_window=False)
    depth = DepthRenderCamera(core, _depth_range())
    X_WC = look_at(params.position, params.target)
    sensor = builder.AddNamedSystem(name, RgbdSensor(scene_graph.world_frame_id(), X_WC, color, depth))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    hold = builder.AddNamedSystem(
        f"{name}_sample", ZeroOrderHold(1.0 / params.fps, AbstractValue.Make(ImageRgba8U(params.width, params.height)))
    )
    builder.Connect(sensor.color_image_output_port(), hold.get_input_port())
    return CameraHandles(sensor, hold)


def _clipping():
    from pydrake.geometry import ClippingRange

    return ClippingRange(0.05, 5.0)


def _depth_range():
    from pydrake.geometry import DepthRange

    return DepthRange(0.06, 4.0)
