"""Small Drake scenes with one GelSight pad, for tests, benchmarks and demos.

A compliant-hydroelastic box pad (24 x 18 x 3 mm, 3e5 Pa by default) is welded to the world
with its sensing frame ``gelsight`` at the centre of its top face; an indenter (flat plate,
sphere or cylinder) on a prismatic joint along the pad normal is pushed onto it by the joint's
actuator (force from the exported ``actuation`` port), or, in the shear scene, a block is pressed
against a vertical pad while gravity pulls it along the pad plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Cylinder,
    ProximityProperties,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, SpatialInertia
from pydrake.systems.framework import DiagramBuilder

from mulsa_drake.sensors.gelsight import AddGelSightSensor, GelSightConfig, GelSightSensor

PAD_SIZE_M = (0.024, 0.018, 0.003)


@dataclass
class GelSightScene:
    diagram: object
    plant: object
    scene_graph: object
    sensor: GelSightSensor | None
    joint: PrismaticJoint
    """Normal joint: its translation is the indenter's height along the pad normal, m."""
    tangential_joint: PrismaticJoint | None = None

    def make_context(self, force_n: float, q0: float | None = None):
        """Fresh root context with the normal actuator force (N, pushing onto the pad)."""
        ctx = self.diagram.CreateDefaultContext()
        self.diagram.get_input_port(0).FixValue(ctx, np.array([-float(force_n)]))
        if q0 is not None:
            self.joint.set_translation(self.plant.GetMyMutableContextFromRoot(ctx), q0)
        return ctx


def _pad_properties(modulus_pa: float, friction: float) -> ProximityProperties:
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(1e-3, modulus_pa, props)
    AddContactMaterial(dissipation=5.0, friction=CoulombFriction(friction, friction),
                       properties=props)
    return props


def _rigid_properties(friction: float, resolution_m: float = 1e-3) -> ProximityProperties:
    props = ProximityProperties()
    AddRigidHydroelasticProperties(resolution_m, props)
    AddContactMaterial(friction=CoulombFriction(friction, friction), properties=props)
    return props


def _add_pad(plant, X_WS: RigidTransform, modulus_pa: float, friction: float,
             on_body: bool = False):
    """Pad box fixed in the world; its sensing frame S has origin at the top-face centre.
    With `on_body`, the pad and S belong to a body "finger" welded to the world at X_WS
    (S then sits 1 mm above the finger origin), else to the world body. Returns that body."""
    sx, sy, sz = PAD_SIZE_M
    if on_body:
        body = plant.AddRigidBody("finger", SpatialInertia.SolidBoxWithMass(
            0.02, 0.02, 0.02, 0.02))
        X_BS = RigidTransform([0.0, 0.0, 0.001])
        plant.WeldFrames(plant.world_frame(), body.body_frame(),
                         X_WS @ X_BS.inverse())
    else:
        body, X_BS = plant.world_body(), X_WS
    plant.RegisterCollisionGeometry(body, X_BS @ RigidTransform([0.0, 0.0, -sz / 2]),
                                    Box(sx, sy, sz), "gelsight_pad",
                                    _pad_properties(modulus_pa, friction))
    plant.AddFrame(FixedOffsetFrame("gelsight", body.body_frame(), X_BS))
    return body


