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


class TcpStiffness(LeafSystem):
    """Cartesian stiffness at the TCP on top of the joint PD: holds the hand's orientation and
    its horizontal position against contact loads.

    Joint PD alone gives the TCP a coupled compliance: an upward load on the held object
    (1 N) also moves the TCP about 0.5 mm in +x and pitches the hand about 0.12 deg, so a peg
    whose tip sticks on a shelf is dragged sideways in the grasp whatever the shelf's own
    moment. This adds a wrench at the TCP, mapped to joint torques through the Jacobian:

        w = K_p (J dq) + D (J dv) + w_i,    dq = q_commanded - q,  dv = v_commanded - v,
        tau = J^T w,

    per TCP coordinate [rx, ry, rz, x, y, z] in W. v_commanded is the change of q_commanded
    over the last ``rate_hz`` period (diff IK's velocity output is direct feedthrough of the
    goal, too costly to read at every plant step). The integral term w_i (updated at
    ``rate_hz``, time constant ``integral_time`` s, clipped to ``integral_limit``) removes the
    steady yield; J dq is corrected at ``rate_hz`` to the exact pose error of the TCP at q from
    the TCP at q_commanded, so what the integral removes is the error itself, not only its
    linearisation. A gain of 0 leaves a coordinate to the joint PD alone (the config's
    suggestion leaves z, so the arm still yields upwards on contact, and the yaw). The
    Jacobian is the control model's at the measured q, refreshed at ``rate_hz``. The torques
    are explicit (applied at each plant step), so the gains must stay where the plant step is
    stable for the Panda's TCP inertia (checked at 2 ms): the damping is ``damping_ratio`` of
    critical for the TCP's operational-space inertia at ``q_nominal`` (diagonal), on the
    translations only (explicit rotational damping acts on the light wrist and is unstable at
    2 ms; the wrist joints' implicit PD damps the rotations).

    Ports: inputs ``estimated_state`` (14), ``commanded_position`` (7); output
    ``generalized_force`` (7, N m).
    """

    def __init__(self, model: ControlModel, stiffness, *, rate_hz: float, damping_ratio: float = 0.4,
                 integral_time: float = 0.02, integral_limit=(5.0, 5.0, 5.0, 30.0, 30.0, 30.0),
                 q_nominal=None):
        super().__init__()
        self._model = model
        self._plant = model.plant
        self._ctx = self._plant.CreateDefaultContext()
        self._kp = np.asarray(stiffness, float)
        if self._kp.shape != (6,) or (self._kp < 0).any():
            raise ValueError(f"TCP stiffness needs 6 non-negative values, got {stiffness}")
        self._period = 1.0 / rate_hz
        self._ti = float(integral_time)
        self._wmax = np.asarray(integral_limit, float)
        q0 = np.asarray(g.PANDA_READY_Q if q_nominal is None else q_nominal, float)
        J0 = self._jacobian(q0)
        M = self._plant.CalcMassMatrix(self._ctx)
        lam = np.diag(np.linalg.inv(J0 @ np.linalg.solve(M, J0.T)))
        self._kd = 2.0 * damping_ratio * np.sqrt(self._kp * lam)
        self._kd[:3] = 0.0
        self.DeclareVectorInputPort("estimated_state", 14)
        self.DeclareVectorInputPort("commanded_position", 7)
        # State: [integral wrench (6); pose error - J dq (6); q_commanded (7), its rate (7);
        # Jacobian (42, row-major)].
        self._state = self.DeclareDiscreteState(np.concatenate([np.zeros(12), q0, np.zeros(7), J0.ravel()]))
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self.DeclareVectorOutputPort("generalized_force", 7, self._calc,
                                     prerequisites_of_calc={self.all_input_ports_ticket(),
                                                            self.discrete_state_ticket(self._state)})

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        self._plant.SetPositions(self._ctx, q)
        return self._plant.CalcJacobianSpatialVelocity(
            self._ctx, JacobianWrtVariable.kV, self._model.tcp_frame, np.zeros(3),
            self._plant.world_frame(), self._plant.world_frame())

    def reset(self, context, q: np.ndarray) -> None:
        """Zeroes the integral and takes the Jacobian at q (an episode start)."""
        q = np.asarray(q, float)
        context.get_mutable_discrete_state(self._state).SetFromVector(
            np.concatenate([np.zeros(12), q, np.zeros(7), self._jacobian(q).ravel()]))

    def _error(self, context, J, v_cmd):
        x = self.get_input_port(0).Eval(context)
        dq = self.get_input_port(1).Eval(context) - x[:7]
        return J @ dq, J @ (v_cmd - x[7:])

    def _pose_error(self, q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
        frame = self._model.tcp_frame
        self._plant.SetPositions(self._ctx, q_cmd)
        X_cmd = frame.CalcPoseInWorld(self._ctx)
        self._plant.SetPositions(self._ctx, q)
        X = frame.CalcPoseInWorld(self._ctx)
        aa = (X_cmd.rotation() @ X.rotation().inverse()).ToAngleAxis()
        return np.concatenate([aa.axis() * aa.angle(), X_cmd.translation() - X.translation()])

    def _update(self, context, state):
        s = context.get_discrete_state(self._state).get_value()
        q = self.get_input_port(0).Eval(context)[:7]
        q_cmd = self.get_input_port(1).Eval(context)
        J = self._jacobian(q)
        e = self._pose_error(q, q_cmd)
        w_i = np.clip(s[:6] + self._kp * e * (self._period / self._ti), -self._wmax, self._wmax)
        v_cmd = (q_cmd - s[12:19]) / self._period
        state.get_mutable_vector(self._state).SetFromVector(
            np.concatenate([w_i, e - J @ (q_cmd - q), q_cmd, v_cmd, J.ravel()]))

    def _calc(self, context, output):
        s = context.get_discrete_state(self._state).get_value()
        J = s[26:].reshape(6, 7)
        e, V = self._error(context, J, s[19:26])
        output.SetFromVector(J.T @ (self._kp * (e + s[6:12]) + self._kd * V + s[:6]))
