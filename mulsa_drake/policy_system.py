"""FusionPolicySystem: a trained fusion checkpoint as a Drake LeafSystem (closes the loop).

The system wraps :func:`~mulsa_drake.learning.checkpoint.load_checkpoint`,
:class:`~mulsa_drake.learning.inference.ObservationPreprocessor` (the training loader's
preprocessing: resize, centre crop, tactile difference, 16 kHz log-mel) and
:class:`~mulsa_drake.learning.inference.StreamingPolicy` (windows of N observations 0.5 s
apart, per-frame embedding cache).

Input ports (named like the station's outputs, so :func:`~mulsa_drake.tasks.common.connect_policy`
wires them), only those the checkpoint's modalities need:

  ``camera.rgb_image``                                   (v)
  ``gelsight_left.tactile_image``, ``gelsight_right.tactile_image``   (t)
  ``microphone.audio_buffer``, ``microphone.sample_count``            (a)
  ``panda.tcp_pose_measured``   (only with the scripted alignment phase, packing)
  ``plant.body_poses``          (only with the scripted aiming, pouring)

Output ports (constant between ticks, from the Context's discrete state):

  ``action``     (d,) in {-1, 0, 1}
  ``command``    (d,) the Cartesian displacement the action asks for (``ActionSpace.displacement``)
  ``attention``  (3,) aggregated attention per modality, order (v, a, t) (paper Fig. 5);
                 zeros for absent modalities and for methods without attention
  ``logits``     (3^d,) or (3 d,) the model's raw output of the last tick

Timing. The model runs in a periodic unrestricted update at the policy rate (10 Hz) at
``t_k + offset_s`` (offset 0.1 ms): Drake evaluates simultaneous updates against the
pre-update state, so an update at exactly t_k would not see the camera / GelSight samples
taken at t_k, which the recorded demonstrations (and so the training windows) pair with
tick t_k. Just after t_k it sees exactly what the recorder saw. The station's command reads
the action at t_{k+1}, as it reads the scripted expert's decision of t_k: same latency.
Audio windows end at sample round(t_k fs); the 10 ms block synthesised at t_k lies after
that end and only feeds the resampler, as in the loader's whole-episode resampling.

State (all in the Context): an abstract :class:`PolicyMemory` (StreamingPolicy history,
tactile reference frames, alignment phase, step counter, last tick time) and discrete
groups for the outputs. The model itself is constant (eval mode, never trained here).

Alignment. ``alignment="scripted"`` runs a heuristic visual alignment first: the scripted
expert's ALIGN rule (``ScriptedPackingPolicy``: step x/y towards the opening's centre while
|error| > ``tasks.packing.ALIGN_TOLERANCE`` (1 mm, the expert's dead band), descend while the
object's tip is > 8 mm above the rim) on
``panda.tcp_pose_measured``, then hands over to the learned policy for good. The model
still sees every tick (its history must cover the alignment). In pouring,
``alignment="scripted"`` aims the stream by the scripted expert's rule for the whole
episode (``tasks.pouring.stream_aim_error``: x steps until the stream's crossing of the
fixed cup's rim is over the cup's centre, from ``plant.body_poses``) while the learned
policy decides the tilt (phi): when to pour and when to stop. ``alignment="auto"``
(default) picks "scripted" for packing checkpoints without vision (the paper's A+T
ablation) and "none" otherwise.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgb8U, ImageRgba8U

from mulsa_drake.learning.checkpoint import Checkpoint, load_checkpoint
from mulsa_drake.learning.inference import ObservationPreprocessor, StreamingPolicy
from mulsa_drake.learning.models import aggregate_attention_per_modality

ALIGNMENTS = ("auto", "scripted", "none")
ATTENTION_ORDER = "vat"


@dataclass
class PolicyMemory:
    """Everything the policy remembers within an episode (kept in the Context).

    Tensors are never modified in place, so a copy shares them (Drake clones abstract
    state values with ``copy.deepcopy`` at every update: this keeps that cheap).
    """

    history: dict = field(default_factory=dict)  # StreamingPolicy.get_history()
    tactile_reference: tuple | None = None
    aligning: bool = False
    steps: int = 0
    last_tick: float = float("nan")  # t_k of the last model run
    encoder_calls: int = 0

    def __deepcopy__(self, memo) -> "PolicyMemory":
        return PolicyMemory({m: list(h) for m, h in self.history.items()}, self.tactile_reference,
                            self.aligning, self.steps, self.last_tick, self.encoder_calls)


def _as_checkpoint(checkpoint) -> Checkpoint:
    if isinstance(checkpoint, Checkpoint):
        return checkpoint
    return load_checkpoint(resolve_checkpoint_path(checkpoint))


def resolve_checkpoint_path(path) -> str:
    """A run folder (its ``best`` checkpoint) or a checkpoint stem / .json / .safetensors."""
    p = str(path)
    if os.path.isdir(p):
        for name in ("best", "last"):
            if os.path.isfile(os.path.join(p, name + ".json")):
                return os.path.join(p, name)
        raise ValueError(f"no checkpoint in run folder {p!r} (best.json / last.json missing)")
    return p


def resolve_alignment(alignment: str, task: str, modalities: str) -> str:
    """"scripted" or "none" for a policy of ``task`` reading ``modalities`` (see the module
    docstring: "auto" scripts the alignment of packing policies without vision)."""
    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; allowed: {', '.join(ALIGNMENTS)}")
    if alignment == "auto":
        alignment = "scripted" if (task == "packing" and "v" not in modalities) else "none"
    if alignment == "scripted" and task not in ("packing", "pouring"):
        raise ValueError(f"alignment='scripted' exists for packing and pouring, not {task!r}")
    return alignment


class FusionPolicySystem(LeafSystem):
    """A trained fusion policy as a 10 Hz Drake system (see the module docstring)."""

    def __init__(self, checkpoint, station, *, use_cache: bool = True, alignment: str = "auto",
                 channels_last: bool = True, offset_s: float = 1e-4, rate_hz: float | None = None):
        super().__init__()
        ck = self.checkpoint = _as_checkpoint(checkpoint)
        cfg = self.model_config = ck.model_config
        sc = station.scenario
        if cfg.task != sc.task:
            raise ValueError(f"checkpoint is a {cfg.task!r} policy but the station runs task {sc.task!r}")
        if ck.window_config is None:
            raise ValueError("checkpoint has no window_config: cannot rebuild its preprocessing")
        self.alignment = resolve_alignment(alignment, cfg.task, cfg.modalities)
        self.modalities = cfg.modalities
        need = {"v": ("camera", "camera.enabled"), "t": ("gelsight_left", "gelsight.enabled"),
                "a": ("microphone", "microphone.enabled")}
        for m in self.modalities:
            system, flag = need[m]
            if system not in station.systems:
                raise ValueError(f"the checkpoint uses modality {m!r} but the station has no {system} "
                                 f"(scenario {flag} is false)")
        src = ck.meta.get("camera_source_wh")
        if "v" in self.modalities and src is not None and [sc.camera.width, sc.camera.height] != list(src):
            raise ValueError(f"the checkpoint learned on {src[0]} x {src[1]} camera frames but the station "
                             f"renders {sc.camera.width} x {sc.camera.height}: set camera.width/height to "
                             f"{src[0]}/{src[1]} (mulsa evaluate does so itself)")
        self.space = station.action_space
        if self.space.dim != cfg.action_dims:
            raise ValueError(f"checkpoint has {cfg.action_dims} action dims, the station's action space "
                             f"{self.space.dim}")
        self.rate_hz = float(rate_hz or sc.policy_rate_hz)
        self.period = 1.0 / self.rate_hz
        if not 0.0 <= offset_s < self.period:
            raise ValueError(f"offset_s must be in [0, {self.period}), got {offset_s}")
        self.offset_s = float(offset_s)
        self.use_cache = bool(use_cache)
        self.preprocessor = ObservationPreprocessor(ck.window_config, ck.meta.get("frontends"))
        self.stream = StreamingPolicy(ck.model, spacing_s=ck.window_config.spacing_s,
                                      use_cache=use_cache, channels_last=channels_last)
        d = cfg.action_dims

        # Inputs.
        self._ports = {}
        if "v" in self.modalities:
            self._ports["camera"] = self.DeclareAbstractInputPort(
                "camera.rgb_image", AbstractValue.Make(ImageRgba8U()))
        if "t" in self.modalities:
            for side in ("left", "right"):
                self._ports[side] = self.DeclareAbstractInputPort(
                    f"gelsight_{side}.tactile_image", AbstractValue.Make(ImageRgb8U()))
        if "a" in self.modalities:
            n = station.diagram.GetOutputPort("microphone.audio_buffer").size()
            self._ports["audio"] = self.DeclareVectorInputPort("microphone.audio_buffer", n)
            self._ports["count"] = self.DeclareVectorInputPort("microphone.sample_count", 1)
            self.audio_rate = int(round(sc.microphone.sensor.sample_rate))
        if self.alignment == "scripted" and cfg.task == "pouring":
            self._ports["poses"] = self.DeclareAbstractInputPort(
                "plant.body_poses", AbstractValue.Make([RigidTransform()]))
            from mulsa_drake.tasks.pouring import aim_action, stream_aim_error

            self._held = int(station.scene.object_body.index())
            self._fixed = int(station.scene.fixed_body.index())
            self._aim_action, self._stream_aim_error = aim_action, stream_aim_error
        elif self.alignment == "scripted":
            self._ports["tcp"] = self.DeclareAbstractInputPort(
                "panda.tcp_pose_measured", AbstractValue.Make(RigidTransform()))
            from mulsa_drake.tasks.packing import ALIGN_TOLERANCE, pocket_centre_W

            scene = station.scene
            self._p_target = pocket_centre_W(scene)
            self._p_TTip = scene.X_TO @ np.array([0.0, 0.0, scene.object_half_length])
            # The expert's dead band: with 0.3 mm (0.6 step) the lagging arm circled the
            # target for good in 5 of 20 trials per method and never handed over.
            self._align_tolerance = ALIGN_TOLERANCE
            self._clearance = 0.008  # ScriptedPackingPolicy's approach_clearance

        # State and outputs.
        self._mem = self.DeclareAbstractState(AbstractValue.Make(self._initial_memory()))
        n_logits = cfg.num_classes if cfg.head == "joint" else 3 * d
        self._action = self.DeclareDiscreteState(d)
        self._command = self.DeclareDiscreteState(d)
        self._attention = self.DeclareDiscreteState(3)
        self._logits = self.DeclareDiscreteState(n_logits)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.period, self.offset_s, self._update)
        self.DeclareStateOutputPort("action", self._action)
        self.DeclareStateOutputPort("command", self._command)
        self.DeclareStateOutputPort("attention", self._attention)
        self.DeclareStateOutputPort("logits", self._logits)

    # ------------------------------------------------------------------ episode state
    def _initial_memory(self) -> PolicyMemory:
        hist = {m: [] for m in self.modalities}
        return PolicyMemory(history=hist, aligning="tcp" in self._ports)  # packing's alignment phase

    def reset(self, context, seed: int = 0) -> None:
        """New episode: empty history, alignment phase (if any), zero outputs. The policy is
        deterministic (argmax); ``seed`` is accepted like the scripted policies'."""
        context.get_mutable_abstract_state(int(self._mem)).set_value(self._initial_memory())
        for group in (self._action, self._command, self._attention, self._logits):
            v = context.get_mutable_discrete_state(group)
            v.SetFromVector(np.zeros(v.size()))

    def memory(self, context) -> PolicyMemory:
        """The policy's episode memory in ``context`` (its own context)."""
        return context.get_abstract_state(int(self._mem)).get_value()

    # ------------------------------------------------------------------ the tick
    def observations(self, context, t_k: float) -> dict:
        """Raw sensor data of the tick as ObservationPreprocessor arguments."""
        kw = {}
        if "v" in self.modalities:
            kw["camera"] = np.array(self._ports["camera"].Eval(context).data[:, :, :3])
        if "t" in self.modalities:
            kw["tactile_left"] = np.array(self._ports["left"].Eval(context).data)
            kw["tactile_right"] = np.array(self._ports["right"].Eval(context).data)
        if "a" in self.modalities:
            buf = self._ports["audio"].Eval(context)
            count = int(round(self._ports["count"].Eval(context)[0]))
            n = min(count, len(buf))
            kw["audio"] = np.asarray(buf[len(buf) - n:], np.float32)
            kw["audio_rate"] = self.audio_rate
            kw["audio_start_sample"] = count - n
        return kw

    def _align_action(self, context) -> np.ndarray | None:
        """The scripted ALIGN action, or None once aligned above the opening."""
        X_WT = self._ports["tcp"].Eval(context)
        err = self._p_target[:2] - X_WT.translation()[:2]
        a = np.zeros(self.space.dim)
        a[:2] = np.where(np.abs(err) > self._align_tolerance, np.sign(err), 0.0)
        if not a[:2].any():
            return None
        if (X_WT @ self._p_TTip)[2] - self._p_target[2] > self._clearance:
            a[2] = -1
        return a

    def _aim_x(self, context) -> float:
        """Pouring's scripted aiming: the expert's x action for the stream (no vision noise)."""
        poses = self._ports["poses"].Eval(context)
        return self._aim_action(self._stream_aim_error(poses[self._held], poses[self._fixed]),
                                self.space.step_plus[0])

    def _update(self, context, state) -> None:
        mem = self.memory(context)
        k = int(round((context.get_time() - self.offset_s) * self.rate_hz))
        t_k = k * self.period
        raw = self.observations(context, t_k)
        pre, stream = self.preprocessor, self.stream
        pre.tactile_reference = mem.tactile_reference
        if "audio" in raw:
            audio = raw.pop("audio")
            end = int(round(t_k * raw["audio_rate"]))
            obs = pre(**raw)
            obs["a"] = pre.audio(audio, raw["audio_rate"], raw["audio_start_sample"],
                                 end_sample=min(end, raw["audio_start_sample"] + len(audio)))
        else:
            obs = pre(**raw)
        stream.set_history(mem.history)
        stream.encoder_calls = 0
        with torch.inference_mode():
            out = stream.step(t_k, obs)
        action = out.action()[0].numpy().astype(float)
        attention = np.zeros(3)
        if out.attention is not None:
            attn = out.attention.float()
            n_obs = self.model_config.n_obs if attn.shape[-1] != len(self.modalities) else 1
            agg = aggregate_attention_per_modality(attn, self.modalities, n_obs)[0].numpy()
            for m, v in zip(self.modalities, agg, strict=True):
                attention[ATTENTION_ORDER.index(m)] = v
        aligning = mem.aligning
        if aligning:
            a = self._align_action(context)
            if a is None:
                aligning = False  # aligned: the learned policy takes over from this tick on
            else:
                action = a
        if "poses" in self._ports:
            action[0] = self._aim_x(context)
        new = PolicyMemory(stream.get_history(), pre.tactile_reference, aligning, mem.steps + 1, t_k,
                           mem.encoder_calls + stream.encoder_calls)
        state.get_mutable_abstract_state(int(self._mem)).set_value(new)
        state.get_mutable_discrete_state(self._action).SetFromVector(action)
        state.get_mutable_discrete_state(self._command).SetFromVector(self.space.displacement(action))
        state.get_mutable_discrete_state(self._attention).SetFromVector(attention)
        state.get_mutable_discrete_state(self._logits).SetFromVector(
            out.logits[0].reshape(-1).double().numpy())


def make_policy(station, checkpoint, **kw) -> FusionPolicySystem:
    """Policy factory in the style of ``episodes.expert_for``."""
    return FusionPolicySystem(checkpoint, station, **kw)
