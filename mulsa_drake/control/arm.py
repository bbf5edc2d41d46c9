"""Arm control: a control model of the Panda, differential IK, gravity compensation.

The simulated arm is driven like the paper's: a 10 Hz Cartesian displacement
command becomes a TCP goal pose, Drake's DifferentialInverseKinematicsController
(200 Hz) turns it into joint position/velocity commands, and the plant's implicit
joint PD (at the plant rate) plus a gravity feed-forward that includes the hand
and the held object track them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common import Parallelism
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsController,
    DifferentialInverseKinematicsSystem,
)
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    JacobianWrtVariable,
    SpatialInertia,
    UnitInertia,
)
from pydrake.planning import (
    DofMask,
    JointLimits,
    RobotDiagramBuilder,
    SceneGraphCollisionChecker,
)
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import BusValue, LeafSystem

from mulsa_drake import geometry as g
from mulsa_drake.paths import add_model_packages

TCP_FRAME = "tcp"


@dataclass
class ControlModel:
    """An arm-only plant with the hand and held object lumped into one payload body.

    Used by differential IK (so fingers and object are not joints) and by the
    gravity feed-forward. ``tcp`` is the fingertip centre frame, fixed on the flange.
    """

    robot_diagram: object
    plant: MultibodyPlant
    arm: object  # ModelInstanceIndex
    tcp_frame: object
    collision_checker: SceneGraphCollisionChecker


def make_control_model(payload_mass: float, p_FlangePayload: np.ndarray) -> ControlModel:
    """Builds the control model.

    Args:
      payload_mass: mass (kg) of hand + fingers + held object, lumped on the flange.
      p_FlangePayload: the payload's centre of mass in the flange frame (m).
    """
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    parser = builder.parser()
    add_model_packages(parser.package_map())
    arm = parser.AddModels(url="package://mulsa_drake_models/panda/panda_arm.urdf")[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", arm))
    flange = plant.GetFrameByName("panda_link8", arm)
    payload = plant.AddRigidBody(
        "payload", arm,
        SpatialInertia(payload_mass, np.zeros(3), UnitInertia.SolidSphere(0.05)),
    )
    plant.WeldFrames(flange, payload.body_frame(), RigidTransform(p_FlangePayload))
    X_FlangeTcp = RigidTransform(RotationMatrix.MakeZRotation(g.HAND_YAW_ON_FLANGE), [0, 0, g.FINGERTIP_Z])
    plant.AddFrame(FixedOffsetFrame(TCP_FRAME, flange, X_FlangeTcp))
    plant.Finalize()
    diagram = builder.Build()
    checker = SceneGraphCollisionChecker(
        model=diagram, robot_model_instances=[arm], edge_step_size=0.05,
        env_collision_padding=0.0, self_collision_padding=0.0, implicit_context_parallelism=Parallelism(1),
    )
    return ControlModel(diagram, checker.plant(), arm, checker.plant().GetFrameByName(TCP_FRAME), checker)


def make_diff_ik(model: ControlModel, *, rate_hz: float, max_speed: float, max_angular_speed: float):
    """Drake's DifferentialInverseKinematicsController on the control model.

    Recipe: least-squares TCP tracking, joint centring in the null space, joint
    velocity limits that shrink near the position limits (so limits are respected),
    and a Cartesian speed limit.
    """
    S = DifferentialInverseKinematicsSystem
    recipe = S.Recipe()
    lsq = S.LeastSquaresCost.Config()
    lsq.cartesian_qp_weight = 100.0
    recipe.AddIngredient(S.LeastSquaresCost(lsq))
    centring = S.JointCenteringCost.Config()
    centring.posture_gain = 1.0
    recipe.AddIngredient(S.JointCenteringCost(centring))
    vel = S.JointVelocityLimitConstraint.Config()
    vel.min_margin = 0.02
    vel.influence_margin = 0.15
    recipe.AddIngredient(S.JointVelocityLimitConstraint(vel, JointLimits(model.plant)))
    V_limit = SpatialVelocity(np.full(3, max_angular_speed), np.full(3, max_speed))
    cart = S.CartesianVelocityLimitConstraint.Config()
    cart.V_next_TG_limit = V_limit.get_coeffs()
    recipe.AddIngredient(S.CartesianVelocityLimitConstraint(cart))
    system = S(
        recipe=recipe, task_frame="world", collision_checker=model.collision_checker,
        active_dof=DofMask(model.plant.num_positions(), True), time_step=1.0 / rate_hz,
        K_VX=1.0, Vd_TG_limit=V_limit,
    )
    controller = DifferentialInverseKinematicsController(system, [])
    controller.set_name("diff_ik")
    return controller


def tcp_goal_name(model: ControlModel) -> str:
    """The BusValue key diff IK expects for the TCP goal (the frame's scoped name)."""
    return model.tcp_frame.scoped_name().get_full()


class PoseToBus(LeafSystem):
    """Wraps a RigidTransform (``X_WT_desired``) into the BusValue diff IK reads."""

    def __init__(self, goal_name: str):
        super().__init__()
        self._goal = goal_name
        self.DeclareAbstractInputPort("X_WT_desired", AbstractValue.Make(RigidTransform()))
        bus = BusValue()
        bus.Set(goal_name, AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractOutputPort("desired_poses", lambda: AbstractValue.Make(bus), self._calc)

    def _calc(self, context, output):
        bus = output.get_mutable_value()
        bus.Set(self._goal, AbstractValue.Make(self.get_input_port().Eval(context)))


def make_gravity_compensation(model: ControlModel):
    """Drake's InverseDynamics in gravity-compensation mode on the control model.

    Input ``estimated_state`` (14); output ``generalized_force`` (7, N m): the
    torques that hold arm + hand + held object against gravity.
    """
    system = InverseDynamics(plant=model.plant, mode=InverseDynamics.InverseDynamicsMode.kGravityCompensation)
    system.set_name("gravity_compensation")
    return system


def solve_tcp_ik(model: ControlModel, X_WT: RigidTransform, q_seed: np.ndarray,
                 iterations: int = 200, tol: float = 1e-7) -> np.ndarray:
    """Joint positions that put the TCP at X_WT (damped least squares, joint-limited).

    Used to place the arm at an episode's start pose. Raises ValueError if the
    pose cannot be reached within 1 mm / 0.01 rad.
    """
    plant, frame = model.plant, model.tcp_frame
    ctx = plant.CreateDefaultContext()
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    q = np.clip(np.asarray(q_seed, float).copy(), lo, hi)
    for _ in range(iterations):
        plant.SetPositions(ctx, q)
        X = frame.CalcPoseInWorld(ctx)
        dR = (X_WT.rotation() @ X.rotation().inverse()).ToAngleAxis()
        err = np.concatenate([dR.axis() * dR.angle(), X_WT.translation() - X.translation()])
        if np.linalg.norm(err) < tol:
            break
        J = plant.CalcJacobianSpatialVelocity(
            ctx, JacobianWrtVariable.kV, frame, np.zeros(3), plant.world_frame(), plant.world_frame()
        )
        lam = 1e-4
        dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), err)
        q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
    plant.SetPositions(ctx, q)
    X = frame.CalcPoseInWorld(ctx)
    if np.linalg.norm(X.translation() - X_WT.translation()) > 1e-3 or \
            (X.rotation().inverse() @ X_WT.rotation()).ToAngleAxis().angle() > 1e-2:
        raise ValueError(f"TCP pose {X_WT.translation()} is out of the arm's reach")
    return q
