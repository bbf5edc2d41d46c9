"""Shear compliance of a GelSight elastomer: the pad's contact geometry on its own body, which
shears and twists against the backing on springs of the gel's own stiffness.

A hydroelastic pad models the gel's compression (pressure p = E d / H) but its surface moves
rigidly with the finger, so friction holds whatever touches it: a held object can then only
turn in the grasp by creep or slip. A real gel also shears: its surface moves by
u = F_t H / (G A) under a tangential load F_t (shear modulus G, thickness H, loaded area A)
and twists by theta = T H / (G J) under a torque T about its normal (J the polar moment of
the loaded area). :func:`AddGelShearCompliance` adds those two modes to any compliant pad
geometry of a MultibodyPlant, like :func:`~mulsa_drake.sensors.gelsight.AddGelSightSensor`
adds the sensor: a chain of three joints in the pad's sensing frame S (prismatic along x_S,
prismatic along y_S, revolute about the normal z_S), each with a spring at zero and
viscous damping, and a copy of the pad geometry on the chain's last body; the original keeps
its illustration and perception roles but loses its proximity role. The backing (the
sensing frame, where a GelSight's camera is) stays on the finger, so the contact imprint
moves across the image by the gel's shear, as a real gel's does.

The springs are explicit in Drake's discrete solver (joint damping is implicit), so each
mode's frequency sqrt(k / m) must be resolved by the plant step: the bodies' masses are
checked against it. They are numerical, not the gel's: gravity is off for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import Box, CollisionFilterDeclaration, GeometrySet, Role
from pydrake.math import RigidTransform
from pydrake.multibody.tree import (
    Frame,
    PrismaticJoint,
    PrismaticSpring,
    RevoluteJoint,
    RevoluteSpring,
    RigidBody,
    SpatialInertia,
    UnitInertia,
)

# Largest omega * time_step allowed for an explicit spring mode (symplectic Euler is stable
# below 2; the implicit damping adds margin, the check keeps it comfortably inside).
MAX_OMEGA_DT = 1.5


def _check_positive(caller: str, **values: float) -> None:
    for name, v in values.items():
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{caller}: {name} must be positive, got {v!r}")


def gel_shear_stiffness(shear_modulus_pa: float, thickness_m: float, length_m: float,
                        width_m: float, loaded_fraction: float = 1.0) -> tuple[float, float]:
    """(k_shear N/m, k_twist N m/rad) of a gel layer of thickness H sheared over a centred
    rectangle of `loaded_fraction` of a length x width pad: k = G A / H, k_twist = G J / H,
    J = a b (a^2 + b^2) / 12 for the loaded a x b rectangle (the pad's aspect ratio).

    The default loads the whole pad: a bonded layer's shear spreads about one thickness
    beyond a stuck contact, so a held object's imprint (the peg's: 24 x 11 mm on a
    24 x 18 mm, 3 mm pad) drags nearly all of it; this is also the area over which the
    GelSight model spreads its markers' shear (mean displacement F H / (G A_image))."""
    _check_positive("gel_shear_stiffness", shear_modulus_pa=shear_modulus_pa, thickness_m=thickness_m,
                    length_m=length_m, width_m=width_m)
    if not 0 < loaded_fraction <= 1:
        raise ValueError(f"gel_shear_stiffness: loaded_fraction must be in (0, 1], got {loaded_fraction!r}")
    s = math.sqrt(loaded_fraction)
    a, b = length_m * s, width_m * s
    G_over_H = shear_modulus_pa / thickness_m
    return G_over_H * a * b, G_over_H * a * b * (a * a + b * b) / 12.0


@dataclass(frozen=True)
class GelShear:
    """What :func:`AddGelShearCompliance` added: the gel body (carrying the pad geometry), its
    three joints (shear along x_S, shear along y_S, twist about z_S) and the geometry id."""

    body: RigidBody
    shear_x: PrismaticJoint
    shear_y: PrismaticJoint
    twist: RevoluteJoint
    pad_geometry_id: object

    def displacement(self, plant_context) -> np.ndarray:
        """[u_x (m), u_y (m), theta_z (rad)]: the gel surface against its backing, in S."""
        return np.array([self.shear_x.get_translation(plant_context),
                         self.shear_y.get_translation(plant_context),
                         self.twist.get_angle(plant_context)])


