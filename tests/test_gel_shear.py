"""The gels' shear compliance (mulsa_drake.sensors.gel_shear): stiffness from the elastomer,
the model on a bare plant, and its errors. Its behaviour in the packing station (weight, the
flat bumps' tilt axes) is tested in test_gelsight_station.py."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from mulsa_drake import geometry as g
from mulsa_drake.config import ConfigError, Scenario
from mulsa_drake.sensors.gel_shear import AddGelShearCompliance, gel_shear_stiffness


def test_stiffness_is_the_elastomers_shear_over_the_loaded_area():
    """k = G A / H and k_twist = G J / H for the loaded centred rectangle (the whole pad by
    default; here half of it, the pad's aspect kept); J checked against a numerical polar
    moment."""
    G, H, L, W = 1.0e5, 0.003, 0.024, 0.018
    assert gel_shear_stiffness(G, H, L, W)[0] == pytest.approx(G * L * W / H)
    k, kt = gel_shear_stiffness(G, H, L, W, loaded_fraction=0.5)
    assert k == pytest.approx(G * 0.5 * L * W / H)
    a, b = L / np.sqrt(2), W / np.sqrt(2)
    x, y = np.meshgrid(np.linspace(-a / 2, a / 2, 801), np.linspace(-b / 2, b / 2, 801))
    J = np.trapezoid(np.trapezoid(x * x + y * y, dx=b / 800, axis=0), dx=a / 800)
    assert kt == pytest.approx(G * J / H, rel=1e-4)
    d = Scenario().robot.gel_shear  # the scenario's defaults: the GelSight config's gel
    assert d.shear_stiffness == pytest.approx(1.46e4, rel=0.01)
    assert d.twist_stiffness == pytest.approx(1.09, rel=0.01)
    with pytest.raises(ValueError, match="thickness_m must be positive, got 0"):
        gel_shear_stiffness(G, 0.0, L, W)
    with pytest.raises(ValueError, match=r"loaded_fraction must be in \(0, 1\], got 1.5"):
        gel_shear_stiffness(G, H, L, W, loaded_fraction=1.5)


def _pad_plant(time_step=0.002):
    """A finger welded to the world, its 3 mm gel pad facing +z, and a 100 g block resting on
    the pad; gravity (-9.81, 0, -20) m/s^2: the block presses the pad with 2 N and its weight
    along -x shears the gel."""
    builder = DiagramBuilder()
    plant, sg = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=time_step, contact_model="hydroelastic_with_fallback",
        discrete_contact_approximation="sap"), builder)
    finger = plant.AddRigidBody("finger", SpatialInertia(0.1, np.zeros(3), UnitInertia.SolidBox(0.03, 0.03, 0.01)))
    plant.WeldFrames(plant.world_frame(), finger.body_frame())
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(0.003, g.GEL_MODULUS, props)
    AddContactMaterial(dissipation=5.0, friction=CoulombFriction(1.0, 1.0), properties=props)
    H = g.GEL_THICKNESS
    pad = plant.RegisterCollisionGeometry(finger, RigidTransform(), Box(g.GEL_LENGTH, g.GEL_WIDTH, 2 * H),
                                          "pad", props)
    S = plant.AddFrame(FixedOffsetFrame("pad_S", finger.body_frame(), RigidTransform()))
    block = plant.AddRigidBody("block", SpatialInertia(0.1, np.zeros(3), UnitInertia.SolidBox(0.02, 0.02, 0.02)))
    rigid = ProximityProperties()
    AddRigidHydroelasticProperties(0.005, rigid)
    AddContactMaterial(friction=CoulombFriction(1.0, 1.0), properties=rigid)
    plant.RegisterCollisionGeometry(block, RigidTransform(), Box(0.02, 0.02, 0.02), "block", rigid)
    plant.mutable_gravity_field().set_gravity_vector([-9.81, 0.0, -20.0])
    return builder, plant, sg, pad, S, block


def test_a_resting_block_shears_the_gel_by_its_weight_over_k():
    """On a bare plant: a 100 g block pressed onto the pad (2 N normal) with 0.981 N of its
    weight along the pad's x shears the gel by F / k (within 2 %) and leaves y and the twist
    at rest."""
    builder, plant, sg, pad, S, block = _pad_plant()
    k, kt = gel_shear_stiffness(Scenario().gelsight.sensor.shear_modulus_pa, g.GEL_THICKNESS,
                                g.GEL_LENGTH, g.GEL_WIDTH)
    gel = AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=k, twist_stiffness=kt)
    plant.Finalize()
    diagram = builder.Build()
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyMutableContextFromRoot(ctx)
    plant.SetFreeBodyPose(pctx, block, RigidTransform(RotationMatrix(), [0, 0, g.GEL_THICKNESS + 0.0099]))
    sim = Simulator(diagram, ctx)
    sim.AdvanceTo(1.0)
    u = gel.displacement(pctx)
    assert u[0] == pytest.approx(-0.1 * 9.81 / k, rel=0.02), u
    assert abs(u[1]) < 1e-6 and abs(u[2]) < 1e-5, u


def test_errors_name_the_bad_value():
    builder, plant, sg, pad, S, block = _pad_plant()
    too_fast = (r"shear \(y\) mode \(stiffness 7000, inertia 0.002\) is too fast for the plant "
                r"step 0.002 s; raise link_mass above 0.00622 kg")
    with pytest.raises(ValueError, match=too_fast):
        AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=7e3, twist_stiffness=0.27,
                              link_mass=0.001)
    with pytest.raises(ValueError, match="shear_stiffness must be positive, got -1"):
        AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=-1.0, twist_stiffness=0.27)
    other = plant.AddFrame(FixedOffsetFrame("elsewhere", plant.world_frame(), RigidTransform()))
    with pytest.raises(ValueError, match="is on body 'world', the pad on 'finger'"):
        AddGelShearCompliance(plant, sg, pad, other, shear_stiffness=7e3, twist_stiffness=0.27)
    AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=7e3, twist_stiffness=0.27)
    with pytest.raises(ValueError, match="has no proximity role"):
        AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=7e3, twist_stiffness=0.27)
    plant.Finalize()
    with pytest.raises(ValueError, match=r"before plant.Finalize\(\)"):
        AddGelShearCompliance(plant, sg, pad, S, shear_stiffness=7e3, twist_stiffness=0.27)
    sc = Scenario()
    sc.robot.gel_shear.link_mass = 0.0
    with pytest.raises(ConfigError, match="robot.gel_shear.link_mass must be a positive number, got 0"):
        sc.validate()
