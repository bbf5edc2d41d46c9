"""Discrete actions at the policy rate -> a smoothly interpolated TCP goal pose."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import AbstractParameterIndex, BasicVector, LeafSystem


@dataclass
class ActionSpace:
    """How a discrete action a in {-1, 0, +1}^d maps to a TCP displacement.

    Each action dimension drives one command coordinate of s = (x, y, z, phi):
    translations of the TCP in W (m) and a rotation phi (rad) of the TCP about
    ``rotation_axis_W`` through the pivot P, fixed in the TCP frame at
    ``rotation_pivot_T`` (p_TP, m; the TCP itself by default; pouring pivots about
    the held cup's lip, as people pour). ``step_plus``/``step_minus`` give the
    size of a +1 / -1 action per tick in each command coordinate.
    """

    names: list[str] = field(default_factory=lambda: ["x", "y", "z"])
    step_plus: list[float] = field(default_factory=lambda: [5e-4, 5e-4, 5e-4])
    step_minus: list[float] = field(default_factory=lambda: [5e-4, 5e-4, 5e-4])
    rotation_axis_W: list[float] = field(default_factory=lambda: [0.0, 1.0, 0.0])
    rotation_pivot_T: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Workspace box for the accumulated displacement s (per command coordinate).
    lower: list[float] = field(default_factory=lambda: [-0.1, -0.1, -0.2])
    upper: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.1])

    COORDS = ("x", "y", "z", "phi")

    def __post_init__(self):
        for n in self.names:
            if n not in self.COORDS:
                raise ValueError(f"unknown action coordinate {n!r}; allowed: {', '.join(self.COORDS)}")
        d = len(self.names)
        for attr in ("step_plus", "step_minus", "lower", "upper"):
            if len(getattr(self, attr)) != d:
                raise ValueError(f"ActionSpace.{attr} needs {d} values, got {len(getattr(self, attr))}")
        if len(self.rotation_pivot_T) != 3:
            raise ValueError(f"ActionSpace.rotation_pivot_T needs 3 values (m), got {self.rotation_pivot_T}")

    @property
    def dim(self) -> int:
        return len(self.names)

    def displacement(self, action: np.ndarray) -> np.ndarray:
        """The change of s (length d) that one tick of ``action`` asks for."""
        a = np.clip(np.round(np.asarray(action, float)), -1, 1)
        return np.where(a > 0, a * np.asarray(self.step_plus), a * np.asarray(self.step_minus))


class CartesianDisplacementCommand(LeafSystem):
    """Integrates discrete actions into a TCP goal pose ``X_WT_desired``.

    At each policy tick t_k (period ``1 / rate_hz``) the ``action`` input is read
    (the action the policy decided at t_{k-1})
    and the commanded displacement s advances by one step per action dimension,
    clamped to the workspace box. Between ticks the goal moves linearly from the
    previous to the new s, so the arm moves smoothly at step/period (5 mm/s for
    0.5 mm at 10 Hz). The start pose X_WT0 is a parameter of the Context.

    Ports: input ``action`` (d); outputs ``X_WT_desired`` (RigidTransform),
    ``displacement`` (d, the accumulated s), ``command`` (d, the last tick's step).
    State: [s_prev (d), s_next (d), t_k (1)].
    """

    def __init__(self, space: ActionSpace, rate_hz: float = 10.0):
        super().__init__()
        self._space = space
        self._period = 1.0 / rate_hz
        d = space.dim
        self._d = d
        self.DeclareVectorInputPort("action", d)
        self._state = self.DeclareDiscreteState(2 * d + 1)
        self._X0 = self.DeclareAbstractParameter(AbstractValue.Make(RigidTransform()))
        # An unrestricted update runs before every discrete update at the same
        # instant, so the command always reads the action the policy decided at the
        # previous tick, however the policy updates (one tick of policy latency).
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._tick)
        self.DeclareAbstractOutputPort(
            "X_WT_desired", lambda: AbstractValue.Make(RigidTransform()), self._calc_pose,
            prerequisites_of_calc={self.time_ticket(), self.discrete_state_ticket(self._state),
                                   self.abstract_parameter_ticket(AbstractParameterIndex(self._X0))},
        )
        self.DeclareVectorOutputPort("displacement", d, self._calc_s,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state)})
        self.DeclareVectorOutputPort("command", d, self._calc_cmd,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state)})

    @property
    def space(self) -> ActionSpace:
        return self._space

    def set_start_pose(self, context, X_WT0: RigidTransform) -> None:
        """Sets the episode's start pose and zeroes the displacement."""
        context.get_mutable_abstract_parameter(int(self._X0)).set_value(X_WT0)
        context.get_mutable_discrete_state(self._state).SetFromVector(np.zeros(2 * self._d + 1))

    def _tick(self, context, state):
        x = context.get_discrete_state(self._state).get_value()
        d = self._d
        s_next = x[d:2 * d]
        port = self.get_input_port()
        action = port.Eval(context) if port.HasValue(context) else np.zeros(d)
        step = self._space.displacement(action)
        s_new = np.clip(s_next + step, self._space.lower, self._space.upper)
        state.get_mutable_discrete_state(self._state).SetFromVector(
            np.concatenate([s_next, s_new, [context.get_time()]])
        )

    def _s_at(self, context) -> np.ndarray:
        x = context.get_discrete_state(self._state).get_value()
        d = self._d
        alpha = np.clip((context.get_time() - x[2 * d]) / self._period, 0.0, 1.0)
        return x[:d] + alpha * (x[d:2 * d] - x[:d])

    def pose_of(self, X_WT0: RigidTransform, s: np.ndarray) -> RigidTransform:
        """TCP pose for displacement s from X_WT0."""
        p = X_WT0.translation().copy()
        R0 = X_WT0.rotation()
        R = R0
        for name, value in zip(self._space.names, s):
            if name == "phi":
                axis = np.asarray(self._space.rotation_axis_W, float)
                R = RotationMatrix(_axis_angle(axis / np.linalg.norm(axis), value)) @ R
            else:
                p["xyz".index(name)] += value
        # Rotating about the pivot P keeps p_WP (moved only by the translations) fixed.
        p_TP = np.asarray(self._space.rotation_pivot_T, float)
        p = p + R0 @ p_TP - R @ p_TP
        return RigidTransform(R, p)

    def _calc_pose(self, context, output):
        X0 = context.get_abstract_parameter(int(self._X0)).get_value()
        output.set_value(self.pose_of(X0, self._s_at(context)))

    def _calc_s(self, context, output: BasicVector):
        x = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(x[self._d:2 * self._d])

    def _calc_cmd(self, context, output: BasicVector):
        x = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(x[self._d:2 * self._d] - x[:self._d])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
