"""Panda hand force control: holds an object by friction only (no weld)."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem


class GripperForceController(LeafSystem):
    """Finger force control of the two-finger Panda hand.

    Each finger joint q_i is the finger's opening (m, 0 = closed). While ``grip``
    is 1 (the default when the port is unconnected) each finger is pushed closed
    with ``grip_force`` (N), so the object is held by the pads' friction alone
    and can slip or tilt in the grasp; while 0 the fingers servo open to
    ``open_width`` each with a force-limited PD. The two fingers are coupled by a
    stiff spring on the difference of their openings (N/m, ``centring_stiffness``),
    the counterpart of the real hand's synchronised fingers.

    Ports: input ``state`` (q1, q2, v1, v2), optional input ``grip`` (1);
    output ``actuation`` (2, N).
    """

    def __init__(self, grip_force: float, open_width: float = 0.035,
                 kp: float = 800.0, kd: float = 40.0, max_force: float = 70.0,
                 centring_stiffness: float = 2000.0, centring_damping: float = 20.0):
        super().__init__()
        if grip_force <= 0 or grip_force > max_force:
            raise ValueError(f"grip_force must be in (0, {max_force}] N, got {grip_force}")
        self._grip_force = float(grip_force)
        self._open_width = float(open_width)
        self._kp, self._kd, self._max = kp, kd, max_force
        self._kc, self._bc = centring_stiffness, centring_damping
        self.DeclareVectorInputPort("state", 4)
        self.DeclareVectorInputPort("grip", 1)
        self.DeclareVectorOutputPort("actuation", 2, self._calc)

    def _calc(self, context, output):
        x = self.get_input_port(0).Eval(context)
        q, v = x[:2], x[2:]
        grip_port = self.get_input_port(1)
        grip = grip_port.Eval(context)[0] > 0.5 if grip_port.HasValue(context) else True
        if grip:
            # Equal closing forces plus a stiff coupling of the two openings, like
            # the real hand's mechanically synchronised fingers (otherwise the
            # grasped object could drift sideways in the hand for free).
            dq, dv = q[0] - q[1], v[0] - v[1]
            coupling = 0.5 * (self._kc * dq + self._bc * dv)
            u = np.array([-self._grip_force - coupling, -self._grip_force + coupling])
        else:
            u = np.clip(self._kp * (self._open_width - q) - self._kd * v, -self._max, self._max)
        output.SetFromVector(u)