def AddGelShearCompliance(plant, scene_graph, pad_geometry_id, sensing_frame: Frame, *,
                          shear_stiffness: float, twist_stiffness: float,
                          damping_time: float = 0.005, link_mass: float = 0.03,
                          name: str | None = None) -> GelShear:
    """Moves the pad geometry `pad_geometry_id` onto a new body that shears (along x_S, y_S,
    N/m `shear_stiffness`) and twists (about z_S, N m/rad `twist_stiffness`) against the
    pad's body, in the sensing frame S (a frame fixed to that body). Damping is
    `damping_time` (s) times each stiffness; each of the three chain bodies has `link_mass`
    (kg). Call before ``plant.Finalize()``; the new bodies form the model instance `name`
    (default: the geometry's name + ``_gel``). The gel body does not collide with the pad's
    body (the pad box is centred on the backing, half inside the finger)."""
    if plant.is_finalized():
        raise ValueError("AddGelShearCompliance: call it before plant.Finalize()")
    inspector = scene_graph.model_inspector()
    props = inspector.GetProximityProperties(pad_geometry_id)
    if props is None:
        raise ValueError(f"AddGelShearCompliance: geometry {inspector.GetName(pad_geometry_id)!r} "
                         "has no proximity role (already moved?)")
    backing = plant.GetBodyFromFrameId(inspector.GetFrameId(pad_geometry_id))
    if sensing_frame.body().index() != backing.index():
        raise ValueError(f"AddGelShearCompliance: sensing frame {sensing_frame.name()!r} is on body "
                         f"{sensing_frame.body().name()!r}, the pad on {backing.name()!r}")
    _check_positive("AddGelShearCompliance", shear_stiffness=shear_stiffness, twist_stiffness=twist_stiffness,
                    damping_time=damping_time, link_mass=link_mass)
    shape = inspector.GetShape(pad_geometry_id)
    size = (shape.width(), shape.depth(), shape.height()) if isinstance(shape, Box) else (0.02,) * 3
    # The bodies' frames are S; the box's inertia is about its own axes (X_SG from the pad pose).
    X_BS = sensing_frame.GetFixedPoseInBodyFrame()
    X_SG = X_BS.inverse() @ inspector.GetPoseInFrame(pad_geometry_id)
    unit = UnitInertia.SolidBox(*size).ReExpress(X_SG.rotation())
    dt = plant.time_step()
    if dt > 0:
        # The x spring carries all three bodies, y two, the twist the gel body's inertia.
        I_twist = link_mass * unit.get_moments()[2]
        for what, k, m in (("shear (y)", shear_stiffness, 2 * link_mass),
                           ("twist", twist_stiffness, I_twist)):
            if math.sqrt(k / m) * dt > MAX_OMEGA_DT:
                raise ValueError(
                    f"AddGelShearCompliance: the {what} mode (stiffness {k:.4g}, inertia {m:.3g}) "
                    f"is too fast for the plant step {dt} s; raise link_mass above "
                    f"{link_mass * (math.sqrt(k / m) * dt / MAX_OMEGA_DT) ** 2:.3g} kg")
    geometry_name = inspector.GetName(pad_geometry_id).rsplit("::", 1)[-1]
    instance = plant.AddModelInstance(name or f"{geometry_name}_gel")
    # The chain's masses are numerical (they let the plant step resolve the explicit springs);
    # a real gel weighs a few grams and its weight does not shear it, so gravity is off for them.
    plant.set_gravity_enabled(instance, False)
    spatial = SpatialInertia(link_mass, np.zeros(3), unit)
    link_x = plant.AddRigidBody(f"{geometry_name}_shear_x", instance, spatial)
    link_y = plant.AddRigidBody(f"{geometry_name}_shear_y", instance, spatial)
    gel = plant.AddRigidBody(f"{geometry_name}_gel", instance, spatial)
    shear_x = plant.AddJoint(PrismaticJoint(f"{geometry_name}_shear_x", sensing_frame,
                                            link_x.body_frame(), [1.0, 0.0, 0.0],
                                            damping=damping_time * shear_stiffness))
    shear_y = plant.AddJoint(PrismaticJoint(f"{geometry_name}_shear_y", link_x.body_frame(),
                                            link_y.body_frame(), [0.0, 1.0, 0.0],
                                            damping=damping_time * shear_stiffness))
    twist = plant.AddJoint(RevoluteJoint(f"{geometry_name}_twist", link_y.body_frame(),
                                         gel.body_frame(), [0.0, 0.0, 1.0],
                                         damping=damping_time * twist_stiffness))
    plant.AddForceElement(PrismaticSpring(shear_x, 0.0, shear_stiffness))
    plant.AddForceElement(PrismaticSpring(shear_y, 0.0, shear_stiffness))
    plant.AddForceElement(RevoluteSpring(twist, 0.0, twist_stiffness))
    # The copy, where the original sits when the gel is at rest (X_SG = X_SB X_BG).
    gel_id = plant.RegisterCollisionGeometry(gel, RigidTransform(X_SG), shape, geometry_name, props)
    scene_graph.RemoveRole(plant.get_source_id(), pad_geometry_id, Role.kProximity)
    scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(
        GeometrySet([gel_id]), GeometrySet([i for i in plant.GetCollisionGeometriesForBody(backing)
                     if inspector.GetProximityProperties(i) is not None])))
    return GelShear(body=gel, shear_x=shear_x, shear_y=shear_y, twist=twist, pad_geometry_id=gel_id)
