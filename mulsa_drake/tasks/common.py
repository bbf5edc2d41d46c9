"""Pieces shared by the tasks: held-object load, outcomes, closed-loop episodes."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem


class HeldObjectLoad(LeafSystem):
    """Net force (N, in W) the scene exerts on the held object (excluding the hand).

    In a quasi-static grasp this is the extra load the gel pads carry beyond the
    object's weight: what a person holding the object feels as "contact".
    Input ``contact_results``; output ``force_W`` (3).
    """

    def __init__(self, plant, scene_graph, object_body_index, hand_body_indices):
        super().__init__()
        inspector = scene_graph.model_inspector()
        self._body_of = {}
        for gid in inspector.GetAllGeometryIds():
            self._body_of[gid] = int(plant.GetBodyFromFrameId(inspector.GetFrameId(gid)).index())
        self._object = int(object_body_index)
        self._exclude = {int(b) for b in hand_body_indices}
        self.DeclareAbstractInputPort("contact_results", AbstractValue.Make(ContactResults()))
        self.DeclareVectorOutputPort("force_W", 3, self._calc)

    def force(self, contact_results: ContactResults) -> np.ndarray:
        f = np.zeros(3)
        b, ex = self._object, self._exclude
        for i in range(contact_results.num_hydroelastic_contacts()):
            info = contact_results.hydroelastic_contact_info(i)
            s = info.contact_surface()
            bm, bn = self._body_of[s.id_M()], self._body_of[s.id_N()]
            F = info.F_Ac_W().translational()
            if bm == b and bn not in ex:
                f += F
            elif bn == b and bm not in ex:
                f -= F
        for i in range(contact_results.num_point_pair_contacts()):
            info = contact_results.point_pair_contact_info(i)
            ba, bb = int(info.bodyA_index()), int(info.bodyB_index())
            F = info.contact_force()
            if bb == b and ba not in ex:
                f += F
            elif ba == b and bb not in ex:
                f -= F
        return f

    def _calc(self, context, output):
        output.SetFromVector(self.force(self.get_input_port().Eval(context)))


@dataclass
class Outcome:
    """How an episode ended."""

    success: bool
    reason: str  # "inserted", "poured", "excessive_force", "object_slipped", "timeout", ...
    sim_time: float = 0.0  # s of simulated time
    wall_time: float = 0.0  # s
    info: dict = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("nan")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["real_time_factor"] = self.real_time_factor
        return d


def tick_range(ticks, name: str) -> tuple[int, int]:
    """A perturbation length ``ticks`` (a whole number, or (low, high) with 1 <= low <= high)
    as (low, high); ``name`` is the option the error names."""
    pair = (ticks, ticks) if isinstance(ticks, (int, np.integer)) else (
        tuple(ticks) if isinstance(ticks, (tuple, list)) else ())
    if not (len(pair) == 2 and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1
                                   for v in pair) and pair[0] <= pair[1]):
        raise ValueError(f"{name} must be a whole number >= 1 or (low, high) with 1 <= low <= high, "
                         f"got {ticks!r}")
    return int(pair[0]), int(pair[1])


def connect_policy(station, policy: LeafSystem, add_systems=None):
    """Closed-loop diagram: station + a policy whose input ports are named like
    station outputs and whose ``action`` output drives the station's ``action``
    (exported as ``policy.action``; a policy's ``expert_action``, the demonstration label,
    as ``policy.expert_action``).

    ``add_systems(builder, station_system)``, if given, may add observers fed by the
    station (e.g. mulsa_drake.sensor_panels) before the diagram is built."""
    builder = DiagramBuilder()
    st = builder.AddNamedSystem("station", station.diagram)
    pol = builder.AddNamedSystem("policy", policy)
    if add_systems is not None:
        add_systems(builder, st)
    for i in range(policy.num_input_ports()):
        port = policy.get_input_port(i)
        builder.Connect(st.GetOutputPort(port.get_name()), port)
    builder.Connect(pol.GetOutputPort("action"), st.GetInputPort("action"))
    for i in range(st.num_output_ports()):
        builder.ExportOutput(st.get_output_port(i), st.get_output_port(i).get_name())
    builder.ExportOutput(pol.GetOutputPort("action"), "policy.action")
    if policy.HasOutputPort("expert_action"):  # a demonstrator's label (DART: may differ from action)
        builder.ExportOutput(pol.GetOutputPort("expert_action"), "policy.expert_action")
    diagram = builder.Build()
    diagram.set_name("closed_loop")
    return diagram


_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def native_stdout_silenced():
    """Sends C-level stdout to /dev/null (OSQP, used by diff IK, prints on fd 1).

    Python-level output is flushed first; stderr (progress bars) is untouched, so
    ``--json`` output on stdout stays exactly one object.
    """
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # e.g. captured by pytest or Jupyter
        fd = 1
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        _LIBC.fflush(None)  # C stdio buffers what OSQP printed: drop it into /dev/null
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


class EpisodeLoop:
    """Runs one closed-loop episode tick by tick, checking the task's end conditions.

    ``task`` provides ``reset(station, context, seed)``, ``check(station, context)``
    (-> Outcome | None) and ``time_limit(station)``. ``add_systems`` goes to
    :func:`connect_policy` (extra systems fed by the station, e.g. live sensor panels).
    """

    def __init__(self, station, policy: LeafSystem, task, *, add_systems=None):
        self.station = station
        self.policy = policy
        self.task = task
        self.diagram = connect_policy(station, policy, add_systems)
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()

    def station_context(self):
        return self.station.diagram.GetMyMutableContextFromRoot(self.context)

    def run(self, seed: int, *, on_tick=None, observers=(), record_meshcat: bool = False) -> Outcome:
        """Runs one episode from ``seed``.

        ``on_tick(context)`` is called after every policy tick; ``observers`` is a
        sequence of ``(rate_hz, callback(context))`` called at each multiple of
        1/rate_hz (after that instant's events, so sensors sampled then are fresh),
        e.g. to record 30 Hz tactile frames. A task may add its own with
        ``task.observers(station)`` (same pairs, called first at each instant), e.g. to
        write plant parameters that follow a task model (pouring: the held cup's mass).
        """
        task_observers = getattr(self.task, "observers", None)
        if task_observers is not None:
            observers = list(task_observers(self.station)) + list(observers)
        self.context.SetTime(0.0)
        self.diagram.SetDefaultContext(self.context)
        start = self.task.reset(self.station, self.context, seed)
        self.station.set_episode_seed(self.context, seed)
        if hasattr(self.policy, "reset"):
            self.policy.reset(self.policy.GetMyMutableContextFromRoot(self.context), seed)
        vis = self.station.visualizer
        if record_meshcat and vis is not None:
            vis.DeleteRecording()
            vis.StartRecording(False)
        self.simulator.Initialize()
        # The k-th instant of a stream of period p is k * p in floating point,
        # exactly as Drake computes periodic event times, so each stop lands on its
        # events; every stream keeps its own counter.
        tick = 1.0 / self.station.scenario.policy_rate_hz
        periods = [1.0 / r for r, _ in observers]
        counts = [1] * len(observers)
        k_tick = 1
        limit = self.task.time_limit(self.station)
        wall0 = time.perf_counter()
        outcome = None
        if observers:
            with native_stdout_silenced():
                self.simulator.AdvancePendingEvents()  # the samples taken at t = 0
        for _, cb in observers:
            cb(self.context)
        while outcome is None:
            t_tick = k_tick * tick
            t_obs = [n * p for n, p in zip(counts, periods)]
            t = min([t_tick] + t_obs)
            with native_stdout_silenced():
                self.simulator.AdvanceTo(t)
                if observers:
                    self.simulator.AdvancePendingEvents()
            for i, (_, cb) in enumerate(observers):
                if t_obs[i] == t:
                    cb(self.context)
                    counts[i] += 1
            if t_tick != t:
                continue
            k_tick += 1
            if on_tick is not None:
                on_tick(self.context)
            outcome = self.task.check(self.station, self.context)
            if outcome is None and t >= limit - 1e-9:
                measure = getattr(self.task, "measure", None)
                outcome = Outcome(False, "timeout",
                                  info=measure(self.station, self.context) if measure is not None else {})
        outcome.sim_time = self.context.get_time()
        outcome.wall_time = time.perf_counter() - wall0
        outcome.info.update(start)
        if record_meshcat and vis is not None:
            vis.StopRecording()
            vis.PublishRecording()
        return outcome