def build_press_scene(indenter: str = "plate", angle_deg: float = 0.0,
                      config: GelSightConfig | None = None, with_sensor: bool = True,
                      time_step: float = 0.002, pad_modulus_pa: float = 3e5,
                      X_WS: RigidTransform | None = None, pad_on_body: bool = False,
                      pad_registered_last: bool = False,
                      indenter_hydroelastic: bool = True) -> GelSightScene:
    """Pad + indenter pushed along -z_S. indenter: 'plate' (50 x 50 mm rigid box), 'sphere'
    (radius 10 mm) or 'cylinder' (radius 5 mm, length 14 mm, axis in the pad plane at
    `angle_deg` from x_S). The actuator force is the diagram's input 0 (negative: towards pad).
    `pad_on_body`: the pad sits on a welded body instead of the world body.
    `pad_registered_last`: register the pad after the indenter (so it is id_N of the surface).
    `indenter_hydroelastic=False`: no hydroelastic properties on the indenter, so Drake falls
    back to point contact.
    """
    X_WS = RigidTransform(RollPitchYaw(0.3, -0.2, 0.5), [0.1, -0.05, 0.2]) if X_WS is None \
        else X_WS
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, contact_model="hydroelastic_with_fallback",
                             discrete_contact_approximation="sap"), builder)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    if not pad_registered_last:
        pad_body = _add_pad(plant, X_WS, pad_modulus_pa, 1.0, pad_on_body)
    body = plant.AddRigidBody("indenter", SpatialInertia.SolidBoxWithMass(
        0.05, 0.02, 0.02, 0.02))
    if indenter_hydroelastic:
        props = _rigid_properties(1.0)
    else:
        props = ProximityProperties()
        AddContactMaterial(friction=CoulombFriction(1.0, 1.0), properties=props)
    if indenter == "plate":
        plant.RegisterCollisionGeometry(body, RigidTransform([0, 0, 0.005]),
                                        Box(0.05, 0.05, 0.01), "plate", props)
    elif indenter == "sphere":
        plant.RegisterCollisionGeometry(body, RigidTransform([0, 0, 0.010]), Sphere(0.010),
                                        "sphere", props)
    elif indenter == "cylinder":
        R = RotationMatrix.MakeZRotation(np.deg2rad(angle_deg)) @ RotationMatrix.MakeYRotation(
            np.pi / 2)
        plant.RegisterCollisionGeometry(body, RigidTransform(R, [0, 0, 0.005]),
                                        Cylinder(0.005, 0.014), "cylinder", props)
    else:
        raise ValueError(f"unknown indenter {indenter!r}: use 'plate', 'sphere' or 'cylinder'")
    if pad_registered_last:
        pad_body = _add_pad(plant, X_WS, pad_modulus_pa, 1.0, pad_on_body)
    # The joint hangs off a world frame coincident with S (a joint to the pad's own body would
    # filter the pad/indenter collisions as adjacent bodies).
    base = plant.AddFrame(FixedOffsetFrame("indenter_base", plant.world_frame(), X_WS))
    joint = plant.AddJoint(PrismaticJoint("normal", base, body.body_frame(), [0, 0, 1],
                                          damping=30.0))
    plant.AddJointActuator("normal_actuator", joint)
    plant.Finalize()
    sensor = None
    if with_sensor:
        sensor = AddGelSightSensor(builder, plant, scene_graph, pad_body, "gelsight_pad",
                                   "gelsight", config, name="gelsight")
    builder.ExportInput(plant.get_actuation_input_port(), "actuation")
    return GelSightScene(builder.Build(), plant, scene_graph, sensor, joint)


def build_shear_scene(mass_kg: float = 0.1, config: GelSightConfig | None = None,
                      time_step: float = 0.002, friction: float = 1.0) -> GelSightScene:
    """Vertical pad (+z_S = +x_W, +x_S = +z_W up) and a 30 x 30 x 10 mm rigid block on two
    prismatic joints: along x_W (normal, actuated, input 0 = force towards the pad is negative)
    and along z_W (free: gravity pulls the block down, i.e. along -x_S, in the pad plane)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, contact_model="hydroelastic_with_fallback",
                             discrete_contact_approximation="sap"), builder)
    # Columns of R_WS are x_S, y_S, z_S in W: x_S = z_W, y_S = -y_W, z_S = x_W.
    R_WS = RotationMatrix(np.column_stack([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]]))
    X_WS = RigidTransform(R_WS, [0.0, 0.0, 0.3])
    _add_pad(plant, X_WS, 3e5, friction)
    carriage = plant.AddRigidBody("carriage", SpatialInertia.SolidBoxWithMass(
        0.01, 0.01, 0.01, 0.01))
    block = plant.AddRigidBody("block", SpatialInertia.SolidBoxWithMass(
        mass_kg, 0.03, 0.03, 0.01))
    S = plant.GetFrameByName("gelsight")
    normal = plant.AddJoint(PrismaticJoint("normal", S, carriage.body_frame(), [0, 0, 1],
                                           damping=30.0))
    plant.AddJointActuator("normal_actuator", normal)
    # Carriage frame == S orientation; the tangential joint axis is x_S (= world up).
    tangential = plant.AddJoint(PrismaticJoint("tangential", carriage.body_frame(),
                                               block.body_frame(), [1, 0, 0], damping=5.0))
    plant.RegisterCollisionGeometry(block, RigidTransform([0, 0, 0.005]),
                                    Box(0.03, 0.03, 0.01), "block",
                                    _rigid_properties(friction))
    plant.Finalize()
    # Gravity acts on the carriage too; it is held by the normal joint only along z_S.
    sensor = AddGelSightSensor(builder, plant, scene_graph, plant.world_body(), "gelsight_pad",
                               "gelsight", config, name="gelsight")
    builder.ExportInput(plant.get_actuation_input_port(), "actuation")
    return GelSightScene(builder.Build(), plant, scene_graph, sensor, normal, tangential)
