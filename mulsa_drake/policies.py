"""Task-independent policy systems: all emit ``action`` at the policy rate."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem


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
