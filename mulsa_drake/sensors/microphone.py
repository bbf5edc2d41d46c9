"""Contact microphone: modal sound synthesis from MultibodyPlant contact results.

``ContactMicrophone`` is a LeafSystem attached to one body (the packing base; the receiving cup
when pouring). Every ``update_period`` (10 ms) a periodic discrete update reads the plant's
``contact_results``, ``body_spatial_velocities`` and ``body_poses`` and synthesises the next
block of ``sample_rate * update_period`` samples (441 at 44.1 kHz). Physics is never stepped at
audio rate. All state (resonator states, per-contact previous forces, previous body velocities,
counters, the newest block) is discrete state in the Context; the older blocks of the ring
buffer are an immutable abstract-state record filed by a periodic unrestricted update.

Timing: the update at ``t_k = k T`` produces block ``k``, the samples at times
``t_k + n / sample_rate``, n = 0..N-1, from the contacts seen at ``t_k`` (a zero-order hold of
the contact state over the block). Being a discrete update it runs after the plant's step at
``t_k`` and sees the contacts of the physics step that starts at ``t_k``; a contact whose
first step starts in ``(t_{k-1}, t_k]`` is first heard at sample 0 of block ``k``: 0 to one
block (10 ms) after the contact. After ``AdvanceTo(D)`` (D a multiple of T) exactly
``D * sample_rate`` samples exist, covering ``[0, D)``. Between events the ``audio`` output is
the block ``[t_k, t_k + T)``; a discrete update of another system at ``t_{k+1}`` reads the
pre-update value, i.e. exactly the samples up to its own time.

Sound model (docs/microphone.md has the derivation and the numbers):

* each material is a bank of modes ``a_k exp(-pi eta_k f_k t) sin(2 pi f_k t)``
  (``mulsa_drake.sensors.materials``) realised as exactly-discretised complex one-pole
  resonators ``z[n] = p z[n-1] + u[n]``, ``p = exp((-pi eta f + i 2 pi f) / fs)``,
  ``y = sum Im(z)``: the sampled impulse response is exact and the state carries across
  blocks, so block edges never click;
* contact onset (a geometry pair not in contact at the previous update): a collision impulse
  ``J = m_eff * dv_n`` (reduced mass of the two bodies times the normal approach speed lost
  since the previous update) plus a load step of the normal force ``F_n``, both at sample 0;
  a step ``dF`` excites mode k like an impulse ``dF / (2 pi f_k)`` (the ringing part of a
  step response; the piezo is AC coupled); both are low-passed per mode by the spectrum
  envelope ``1 / (1 + (2 f_k tau)^2)`` of a force pulse lasting the struck material's
  contact time ``tau``;
* a rise ``dF`` of an ongoing contact's normal force (above ``force_change_threshold``) is a
  step ``dF`` at a random sample of the block; a drop, or a contact that ends, a step of
  ``-release_gain * |dF|``;
* scraping: white force noise of std ``roughness * F_n * v_slip`` (slip speed = tangential
  relative velocity of the two bodies at the contact centroid), ramped linearly across the
  block from its previous value, through the same modes;
* the struck material is the softer one of the pair (longer ``contact_time_s``, then higher
  loss factor): a peg on sponge sounds like sponge;
* contacts involving the microphone's body (or bodies welded to it, not through the world) are
  heard at full strength, others at ``other_contact_gain_db`` (optionally through a chain of
  touching bodies, ``transmission_hops``);
* an optional ``external_excitation`` input lets other sound sources (pouring beads) inject a
  random impulse train and a tunable extra resonator (an air column) per block;
* first-order AC coupling (``highpass_hz``), output gain, a white noise floor (0 turns it off:
  free motion is then exactly zero) and clipping at full scale.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from mulsa_drake.sensors.materials import (
    AcousticMaterial,
    MaterialLookup,
    get_material,
    impulse_spectrum_envelope,
)

__all__ = [
    "ContactMicrophoneConfig",
    "ExternalExcitation",
    "EXTERNAL_EXCITATION_FIELDS",
    "ModalBank",
    "ContactMicrophone",
    "AddContactMicrophone",
]


# ----------------------------------------------------------------------------- configuration

from mulsa_drake.sensors.microphone_config import ContactMicrophoneConfig  # noqa: E402,F401

EXTERNAL_EXCITATION_FIELDS = (
    "impulse_rate",
    "impulse_mean",
    "impulse_spread",
    "body_gain",
    "resonance_frequency",
    "resonance_loss_factor",
    "resonance_gain",
    "noise_force",
)


@dataclass
class ExternalExcitation:
    """One external sound source for the next block (e.g. beads landing in the cup).

    Attributes:
        impulse_rate: mean rate of a Poisson impulse train [1/s] (beads per second =
            landing mass flow / bead mass), >= 0.
        impulse_mean: mean impulse per event [N s] (bead m * sqrt(2 g h)), >= 0.
        impulse_spread: relative std of the impulses (>= 0; each is mean * max(0, 1 + s xi)).
        body_gain: weight of the impulses on the microphone body's modes (the cup), >= 0.
        resonance_frequency: extra resonator frequency [Hz] (the air column above the fill,
            c / (4 (L + 0.61 r))); <= 0 disables it. May change every block (no click).
        resonance_loss_factor: its loss factor eta, in (0, 2).
        resonance_gain: its amplitude per unit impulse [full scale / (N s)], >= 0.
        noise_force: std of a continuous white force noise [N] on the same targets (a steady
            stream, rolling), >= 0.
    """

    impulse_rate: float = 0.0
    impulse_mean: float = 0.0
    impulse_spread: float = 0.0
    body_gain: float = 1.0
    resonance_frequency: float = 0.0
    resonance_loss_factor: float = 0.1
    resonance_gain: float = 0.0
    noise_force: float = 0.0

    def to_vector(self) -> np.ndarray:
        return np.array([getattr(self, f) for f in EXTERNAL_EXCITATION_FIELDS], dtype=float)

    @classmethod
    def from_vector(cls, v) -> ExternalExcitation:
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape[0] != len(EXTERNAL_EXCITATION_FIELDS):
            raise ValueError(f"external excitation needs {len(EXTERNAL_EXCITATION_FIELDS)} "
                             f"values {EXTERNAL_EXCITATION_FIELDS}, got {v.shape[0]}")
        return cls(*[float(x) for x in v])

    @staticmethod
    def pack(sources: Sequence[ExternalExcitation]) -> np.ndarray:
        """Concatenate several sources into one ``external_excitation`` port value."""
        return np.concatenate([s.to_vector() for s in sources]) if sources else np.zeros(0)


# ----------------------------------------------------------------------------- random numbers

_M64 = (1 << 64) - 1
#: resonator states below this (full scale before output_gain: -180 dB, -160 dB after the
#: default gain) are set to exactly zero: a rung-out bank returns to exact silence and is free
_FLUSH = 1e-9
_NOISE_TABLE_LEN = 1 << 17


def _splitmix(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def _hash(seed: int, block: int, stream: int) -> int:
    """Counter-based random 64-bit integer for (seed, block counter, stream)."""
    return _splitmix((((seed * 0x100000001B3) ^ block) * 0x9E3779B97F4A7C15 ^ stream) & _M64)


# ----------------------------------------------------------------------------- modal bank

#: contact times from this long [s] up (soft materials: rubber, sponge, fabric, plush; >= 44
#: samples) spread impulses and force steps over the half-sine force pulse itself, so a soft
#: contact's sound rises over ~tau / 2; shorter pulses (hard materials, <= 7 samples) are a
#: delta weighted by the pulse-spectrum envelope S, which is the same to within ~0.15 ms.
PULSE_MIN_CONTACT_TIME = 1e-3


def contact_pulse(contact_time_s: float, sample_rate: float) -> np.ndarray:
    """Unit-area samples of a half-sine force pulse lasting ``contact_time_s``.

    ``p[j]`` is the integral of ``(pi / (2 tau)) sin(pi t / tau)`` over sample j's interval
    ``[j, j + 1) / fs``, j = 0..ceil(tau fs) - 1, so ``sum(p) = 1`` exactly and a force
    ``J * p`` delivers the impulse J.
    """
    x = float(contact_time_s) * float(sample_rate)  # pulse length in samples
    if not x > 0.0:
        raise ValueError(f"contact_time_s * sample_rate must be > 0, got {x!r}")
    edges = np.minimum(np.arange(math.ceil(x) + 1, dtype=float), x)
    c = np.cos(np.pi * edges / x)
    return 0.5 * (c[:-1] - c[1:])


class ModalBank:
    """Constant tables of the resonator bank for a list of materials at one block size.

    Mode ``k`` is ``z[n] = p_k z[n-1] + u_k[n]`` with ``p_k = exp((-pi eta_k f_k + 2 pi i f_k)
    / fs)`` and output ``y[n] = sum_k Im(z_k[n])`` (the gains are applied at the input), so an
    impulse ``J`` at sample ``n0`` rings exactly as ``a_k J exp(-d_k t) sin(2 pi f_k t)``,
    ``t = (n - n0) / fs``. Modes at or above 0.45 fs are dropped (they would alias).

    Excitation kinds (per-mode input weights; ``S`` = ``impulse_spectrum_envelope``):

    * ``"imp"``: an impulse J [N s] (collision momentum), weight ``a_k S(f_k tau)``;
    * ``"step"``: a step dF [N] of the contact force, rising over ~tau: its ringing part equals
      an impulse dF / (2 pi f_k), weight ``a_k S(f_k tau) / (2 pi f_k)`` (a piezo is AC
      coupled: the static deflection is not sound);
    * ``"scr"``: dense force noise [N s per sample] (scraping), weight ``a_k``;
    * ``"pulse_imp"`` / ``"pulse_step"``: weights ``a_k`` / ``a_k / (2 pi f_k)`` without
      ``S``, for inputs already shaped by the contact pulse (``pulse_input``): the pulse's own
      spectrum does the low-pass that ``S`` approximates, and its duration the slow rise.

    ``pulses[m]`` is the material's ``contact_pulse`` if its contact time is at least
    ``PULSE_MIN_CONTACT_TIME``, else None (its events are deltas of kind imp/step).

    ``step`` advances one block; it is a pure function of its arguments.
    """

    KINDS = ("imp", "step", "scr", "pulse_imp", "pulse_step")

    def __init__(self, materials: Sequence[AcousticMaterial], sample_rate: float,
                 block_size: int):
        self.materials = list(materials)
        self.sample_rate = float(sample_rate)
        N = self.block_size = int(block_size)
        ts = 1.0 / self.sample_rate
        freqs, etas, slices = [], [], []
        w = {k: [] for k in self.KINDS}
        for mat in self.materials:
            start = len(freqs)
            for f, eta, a in zip(mat.frequencies_hz, mat.loss_factors, mat.gains, strict=True):
                if f >= 0.45 * self.sample_rate:
                    continue
                shaped = a * impulse_spectrum_envelope(f, mat.contact_time_s)
                freqs.append(f)
                etas.append(eta)
                w["imp"].append(shaped)
                w["step"].append(shaped / (2.0 * np.pi * f))
                w["scr"].append(a)
                w["pulse_imp"].append(a)
                w["pulse_step"].append(a / (2.0 * np.pi * f))
            slices.append(slice(start, len(freqs)))
        self.slices = slices
        self.pulses = [contact_pulse(m.contact_time_s, self.sample_rate)
                       if m.contact_time_s >= PULSE_MIN_CONTACT_TIME else None
                       for m in self.materials]
        self.num_modes = K = len(freqs)
        f = np.array(freqs, dtype=float)
        eta = np.array(etas, dtype=float)
        self.frequencies = f
        self.decay_rates = np.pi * eta * f  # d_k [1/s]
        self.p = np.exp((-self.decay_rates + 2j * np.pi * f) * ts)  # (K,)
        n = np.arange(N + 1)
        powers = self.p[None, :] ** n[:, None] if K else np.zeros((N + 1, 0), complex)
        self.pN = powers[N].copy()  # p^N
        self.P_re = np.ascontiguousarray(powers[1:].real)  # (N, K): p^(n+1)
        self.P_im = np.ascontiguousarray(powers[1:].imag)
        self.Q = np.ascontiguousarray(powers[N - 1 :: -1][:N].T)  # (K, N): p^(N-1-m)
        # real and imaginary parts for the matrix-vector products (real BLAS; complex gemv
        # can switch to multithreading at this size and then stall on a busy machine)
        self.Q_re = np.ascontiguousarray(self.Q.real)
        self.Q_im = np.ascontiguousarray(self.Q.imag)
        self.w = {k: np.array(v, dtype=float) for k, v in w.items()}
        imag = powers[:N].imag  # (N, K): Im(p^j), j = 0..N-1
        self.nfft = 1 << int(math.ceil(math.log2(2 * N - 1))) if N > 1 else 2
        self.kernels = {}  # (material index, kind) -> (N,) time kernel
        self.kernel_fft = {}
        for m, s in enumerate(slices):
            for kind in self.KINDS:
                h = imag[:, s] @ self.w[kind][s] if s.stop > s.start else np.zeros(N)
                self.kernels[(m, kind)] = h
                self.kernel_fft[(m, kind)] = np.fft.rfft(h, self.nfft)
        self._noise_response = {}

    def pulse_input(self, m: int, events: Sequence[tuple[int, float]],
                    pending: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample input of this block for events spread over material m's contact pulse.

        Args:
            m: material index (``pulses[m]`` must not be None).
            events: [(sample offset n0, value), ...]: a pulse ``value * pulses[m]`` starts at
                each n0 (value J [N s] for "pulse_imp", dF [N] for "pulse_step").
            pending: the tail of earlier pulses running into this block (len(pulse) - 1
                samples, aligned at sample 0), or None.
        Returns:
            (u (N,) the input of this block (a dense input), new pending tail).
        """
        p = self.pulses[m]
        L, N = len(p), self.block_size
        u = np.zeros(N + L - 1)
        if pending is not None:
            u[: L - 1] += pending
        for n0, value in events:
            u[n0 : n0 + L] += value * p
        return u[:N], u[N:]

    def noise_response(self, m: int, kind: str = "scr") -> tuple[np.ndarray, np.ndarray]:
        """(Y0, Y1): zero-state block responses of material m to each noise-table segment.

        ``Y0[j]`` is the output over the block of the input ``seg_j`` (``Y1[j]``: of
        ``ramp * seg_j``) through the modes of (m, kind); computed once per material on first
        use (one batched FFT convolution), so a scraping contact then costs two scaled vector
        additions per block instead of spectra and an inverse FFT.
        """
        key = (m, kind)
        out = self._noise_response.get(key)
        if out is None:
            N, nfft = self.block_size, self.nfft
            f0, f1 = self.noise_fft
            k = self.kernel_fft[key]
            out = (np.ascontiguousarray(np.fft.irfft(f0 * k, nfft)[:, :N]),
                   np.ascontiguousarray(np.fft.irfft(f1 * k, nfft)[:, :N]))
            for a in out:
                a.setflags(write=False)
            self._noise_response[key] = out
        return out

    def set_noise_table(self, table: np.ndarray) -> None:
        """Pre-transform the block-aligned segments of a noise table for ``noise`` inputs.

        Segment j is ``table[j N : (j + 1) N]``; its spectrum and its projection on the mode
        states (and those of ``ramp * segment``, ramp = (n + 1) / N) are stored, so a scraping
        channel costs no FFT and no matrix product per block (``noise_response``).
        """
        N, nfft = self.block_size, self.nfft
        segs = np.asarray(table, dtype=float)[: (len(table) // N) * N].reshape(-1, N)
        ramp = np.arange(1, N + 1) / N
        self.noise_segments = segs
        self.noise_fft = (np.fft.rfft(segs, nfft), np.fft.rfft(segs * ramp, nfft))
        self.noise_proj = (segs @ self.Q.T, (segs * ramp) @ self.Q.T)  # (S, K) complex
        self._noise_response = {}

    def step(self, z: np.ndarray, events: Mapping[tuple[int, str], list[tuple[int, float]]],
             dense: Mapping[tuple[int, str], np.ndarray],
             noise: Mapping[tuple[int, str], list[tuple[int, float, float]]] | None = None,
             ) -> tuple[np.ndarray, np.ndarray]:
        """One block: returns (y (N,), new state z (K,) complex).

        Args:
            z: complex mode states at the end of the previous block.
            events: {(material index, kind): [(sample offset n0, value), ...]}, value J [N s]
                for "imp", dF [N] for "step".
            dense: {(material index, kind): (N,) per-sample input}, e.g. force * (1 / fs), or
                a ``pulse_input`` for the kinds "pulse_imp" / "pulse_step".
            noise: {(material index, kind): [(segment j, c0, c1), ...]}: the input
                ``c0 * seg_j + c1 * ramp * seg_j`` (needs ``set_noise_table``).
        """
        N, nfft = self.block_size, self.nfft
        if z.any():  # free ringing of the previous state, then advance it by one block
            y = self.P_im @ z.real
            y += self.P_re @ z.imag
            z = z * self.pN
        else:
            y = np.zeros(N)
            z = z.copy()
        if dense:
            spec = None  # accumulated output spectrum of the dense inputs
            for (m, kind), u in dense.items():
                term = np.fft.rfft(u, nfft) * self.kernel_fft[(m, kind)]
                spec = term if spec is None else spec + term
                s = self.slices[m]
                z[s] += self.w[kind][s] * ((self.Q_re[s] @ u) + 1j * (self.Q_im[s] @ u))
            y += np.fft.irfft(spec, nfft)[:N]
        if noise:
            q0, q1 = self.noise_proj
            for (m, kind), items in noise.items():
                s = self.slices[m]
                if s.stop == s.start:
                    continue
                Y0, Y1 = self.noise_response(m, kind)
                u_q = 0.0
                for j, c0, c1 in items:
                    y += c0 * Y0[j]
                    u_q = u_q + c0 * q0[j, s]
                    if c1:
                        y += c1 * Y1[j]
                        u_q = u_q + c1 * q1[j, s]
                z[s] += self.w[kind][s] * u_q
        for (m, kind), evs in events.items():
            s = self.slices[m]
            if s.stop == s.start:
                continue
            h = self.kernels[(m, kind)]
            w = self.w[kind][s]
            Qs = self.Q[s]
            for n0, value in evs:
                y[n0:] += value * h[: N - n0]
                z[s] += (w * value) * Qs[:, n0]
        if z.size:  # rung out: exact silence from here on
            a = np.abs(z)
            if a.max() < _FLUSH:
                z[:] = 0.0
        return y, z


# ----------------------------------------------------------------------------- the system

_SLOT_FIELDS = 6  # key_lo, key_hi, F_prev [N], scrape amplitude [N], material index, gain
_EXT = len(EXTERNAL_EXCITATION_FIELDS)
#: scraping force-noise amplitude [N] (gain applied) below which scraping is skipped: with
#: the default gains its sound would be < -120 dB re full scale
_MIN_SCRAPE = 1e-5


class AudioHistory:
    """Immutable record of the older blocks (abstract state of the microphone).

    ``blocks`` is a tuple of read-only (N,) arrays, oldest first; ``filed`` the number of
    blocks filed so far. Being immutable it is shared, not copied, when Drake clones the state
    (``__deepcopy__`` returns self): filing costs O(blocks filed) instead of copying a 4 s
    discrete-state ring buffer (~0.1 ms) twice per update.
    """

    __slots__ = ("blocks", "filed")

    def __init__(self, blocks: tuple, filed: int = 0):
        self.blocks = blocks
        self.filed = filed

    @staticmethod
    def empty(num_blocks: int, block_size: int) -> AudioHistory:
        zero = np.zeros(block_size)
        zero.setflags(write=False)
        return AudioHistory((zero,) * num_blocks, 0)

    def appended(self, new_blocks: Sequence[np.ndarray]) -> AudioHistory:
        frozen = []
        for b in new_blocks:
            b = np.array(b, dtype=float)
            b.setflags(write=False)
            frozen.append(b)
        keep = len(self.blocks)
        return AudioHistory((self.blocks + tuple(frozen))[len(frozen):][:keep] if keep else (),
                            self.filed + len(frozen))

    def __deepcopy__(self, memo):
        return self

    def __copy__(self):
        return self


_ZERO3 = (0.0, 0.0, 0.0)
_ZERO6 = (0.0,) * 6


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _point_velocity(w, v, r):
    """v_WBq = v_WBo + w_WB x p_BoBq (all tuples)."""
    return (v[0] + w[1] * r[2] - w[2] * r[1], v[1] + w[2] * r[0] - w[0] * r[2],
            v[2] + w[0] * r[1] - w[1] * r[0])


class ContactMicrophone(LeafSystem):
    """Piezo contact microphone on one body of a MultibodyPlant (see the module docstring).

    Input ports:
        contact_results: the plant's ContactResults (abstract).
        body_spatial_velocities: the plant's list of V_WB (abstract).
        body_poses: the plant's list of X_WB (abstract).
        external_excitation: vector of ``8 * num_external_sources`` values, the fields of
            ``ExternalExcitation`` per source (only when num_external_sources > 0; may be left
            unconnected: then no external sound).

    Output ports:
        audio: the block synthesised at the last update, N = sample_rate * update_period
            samples (vector, full scale +-1).
        audio_buffer: the last ``buffer_size`` samples in time order, newest last (vector);
            zeros before the first sample.
        sample_count: number of samples synthesised so far (vector of size 1); the newest
            sample of ``audio_buffer`` / ``audio`` has index sample_count - 1 (t = index / fs).

    State (Context): discrete groups ``modes`` (resonator, external-resonator and high-pass
    states), ``contacts`` (per tracked contact: geometry pair, previous normal force, previous
    scrape amplitude, material, gain), ``velocities`` (V_WB of bodies with geometry at the last
    update), ``count`` (blocks synthesised), ``recent`` (a ring of the last 10 blocks);
    abstract ``history`` (AudioHistory: the older blocks). A periodic discrete update
    (``update_period``, offset 0) synthesises into ``recent``; a periodic unrestricted update
    every 5 blocks files the blocks not yet filed into the history. Initialization events reset
    everything; the contacts present in the first block (t = 0) are adopted as the initial
    condition and make no onset sound.
    Per-context random seed: numeric parameter 0 (``set_seed``).

    Construct with ``AddContactMicrophone`` or directly:
    ``ContactMicrophone(plant, scene_graph, body, config, material_lookup)``.
    """

    def __init__(self, plant, scene_graph, body, config: ContactMicrophoneConfig | None = None,
                 material_lookup: MaterialLookup | Mapping[str, str] | None = None,
                 extra_bodies: Sequence = ()):
        super().__init__()
        from pydrake.geometry import Role  # noqa: PLC0415

        config = ContactMicrophoneConfig() if config is None else config
        if not isinstance(config, ContactMicrophoneConfig):
            raise ValueError(f"config must be a ContactMicrophoneConfig, got "
                             f"{type(config).__name__}")
        config.validate()
        if not plant.is_finalized():
            raise ValueError("ContactMicrophone needs a finalized MultibodyPlant")
        inspector = (scene_graph.model_inspector() if hasattr(scene_graph, "model_inspector")
                     else scene_graph)
        if not isinstance(material_lookup, MaterialLookup):
            material_lookup = MaterialLookup(plant, inspector, material_lookup)
        self._config = config
        self._lookup = material_lookup
        self._body_index = int(body.index())
        self._N = N = config.block_size
        self._B = config.buffer_size
        self._num_blocks = -(-self._B // N)
        # Blocks are filed into the history every S updates; the discrete ring holds 2 S, so a
        # filing event that floating-point rounding puts just after (not before) the update at
        # the same nominal time loses nothing.
        self._S = min(5, self._num_blocks)
        self._R = 2 * self._S
        self._fs = float(config.sample_rate)

        # --- bodies: the microphone's weld group, masses, bodies that own geometry
        self._group = self._weld_group(plant, body, config.follow_world_welds)
        for extra in extra_bodies:
            self._group |= self._weld_group(plant, extra, config.follow_world_welds)
        nb = plant.num_bodies()
        inv_mass = [0.0] * nb
        world = plant.world_body().index()
        for b in range(nb):
            bi = plant.get_body(_bidx(b))
            welded = plant.GetBodiesWeldedTo(bi)
            if bi.index() == world or any(w.index() == world for w in welded):
                inv_mass[b] = 0.0  # anchored: infinite mass
            else:
                total = sum(float(w.default_mass()) for w in welded)
                inv_mass[b] = 1.0 / total if total > 0 else math.inf
        self._inv_mass = inv_mass

        # --- geometries: stable small indices, bodies, materials
        all_ids = {g.get_value(): g for g in inspector.GetAllGeometryIds(Role.kProximity)}
        used_names: list[str] = []
        self._geom = {}  # gid value -> (stable index, body index, material index)
        for i, gv in enumerate(sorted(all_ids)):
            frame_body = plant.GetBodyFromFrameId(inspector.GetFrameId(all_ids[gv]))
            if frame_body is None:
                continue
            mname = material_lookup.material_name(gv)
            if mname not in used_names:
                used_names.append(mname)
            self._geom[gv] = (i, int(frame_body.index()), used_names.index(mname))
        ext = config.external_material
        if ext is None:
            own = [used_names[m] for (_, b, m) in self._geom.values() if b in self._group]
            ext = (max(sorted(set(own)), key=own.count) if own else material_lookup.default
                   ) or "pla"
        table = material_lookup.table
        get_material(ext, table)  # validates the name
        if ext not in used_names:
            used_names.append(ext)
        self._ext_material = used_names.index(ext)
        self._material_names = used_names
        self._materials = [table[n] for n in used_names]
        self._rough = [m.roughness_s_per_m for m in self._materials]
        self._softness = [(m.contact_time_s, m.mean_loss_factor) for m in self._materials]
        self._bank = ModalBank(self._materials, self._fs, N)
        self._hp = None
        if config.highpass_hz > 0:
            R = math.exp(-2.0 * math.pi * config.highpass_hz / self._fs)
            m = np.arange(N)
            self._hp = (R ** (m + 1.0), R ** (-m.astype(float)))  # R^(n+1), R^(-m)
        # bodies that own proximity geometry and can move (anchored ones have V_WB = 0)
        self._anchored = {b for b in range(nb) if inv_mass[b] == 0.0}
        self._sound_bodies = sorted({b for (_, b, _) in self._geom.values()} - self._anchored)
        self._sound_row = {b: r for r, b in enumerate(self._sound_bodies)}
        self._other_gain = 10.0 ** (config.other_contact_gain_db / 20.0)
        self._hop_gain = 10.0 ** (config.transmission_gain_db / 20.0)
        self._ramp = np.arange(1, N + 1) / N
        self._ramp.setflags(write=False)
        rng = np.random.default_rng(config.seed)
        noise = rng.standard_normal(_NOISE_TABLE_LEN)
        noise /= noise.std()
        noise.setflags(write=False)
        self._noise = noise
        self._bank.set_noise_table(noise)
        self._num_segments = self._bank.noise_segments.shape[0]

        # --- ports
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", plant.get_contact_results_output_port().Allocate())
        self._vel_port = self.DeclareAbstractInputPort(
            "body_spatial_velocities",
            plant.get_body_spatial_velocities_output_port().Allocate())
        self._pose_port = self.DeclareAbstractInputPort(
            "body_poses", plant.get_body_poses_output_port().Allocate())
        self._n_ext = config.num_external_sources
        self._ext_port = (self.DeclareVectorInputPort("external_excitation",
                                                      _EXT * self._n_ext)
                          if self._n_ext else None)

        # --- state
        K = self._bank.num_modes
        # modes (re, im), external resonators (re, im), high-pass (x_prev, y_prev)
        self._s_modes = self.DeclareDiscreteState(2 * K + 2 * self._n_ext + 2)
        self._s_slots = self.DeclareDiscreteState(_SLOT_FIELDS * config.max_contacts)
        self._s_vprev = self.DeclareDiscreteState(6 * len(self._sound_bodies))
        self._s_count = self.DeclareDiscreteState(1)  # blocks synthesised
        self._s_recent = self.DeclareDiscreteState(self._R * N)  # block k in slot k mod 2S
        self._s_hist = self.DeclareAbstractState(
            AbstractValue.Make(AudioHistory.empty(self._num_blocks, N)))
        self._p_seed = self.DeclareNumericParameter(BasicVector([float(config.seed)]))
        # Synthesis is a discrete update: at t_k it runs after unrestricted updates, i.e. after
        # a MultibodyPlant with sampled output ports has stepped, and so hears the contacts of
        # the physics step that starts at t_k (as it does with unsampled ports). Filing into
        # the history is an unrestricted update (abstract state) every S blocks; at t_k it runs
        # first and files blocks k-S..k-1; the outputs join history + recent blocks.
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._reset_history)
        self.DeclarePeriodicDiscreteUpdateEvent(config.update_period, 0.0, self._update)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._S * config.update_period, 0.0,
                                                    self._file_blocks)

        deps = {self.all_state_ticket()}
        self.DeclareVectorOutputPort("audio", N, self._calc_audio, prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("audio_buffer", self._B, self._calc_buffer,
                                     prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("sample_count", 1, self._calc_count,
                                     prerequisites_of_calc=deps)

    # ------------------------------------------------------------------ public helpers
    @property
    def config(self) -> ContactMicrophoneConfig:
        return self._config

    @property
    def material_lookup(self) -> MaterialLookup:
        return self._lookup

    @property
    def material_names(self) -> list[str]:
        """Materials in this microphone's modal bank (those the plant's geometries use)."""
        return list(self._material_names)

    @property
    def modal_bank(self) -> ModalBank:
        return self._bank

    @property
    def heard_bodies(self) -> list[int]:
        """Body indices heard at full strength (the microphone body's weld group)."""
        return sorted(self._group)

    def set_seed(self, context, seed: int) -> None:
        """Per-context random seed (noise floor, scraping noise, jitter, external sources)."""
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        context.get_mutable_numeric_parameter(self._p_seed).SetAtIndex(0, float(seed))

    def get_audio_output_port(self):
        return self.GetOutputPort("audio")

    def get_audio_buffer_output_port(self):
        return self.GetOutputPort("audio_buffer")

    def get_sample_count_output_port(self):
        return self.GetOutputPort("sample_count")

    def _recent(self, context, hist) -> list[np.ndarray]:
        """Blocks synthesised since the last filing, oldest first."""
        count = int(context.get_discrete_state(self._s_count).GetAtIndex(0))
        ring = context.get_discrete_state(self._s_recent).value()
        N, R = self._N, self._R
        return [ring[(k % R) * N : (k % R + 1) * N] for k in range(hist.filed, count)]

    def blocks(self, context) -> tuple:
        """The ring buffer as a tuple of (N,) blocks, oldest first, newest last."""
        hist = context.get_abstract_state(self._s_hist).get_value()
        return (hist.blocks + tuple(self._recent(context, hist)))[-self._num_blocks :]

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _weld_group(plant, body, follow_world: bool) -> set[int]:
        """Indices of bodies rigidly welded to ``body`` (not through the world unless asked)."""
        world = int(plant.world_body().index())
        adj: dict[int, set[int]] = {}
        for ji in plant.GetJointIndices():
            j = plant.get_joint(ji)
            if j.type_name() != "weld":
                continue
            a, c = int(j.parent_body().index()), int(j.child_body().index())
            adj.setdefault(a, set()).add(c)
            adj.setdefault(c, set()).add(a)
        start = int(body.index())
        group, todo = {start}, [start]
        while todo:
            b = todo.pop()
            for nb in adj.get(b, ()):
                if nb == world and not follow_world:
                    continue
                if nb not in group:
                    group.add(nb)
                    todo.append(nb)
        return group

    # ------------------------------------------------------------------ contact gathering
    def _contacts(self, context):
        """[(geom A, geom B, c_W, n_W or None, F_A_W)] from the current contact results.

        ``n_W`` is the unit normal along the normal force on A (None: to be estimated);
        ``F_A_W`` is the net contact force on A's body. All vectors as tuples.
        """
        results = self._contact_port.Eval(context)
        out = []
        geom = self._geom
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surf = info.contact_surface()
            ga, gb = geom.get(surf.id_M().get_value()), geom.get(surf.id_N().get_value())
            if ga is None or gb is None:
                continue
            out.append((ga, gb, surf.centroid().tolist(), None,
                        info.F_Ac_W().get_coeffs().tolist()[3:]))
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pp = info.point_pair()
            ga, gb = geom.get(pp.id_A.get_value()), geom.get(pp.id_B.get_value())
            if ga is None or gb is None:
                continue
            # contact_force is on B; the force on A is its negative; nhat_BA_W points B -> A.
            f = info.contact_force().tolist()
            out.append((ga, gb, info.contact_point().tolist(),
                        np.asarray(pp.nhat_BA_W).tolist(), (-f[0], -f[1], -f[2])))
        return out

    def _dominant(self, ma: int, mb: int, a_in_group: bool) -> int:
        """The softer material sounds (longer contact time, then higher loss factor)."""
        sa, sb = self._softness[ma], self._softness[mb]
        if sa == sb:
            return ma if a_in_group else mb
        return ma if sa > sb else mb

    def _distances(self, bodies_in_contact: list[tuple[int, int]]) -> dict[int, int]:
        """Hop distance (<= transmission_hops) from the microphone group via touching bodies."""
        dist = dict.fromkeys(self._group, 0)
        hops = self._config.transmission_hops
        if hops <= 0:
            return dist
        adj: dict[int, set[int]] = {}
        for a, b in bodies_in_contact:
            adj.setdefault(a, set()).add(b)
            adj.setdefault(b, set()).add(a)
        frontier = list(self._group)
        for d in range(1, hops + 1):
            nxt = []
            for b in frontier:
                for nb in adj.get(b, ()):
                    if nb not in dist:
                        dist[nb] = d
                        nxt.append(nb)
            frontier = nxt
        return dist

    def _evaluate_contacts(self, context, vprev, V, known=()):
        """{key: (F_n, scrape, material, gain, dv_n, m_eff)} for the current contacts.

        key: the sorted pair of stable geometry indices; F_n normal force [N]; scrape the
        scraping force-noise amplitude [N] (gain applied); dv_n the normal approach speed lost
        since the previous update [m/s] (0 without ``vprev`` or for keys in ``known``, the
        contacts already tracked); m_eff the reduced mass [kg].
        """
        raw = self._contacts(context)
        if not raw:
            return {}
        X = self._pose_port.Eval(context)
        anchored = self._anchored
        slip_thr = self._config.slip_threshold
        pairs = [(ga[1], gb[1]) for ga, gb, *_ in raw]
        dist = self._distances(pairs)
        hops = self._config.transmission_hops
        rows = {}
        for (ga, gb, c, n, F), (ba, bb) in zip(raw, pairs, strict=True):
            fmag = math.sqrt(_dot(F, F))
            if fmag <= 0.0:
                continue
            ra = rb = _ZERO3
            va = vb = _ZERO3
            if ba not in anchored:
                ra = _sub(c, X[ba].translation().tolist())
                Va = V[ba].get_coeffs().tolist()  # [w; v]
                va = _point_velocity(Va[:3], Va[3:], ra)
            if bb not in anchored:
                rb = _sub(c, X[bb].translation().tolist())
                Vb = V[bb].get_coeffs().tolist()
                vb = _point_velocity(Vb[:3], Vb[3:], rb)
            v_rel = _sub(va, vb)
            if n is None:  # hydroelastic: normal along the force, corrected for friction
                n = (F[0] / fmag, F[1] / fmag, F[2] / fmag)
                vn = _dot(v_rel, n)
                vt = (v_rel[0] - vn * n[0], v_rel[1] - vn * n[1], v_rel[2] - vn * n[2])
                vtn = math.sqrt(_dot(vt, vt))
                if vtn > 1e-9:  # friction is along the slip: remove it from the force
                    fs = _dot(F, vt) / vtn
                    fn_vec = (F[0] - fs * vt[0] / vtn, F[1] - fs * vt[1] / vtn,
                              F[2] - fs * vt[2] / vtn)
                    nn = math.sqrt(_dot(fn_vec, fn_vec))
                    if nn > 0:
                        n = (fn_vec[0] / nn, fn_vec[1] / nn, fn_vec[2] / nn)
            Fn = _dot(F, n)
            if Fn <= 0.0:
                continue
            vn = _dot(v_rel, n)
            slip = max(0.0, math.sqrt(max(0.0, _dot(v_rel, v_rel) - vn * vn)) - slip_thr)
            key = (ga[0], gb[0]) if ga[0] < gb[0] else (gb[0], ga[0])
            dv = 0.0
            if vprev is not None and key not in known:  # onsets only
                ia, ib = self._sound_row.get(ba), self._sound_row.get(bb)
                pa = vprev[6 * ia : 6 * ia + 6] if ia is not None else _ZERO6
                pb = vprev[6 * ib : 6 * ib + 6] if ib is not None else _ZERO6
                v_prev = _sub(_point_velocity(pa[:3], pa[3:], ra),
                              _point_velocity(pb[:3], pb[3:], rb))
                dv = max(0.0, vn - _dot(v_prev, n))  # approach speed -v.n lost
            inv = self._inv_mass[ba] + self._inv_mass[bb]
            m_eff = 1.0 / inv if inv > 0 else 0.0
            mat = self._dominant(ga[2], gb[2], ba in self._group)
            d = min(dist.get(ba, 1 << 30), dist.get(bb, 1 << 30))
            gain = (1.0 if d == 0 else self._hop_gain**d if d <= hops else self._other_gain)
            rows[key] = (Fn, gain * self._rough[mat] * Fn * slip, mat, gain, dv, m_eff)
        return rows

    def _read_velocities(self, V) -> list[float]:
        out: list[float] = []
        for b in self._sound_bodies:
            out.extend(V[b].get_coeffs().tolist())  # [w; v]
        return out

    def _write_slots(self, slots, rows):
        cap = self._config.max_contacts
        items = sorted(rows.items(), key=lambda kv: -kv[1][0])[:cap] if len(rows) > cap \
            else rows.items()
        slots[:] = -1.0
        for i, ((k0, k1), r) in enumerate(items):
            slots[_SLOT_FIELDS * i : _SLOT_FIELDS * (i + 1)] = (k0, k1, r[0], r[1], r[2], r[3])

    # ------------------------------------------------------------------ events
    def _initialize(self, context, discrete_state):
        """Reset the discrete state (the contacts of the first block are adopted silently)."""
        for i in (self._s_modes, self._s_count, self._s_recent):
            discrete_state.get_mutable_vector(i).get_mutable_value()[:] = 0.0
        discrete_state.get_mutable_vector(self._s_slots).get_mutable_value()[:] = -1.0
        V = self._vel_port.Eval(context)
        if self._sound_bodies:
            discrete_state.get_mutable_vector(self._s_vprev).get_mutable_value()[:] = \
                self._read_velocities(V)

    def _reset_history(self, context, state):
        state.get_mutable_abstract_state(self._s_hist).set_value(
            AudioHistory.empty(self._num_blocks, self._N))

    def _file_blocks(self, context, state):
        """Move the blocks synthesised since the last filing into the history."""
        hist = context.get_abstract_state(self._s_hist).get_value()
        recent = self._recent(context, hist)
        if recent:
            state.get_mutable_abstract_state(self._s_hist).set_value(hist.appended(recent))

    def _update(self, context, discrete_state):
        cfg = self._config
        N, bank = self._N, self._bank
        seed = int(context.get_numeric_parameter(self._p_seed).GetAtIndex(0))
        count = discrete_state.get_mutable_vector(self._s_count).get_mutable_value()
        block = int(count[0])
        slots = discrete_state.get_mutable_vector(self._s_slots).get_mutable_value()
        vstate = discrete_state.get_mutable_vector(self._s_vprev).get_mutable_value()
        modes = discrete_state.get_mutable_vector(self._s_modes).get_mutable_value()
        K = bank.num_modes
        ts = 1.0 / self._fs

        prev = {}
        if slots[0] >= 0:
            sl = slots.tolist()
            for j in range(0, len(sl), _SLOT_FIELDS):
                if sl[j] < 0:
                    break
                prev[(int(sl[j]), int(sl[j + 1]))] = (sl[j + 2], sl[j + 3], int(sl[j + 4]),
                                                      sl[j + 5])
        vprev = vstate.tolist()
        V = self._vel_port.Eval(context) if self._sound_bodies else None
        rows = self._evaluate_contacts(context, vprev, V, prev)
        if block == 0:
            # Contacts present in the first block are the initial condition, not onsets. (With
            # the plant's sampled output ports, the default, contact results only exist after
            # its first step, so the initialization event cannot see them.)
            prev = {k: (r[0], r[1], r[2], r[3]) for k, r in rows.items()}

        events: dict[tuple[int, str], list[tuple[int, float]]] = {}
        dense: dict[tuple[int, str], np.ndarray] = {}
        thr = cfg.force_change_threshold
        release = cfg.release_gain

        noise: dict[tuple[int, str], list[tuple[int, float, float]]] = {}
        n_seg = self._num_segments

        def add_scrape(mat, s0, s1, stream):
            """Force noise of std ramping s0 -> s1 [N] over the block (a noise-table segment)."""
            if s0 < _MIN_SCRAPE and s1 < _MIN_SCRAPE:
                return
            j = _hash(seed, block, stream) % n_seg
            noise.setdefault((mat, "scr"), []).append((j, s0 * ts, (s1 - s0) * ts))

        for key, (Fn, scrape, mat, gain, dv, m_eff) in rows.items():
            stream = (key[0] << 20) ^ key[1]
            old = prev.pop(key, None)
            if old is None:  # onset at the start of the block: collision + load step
                if m_eff * dv > 0:
                    events.setdefault((mat, "imp"), []).append((0, gain * m_eff * dv))
                events.setdefault((mat, "step"), []).append((0, gain * Fn))
                add_scrape(mat, 0.0, scrape, stream)
            else:
                dF = Fn - old[0]
                if gain * abs(dF) > thr and (dF > 0 or release > 0):
                    n0 = _hash(seed, block, stream ^ 0x5A5A5A5A) % N
                    events.setdefault((mat, "step"), []).append(
                        (n0, gain * dF * (1.0 if dF > 0 else release)))
                add_scrape(mat, old[1] if old[2] == mat else 0.0, scrape, stream)
        for key, (F_old, s_old, mat, gain) in prev.items():  # contacts that ended
            stream = (key[0] << 20) ^ key[1]
            if release > 0 and gain * F_old > thr:
                n0 = _hash(seed, block, stream ^ 0x5A5A5A5A) % N
                events.setdefault((mat, "step"), []).append((n0, -release * gain * F_old))
            add_scrape(mat, s_old, 0.0, stream)

        ext_y = None
        if self._ext_port is not None and self._ext_port.HasValue(context):
            ev = self._ext_port.Eval(context)
            if ev.any():
                ext_y = self._external(ev, modes[2 * K : 2 * K + 2 * self._n_ext], seed, block,
                                       dense)

        if events or noise or dense or ext_y is not None or modes.any():
            z = modes[:K] + 1j * modes[K : 2 * K]
            y, z = bank.step(z, events, dense, noise)
            modes[:K] = z.real
            modes[K : 2 * K] = z.imag
            if ext_y is not None:
                y += ext_y
            if self._hp is not None:
                y = self._highpass(y, modes[len(modes) - 2 :])
            if cfg.output_gain != 1.0:
                y *= cfg.output_gain
        else:  # silence: nothing excites or rings
            y = np.zeros(N)
        if cfg.noise_floor > 0:
            off = _hash(seed, block, 0xF1002) % (_NOISE_TABLE_LEN - N)
            y += cfg.noise_floor * self._noise[off : off + N]
        if cfg.clip_level is not None:
            np.clip(y, -cfg.clip_level, cfg.clip_level, out=y)

        slot = (block % self._R) * N
        discrete_state.get_mutable_vector(self._s_recent).get_mutable_value()[slot : slot + N] = y
        count[0] = block + 1
        self._write_slots(slots, rows)
        if self._sound_bodies:
            vstate[:] = self._read_velocities(V)

    def _highpass(self, x, hp_state):
        """First-order high-pass y[n] = R (y[n-1] + x[n] - x[n-1]), exact over the block.

        y[n] = R^(n+1) (y_prev + sum_{m<=n} R^(-m) d[m]), d = diff(x); R^(-N) is small (e^(2 pi
        f_c T), 3.5 for 20 Hz and 10 ms) so the cumulative sum loses no precision.
        """
        x_prev, y_prev = hp_state[0], hp_state[1]
        if not (x_prev or y_prev or x.any()):
            return x
        r_pos, r_neg = self._hp
        d = np.empty_like(x)
        d[0] = x[0] - x_prev
        np.subtract(x[1:], x[:-1], out=d[1:])
        d *= r_neg
        y = np.cumsum(d)
        if y_prev:
            y += y_prev
        y *= r_pos
        hp_state[0] = x[-1]
        hp_state[1] = y[-1] if (x[-1] or abs(y[-1]) >= _FLUSH) else 0.0
        return y

    def _external(self, ev, res_state, seed, block, dense):
        """Add external sources' excitation; advance their resonators; return their output."""
        N, ts = self._N, 1.0 / self._fs
        T = self._config.update_period
        mat = self._ext_material
        y = None
        n = np.arange(N + 1)
        for src in range(self._n_ext):
            (rate, mean, spread, body_gain, f_res, eta_res, g_res, noise_f) = (
                float(x) for x in ev[_EXT * src : _EXT * (src + 1)])
            u = np.zeros(N)  # impulses [N s] per sample
            if rate > 0 and mean > 0:
                rng = np.random.default_rng((seed, block, 7919 + src))
                count = rng.poisson(rate * T)
                if count:
                    pos = rng.integers(0, N, count)
                    mag = mean * np.maximum(0.0, 1.0 + max(spread, 0.0)
                                            * rng.standard_normal(count))
                    u += np.bincount(pos, weights=mag, minlength=N)
            if body_gain > 0 and u.any():
                key = (mat, "imp")
                dense[key] = dense.get(key, 0.0) + body_gain * u
            if noise_f > 0:
                off = _hash(seed, block, 0xE0000 + src) % (_NOISE_TABLE_LEN - N)
                un = noise_f * ts * self._noise[off : off + N]
                if body_gain > 0:
                    key = (mat, "scr")
                    dense[key] = dense.get(key, 0.0) + body_gain * un
                u = u + un
            zr = res_state[2 * src] + 1j * res_state[2 * src + 1]
            if f_res > 0 and 0 < eta_res < 2 and f_res < 0.45 * self._fs and (
                    g_res > 0 or zr != 0):
                p = np.exp((-np.pi * eta_res * f_res + 2j * np.pi * f_res) * ts)
                pw = p**n  # p^0 .. p^N
                yr = (pw[1:] * zr).imag  # ringing of the previous state
                if u.any():
                    h = pw[:N].imag
                    conv = np.fft.irfft(np.fft.rfft(u, self._bank.nfft)
                                        * np.fft.rfft(h, self._bank.nfft), self._bank.nfft)[:N]
                    yr = yr + conv
                    zr = pw[N] * zr + (pw[N - 1 :: -1][:N] * u).sum()
                else:
                    zr = pw[N] * zr
                if abs(zr) < _FLUSH:
                    zr = 0.0
                yr = g_res * yr
                y = yr if y is None else y + yr
                # the resonator state is stored unscaled: a gain change only rescales it
            else:
                zr = 0.0  # resonance switched off: it stops (no ringing state kept)
            res_state[2 * src] = np.real(zr)
            res_state[2 * src + 1] = np.imag(zr)
        return y

    # ------------------------------------------------------------------ outputs
    def _calc_audio(self, context, output):
        count = int(context.get_discrete_state(self._s_count).GetAtIndex(0))
        if count == 0:
            output.SetFromVector(np.zeros(self._N))
            return
        slot = ((count - 1) % self._R) * self._N
        output.SetFromVector(context.get_discrete_state(self._s_recent).value()[
            slot : slot + self._N])

    def _calc_buffer(self, context, output):
        output.SetFromVector(np.concatenate(self.blocks(context))[-self._B :])

    def _calc_count(self, context, output):
        output.SetAtIndex(0, context.get_discrete_state(self._s_count).GetAtIndex(0) * self._N)


def _bidx(i: int):
    from pydrake.multibody.tree import BodyIndex  # noqa: PLC0415

    return BodyIndex(i)


def _find_body(plant, body_name: str, model_instance=None):
    """Body by name ("body", "model::body", or name + model instance); ValueError if none."""
    if not isinstance(body_name, str) or not body_name:
        raise ValueError(f"body_name must be a non-empty string, got {body_name!r}")
    all_bodies = [plant.get_body(_bidx(i)) for i in range(plant.num_bodies())]

    def scoped(b):
        return f"{plant.GetModelInstanceName(b.model_instance())}::{b.name()}"

    if model_instance is not None:
        mi = (plant.GetModelInstanceByName(model_instance)
              if isinstance(model_instance, str) and plant.HasModelInstanceNamed(model_instance)
              else model_instance)
        if isinstance(mi, str):
            names = sorted(plant.GetModelInstanceName(plant.get_body(_bidx(i)).model_instance())
                           for i in range(plant.num_bodies()))
            raise ValueError(f"model instance {model_instance!r} does not exist; allowed: "
                             f"{', '.join(sorted(set(names)))}")
        matches = [b for b in all_bodies if b.name() == body_name and b.model_instance() == mi]
    elif "::" in body_name:
        matches = [b for b in all_bodies if scoped(b) == body_name]
    else:
        matches = [b for b in all_bodies if b.name() == body_name]
    if not matches:
        raise ValueError(f"body {body_name!r}"
                         + (f" in model instance {model_instance!r}" if model_instance else "")
                         + " does not exist; allowed bodies: "
                         + ", ".join(scoped(b) for b in all_bodies))
    if len(matches) > 1:
        raise ValueError(f"body name {body_name!r} is ambiguous ({', '.join(map(scoped, matches))})"
                         "; pass model_instance or a 'model::body' name")
    return matches[0]


def AddContactMicrophone(builder, plant, body_name: str, model_instance=None,
                         config: ContactMicrophoneConfig | None = None,
                         material_lookup: MaterialLookup | Mapping[str, str] | None = None,
                         name: str = "microphone", *, scene_graph=None,
                         default_material: str = "pla",
                         materials: Mapping[str, AcousticMaterial] | None = None,
                         extra_body_names: Sequence[str] = ()) -> ContactMicrophone:
    """Add a ContactMicrophone on ``body_name`` and connect it to ``plant``.

    Args:
        builder: the DiagramBuilder holding ``plant`` (finalized) and its SceneGraph.
        plant: the MultibodyPlant.
        body_name: the body carrying the microphone ("packing_base", or "model::body").
        model_instance: model instance (name or index) of the body, if the name is ambiguous.
        config: ContactMicrophoneConfig (defaults: 44.1 kHz, 10 ms blocks, 4 s buffer).
        material_lookup: a MaterialLookup, or a mapping
            {"<model_instance>::<geometry or body name>": material}, or None (all default).
        name: the system's name (the station exports ``<name>.audio`` etc.).
        scene_graph: the SceneGraph (found in ``builder`` when None).
        default_material: material of geometries the mapping does not name.
        materials: material table (default ``MATERIALS``) for a mapping lookup.
        extra_body_names: more bodies heard at full strength (e.g. objects resting in a box).

    Returns:
        The ContactMicrophone (its ports ``audio``, ``audio_buffer``, ``sample_count`` and,
        with external sources, the input ``external_excitation`` are left for the caller).
    """
    if scene_graph is None:
        from pydrake.geometry import SceneGraph  # noqa: PLC0415

        found = [s for s in builder.GetSystems() if isinstance(s, SceneGraph)]
        if len(found) != 1:
            raise ValueError(f"found {len(found)} SceneGraphs in the builder; pass scene_graph")
        scene_graph = found[0]
    body = _find_body(plant, body_name, model_instance)
    extras = [_find_body(plant, n) for n in extra_body_names]
    if not isinstance(material_lookup, MaterialLookup):
        material_lookup = MaterialLookup(plant, scene_graph, material_lookup,
                                         default=default_material,
                                         materials=dict(materials) if materials else None)
    mic = builder.AddSystem(ContactMicrophone(plant, scene_graph, body, config, material_lookup,
                                              extra_bodies=extras))
    mic.set_name(name)
    builder.Connect(plant.get_contact_results_output_port(), mic.GetInputPort("contact_results"))
    builder.Connect(plant.get_body_spatial_velocities_output_port(),
                    mic.GetInputPort("body_spatial_velocities"))
    builder.Connect(plant.get_body_poses_output_port(), mic.GetInputPort("body_poses"))
    return mic

