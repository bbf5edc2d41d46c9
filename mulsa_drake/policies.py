"""Task-independent policy systems: all emit ``action`` at the policy rate."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem


class ActionSequencePolicy(LeafSystem):
    """Plays back a fixed action sequence: row k at tick k, zeros after the end.

    Used for replaying recorded episodes and for open-loop tests. The tick index
    lives in the Context's discrete state. Output ``action`` (d).
    """

    def __init__(self, actions: np.ndarray, rate_hz: float = 10.0):
        super().__init__()
        actions = np.asarray(actions, float)
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise ValueError(f"actions must be a non-empty (K, d) array, got shape {actions.shape}")
        self._actions = actions
        d = actions.shape[1]
        self._state = self.DeclareDiscreteState(d + 1)  # [current action, next tick index]
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._tick)
        self.DeclareVectorOutputPort("action", d, self._calc,
                                     prerequisites_of_calc={self.xd_ticket()})

    def reset(self, context, seed: int = 0) -> None:
        context.get_mutable_discrete_state(self._state).SetFromVector(np.zeros(self._actions.shape[1] + 1))

    def _tick(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value()
        k = int(round(x[-1]))
        a = self._actions[k] if k < len(self._actions) else np.zeros(self._actions.shape[1])
        discrete_state.get_mutable_vector(self._state).SetFromVector(np.concatenate([a, [k + 1]]))

    def _calc(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[:-1])


class ExpertLabelledPolicy(Diagram):
    """A policy drives while an expert, fed the same inputs, labels every tick (DAgger,
    Ross et al., AISTATS 2011): ``action`` is the driver's, ``expert_action`` the expert's,
    which :class:`~mulsa_drake.data.recorder.EpisodeRecorder` stores as the label (and the
    driver's as ``action.executed``). Input ports: the union of both systems' inputs, by name.
    """

    def __init__(self, driver: LeafSystem, expert: LeafSystem):
        super().__init__()
        if not expert.HasOutputPort("action"):
            raise ValueError("the expert has no 'action' output port")
        b = DiagramBuilder()
        self.driver = b.AddNamedSystem("driver", driver)
        self.expert = b.AddNamedSystem("expert", expert)
        exported = {}
        for system in (self.driver, self.expert):
            for i in range(system.num_input_ports()):
                port = system.get_input_port(i)
                if port.get_name() in exported:
                    b.ConnectInput(exported[port.get_name()], port)
                else:
                    exported[port.get_name()] = b.ExportInput(port, port.get_name())
        b.ExportOutput(self.driver.GetOutputPort("action"), "action")
        label = "expert_action" if expert.HasOutputPort("expert_action") else "action"
        b.ExportOutput(self.expert.GetOutputPort(label), "expert_action")
        b.BuildInto(self)

    def reset(self, context, seed: int) -> None:
        """Resets both systems' Context state for an episode of ``seed``."""
        for system in (self.driver, self.expert):
            if hasattr(system, "reset"):
                system.reset(self.GetMutableSubsystemContext(system, context), seed)
