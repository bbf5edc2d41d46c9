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
    * ``"scr"``: dense force noise [N s per sample] (scraping), weight ``a_k``.

    ``step`` advances one block; it is a pure function of its arguments.
    """

    KINDS = ("imp", "step", "scr")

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
            slices.append(slice(start, len(freqs)))
        self.slices = slices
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

    def noise_response(self, m: int, kind: str = "scr") -> tuple[np.ndarray, np.ndarray]:
        """(Y, Z) for the noise-table segments through the modes of (material m, kind).

        ``Y[j]`` (2, N) are the zero-state block outputs for the inputs ``seg_j`` and
        ``ramp * seg_j``; ``Z[j]`` (2, K_m) their end states (weights applied), so the input
        ``c0 seg_j + c1 ramp seg_j`` adds ``(c0, c1) @ Y[j]`` to the block and
        ``(c0, c1) @ Z[j]`` to the material's mode states. Computed once per material on
        first use (one batched FFT convolution): a scraping contact then costs two small dot
        products per block instead of spectra and an inverse FFT.
        """
        key = (m, kind)
        out = self._noise_response.get(key)
        if out is None:
            N, nfft = self.block_size, self.nfft
            k = self.kernel_fft[key]
            s = self.slices[m]
            w = self.w[kind][s]
            Y = np.stack([np.fft.irfft(f * k, nfft)[:, :N] for f in self.noise_fft], axis=1)
            Z = np.stack([q[:, s] * w for q in self.noise_proj], axis=1)
            out = (np.ascontiguousarray(Y), np.ascontiguousarray(Z))
            for arr in out:
                arr.setflags(write=False)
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
            dense: {(material index, kind): (N,) per-sample input}, e.g. force * (1 / fs).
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
            for (m, kind), items in noise.items():
                s = self.slices[m]
                if s.stop == s.start:
                    continue
                Y, Z = self.noise_response(m, kind)
                for j, c0, c1 in items:
                    c = (c0, c1)
                    y += np.dot(c, Y[j])
                    z[s] += np.dot(c, Z[j])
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
        """A new record with ``new_blocks`` (copied into one read-only array) at the end."""
        k = len(new_blocks)
        if k == 0:
            return self
        chunk = np.array(new_blocks, dtype=float)  # (k, N): one copy
        chunk.setflags(write=False)
        frozen = tuple(chunk)  # read-only row views
        keep = len(self.blocks)
        if not keep:
            return AudioHistory((), self.filed + k)
        blocks = self.blocks[k:] + frozen if k <= keep else frozen[k - keep :]
        return AudioHistory(blocks, self.filed + k)

    def __deepcopy__(self, memo):
        return self

    def __copy__(self):
        return self


def _body_kin(p: list, Vc: list) -> tuple:
    """Per-body contact kinematics: ((w_WB, u_B), p_WBo, [w_WB; v_WB]) with
    u_B = v_WBo - w_WB x p_WBo (so v_WBc = u_B + w_WB x p_WC for any point C)."""
    w0, w1, w2, v0, v1, v2 = Vc
    p0, p1, p2 = p
    return ((w0, w1, w2, v0 - (w1 * p2 - w2 * p1), v1 - (w2 * p0 - w0 * p2),
             v2 - (w0 * p1 - w1 * p0)), p, Vc)


_ZERO_KIN = ((0.0,) * 6, (0.0, 0.0, 0.0), [0.0] * 6)  # an anchored body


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

    State (Context): one discrete group = [blocks synthesised, contacts tracked, seed |
    ``modes`` (resonator, external-resonator and high-pass states) | ``contacts`` (per tracked
    contact: geometry pair, previous normal force, previous scrape amplitude, material, gain) |
    ``velocities`` (V_WB of movable bodies with geometry at the last update) | ``recent`` (a
    ring of the last 10 blocks)] (one group: an update fetches it with one call); abstract
    ``history`` (AudioHistory: the older blocks). A periodic discrete update
    (``update_period``, offset 0) synthesises into ``recent``; a periodic unrestricted update
    every 5 blocks files the blocks not yet filed into the history. Initialization events reset
    everything; the contacts present in the first block (t = 0) are adopted as the initial
    condition and make no onset sound.
    Per-context random seed: numeric parameter 0 (``set_seed``; copied into the state at
    initialization).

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
        # per-geometry constants for the contact loop: (stable index, body index, material,
        # body in the microphone's group, body anchored, inverse mass of the body's weld group)
        self._ginfo = {gv: (i, b, m, b in self._group, b in self._anchored, inv_mass[b])
                       for gv, (i, b, m) in self._geom.items()}
        # the struck (sounding) material of a pair: dom[ma][mb], -1 for an exact tie
        soft = self._softness
        self._dom = [[ma if soft[ma] > soft[mb] else mb if soft[mb] > soft[ma] else -1
                      for mb in range(len(soft))] for ma in range(len(soft))]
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
        self._noise_max = float(np.max(np.abs(noise)))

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
        # One discrete group (one accessor call per update) laid out as
        # [blocks synthesised, contacts tracked, seed | modes (re, im), external resonators
        #  (re, im), high-pass (x_prev, y_prev) | contacts (_SLOT_FIELDS each) | velocities
        #  (6 each) | recent: a ring of 2S blocks, block k in slot k mod 2S].
        n_modes = 2 * K + 2 * self._n_ext + 2
        self._modes_sl = slice(3, 3 + n_modes)
        self._slots_sl = slice(self._modes_sl.stop,
                               self._modes_sl.stop + _SLOT_FIELDS * config.max_contacts)
        self._vprev_sl = slice(self._slots_sl.stop,
                               self._slots_sl.stop + 6 * len(self._sound_bodies))
        self._ring0 = self._vprev_sl.stop  # start of the ring
        self._s_state = self.DeclareDiscreteState(self._ring0 + self._R * N)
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
        """Per-context random seed (noise floor, scraping noise, jitter, external sources).

        Sets numeric parameter 0 and the copy the updates read (kept in the discrete state,
        refreshed from the parameter at initialization), so it applies from the next block.
        """
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        context.get_mutable_numeric_parameter(self._p_seed).SetAtIndex(0, float(seed))
        context.get_mutable_discrete_state(self._s_state).SetAtIndex(2, float(seed))

    def get_audio_output_port(self):
        return self.GetOutputPort("audio")

    def get_audio_buffer_output_port(self):
        return self.GetOutputPort("audio_buffer")

    def get_sample_count_output_port(self):
        return self.GetOutputPort("sample_count")

    def _recent(self, context, hist) -> list[np.ndarray]:
        """Blocks synthesised since the last filing, oldest first."""
        x = context.get_discrete_state(self._s_state).value()
        count = int(x[0])
        ring = x[self._ring0 :]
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

    def _evaluate_contacts(self, context, vprev, V, known=(), kin=None):
        """{key: (F_n, scrape, material, gain, dv_n, m_eff)} for the current contacts.

        key: the sorted pair of stable geometry indices; F_n normal force [N]; scrape the
        scraping force-noise amplitude [N] (gain applied); dv_n the normal approach speed lost
        since the previous update [m/s] (0 without ``vprev`` or for keys in ``known``, the
        contacts already tracked); m_eff the reduced mass [kg] (0 when not an onset).
        ``kin`` (a dict, filled here) caches per body (p_WBo, [w_WB; v_WB]) as lists.

        One pass over the contact results with per-geometry constants looked up once
        (``_ginfo``) and each body's pose and velocity read once per block; scalar float
        arithmetic (for a handful of contacts it is several times faster than numpy arrays).
        """
        results = self._contact_port.Eval(context)
        nh = results.num_hydroelastic_contacts()
        npp = results.num_point_pair_contacts()
        if not (nh or npp):
            return {}
        ginfo = self._ginfo
        raw = []
        for i in range(nh):
            info = results.hydroelastic_contact_info(i)
            surf = info.contact_surface()
            ga, gb = ginfo.get(surf.id_M().get_value()), ginfo.get(surf.id_N().get_value())
            if ga is None or gb is None:
                continue
            raw.append((ga, gb, surf.centroid().tolist(), None,
                        info.F_Ac_W().translational().tolist()))
        for i in range(npp):
            info = results.point_pair_contact_info(i)
            pp = info.point_pair()
            ga, gb = ginfo.get(pp.id_A.get_value()), ginfo.get(pp.id_B.get_value())
            if ga is None or gb is None:
                continue
            # contact_force is on B; the force on A is its negative; nhat_BA_W points B -> A.
            f = info.contact_force().tolist()
            raw.append((ga, gb, info.contact_point().tolist(),
                        np.asarray(pp.nhat_BA_W).tolist(), [-f[0], -f[1], -f[2]]))
        if not raw:
            return {}
        if kin is None:
            kin = {}
        X = None
        slip_thr = self._config.slip_threshold
        hops = self._config.transmission_hops
        dist = self._distances([(ga[1], gb[1]) for ga, gb, *_ in raw]) if hops > 0 else None
        other_gain, hop_gain = self._other_gain, self._hop_gain
        rough, dom, sound_row = self._rough, self._dom, self._sound_row
        sqrt = math.sqrt
        rows = {}
        for ga, gb, c, n, F in raw:
            F0, F1, F2 = F
            fmag = sqrt(F0 * F0 + F1 * F1 + F2 * F2)
            if fmag <= 0.0:
                continue
            ba, bb = ga[1], gb[1]
            # Per body (once per block): w_WB and u_B = v_WBo - w_WB x p_WBo, the velocity of
            # the body-fixed point at the world origin, so that v_WBc = u_B + w_WB x p_WC.
            ka = _ZERO_KIN if ga[4] else kin.get(ba)
            if ka is None:
                if X is None:
                    X = self._pose_port.Eval(context)
                ka = kin[ba] = _body_kin(X[ba].translation().tolist(),
                                         V[ba].get_coeffs().tolist())
            kb = _ZERO_KIN if gb[4] else kin.get(bb)
            if kb is None:
                if X is None:
                    X = self._pose_port.Eval(context)
                kb = kin[bb] = _body_kin(X[bb].translation().tolist(),
                                         V[bb].get_coeffs().tolist())
            aw0, aw1, aw2, au0, au1, au2 = ka[0]
            bw0, bw1, bw2, bu0, bu1, bu2 = kb[0]
            c0, c1, c2 = c
            # velocity of A relative to B at the contact point
            w0, w1, w2 = aw0 - bw0, aw1 - bw1, aw2 - bw2
            v0 = au0 - bu0 + w1 * c2 - w2 * c1
            v1 = au1 - bu1 + w2 * c0 - w0 * c2
            v2 = au2 - bu2 + w0 * c1 - w1 * c0
            if n is None:  # hydroelastic: normal along the force, corrected for friction
                n0, n1, n2 = F0 / fmag, F1 / fmag, F2 / fmag
                vn = v0 * n0 + v1 * n1 + v2 * n2
                t0, t1, t2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
                vtn = sqrt(t0 * t0 + t1 * t1 + t2 * t2)
                if vtn > 1e-9:  # friction is along the slip: remove it from the force
                    fs = (F0 * t0 + F1 * t1 + F2 * t2) / (vtn * vtn)
                    m0, m1, m2 = F0 - fs * t0, F1 - fs * t1, F2 - fs * t2
                    nn = sqrt(m0 * m0 + m1 * m1 + m2 * m2)
                    if nn > 0:
                        n0, n1, n2 = m0 / nn, m1 / nn, m2 / nn
            else:
                n0, n1, n2 = n
            Fn = F0 * n0 + F1 * n1 + F2 * n2
            if Fn <= 0.0:
                continue
            vn = v0 * n0 + v1 * n1 + v2 * n2
            slip = v0 * v0 + v1 * v1 + v2 * v2 - vn * vn
            slip = sqrt(slip) - slip_thr if slip > 0.0 else -slip_thr
            if slip < 0.0:
                slip = 0.0
            ia, ib = ga[0], gb[0]
            key = (ia, ib) if ia < ib else (ib, ia)
            dv = m_eff = 0.0
            if key not in known:  # an onset: approach speed lost, reduced mass
                if vprev is not None:  # the previous velocities at the same contact point
                    pv0 = pv1 = pv2 = 0.0
                    row = sound_row.get(ba)
                    if row is not None:
                        pw0, pw1, pw2, pu0, pu1, pu2 = vprev[6 * row : 6 * row + 6]
                        p = ka[1]
                        r0, r1, r2 = c0 - p[0], c1 - p[1], c2 - p[2]
                        pv0 = pu0 + pw1 * r2 - pw2 * r1
                        pv1 = pu1 + pw2 * r0 - pw0 * r2
                        pv2 = pu2 + pw0 * r1 - pw1 * r0
                    row = sound_row.get(bb)
                    if row is not None:
                        pw0, pw1, pw2, pu0, pu1, pu2 = vprev[6 * row : 6 * row + 6]
                        p = kb[1]
                        r0, r1, r2 = c0 - p[0], c1 - p[1], c2 - p[2]
                        pv0 -= pu0 + pw1 * r2 - pw2 * r1
                        pv1 -= pu1 + pw2 * r0 - pw0 * r2
                        pv2 -= pu2 + pw0 * r1 - pw1 * r0
                    dv = vn - (pv0 * n0 + pv1 * n1 + pv2 * n2)  # approach speed -v.n lost
                    if dv < 0.0:
                        dv = 0.0
                inv = ga[5] + gb[5]
                m_eff = 1.0 / inv if inv > 0 else 0.0
            mat = dom[ga[2]][gb[2]]
            if mat < 0:
                mat = ga[2] if ga[3] else gb[2]
            if dist is None:
                gain = 1.0 if (ga[3] or gb[3]) else other_gain
            else:
                d = min(dist.get(ba, 1 << 30), dist.get(bb, 1 << 30))
                gain = 1.0 if d == 0 else hop_gain**d if d <= hops else other_gain
            rows[key] = (Fn, gain * rough[mat] * Fn * slip, mat, gain, dv, m_eff)
        return rows

    def _read_velocities(self, V, kin=None) -> list[float]:
        """[w_WB; v_WB] of the movable bodies with geometry, concatenated (reusing ``kin``)."""
        out: list[float] = []
        for b in self._sound_bodies:
            k = kin.get(b) if kin else None
            out.extend(k[2] if k is not None else V[b].get_coeffs().tolist())  # [w; v]
        return out

    def _write_slots(self, slots, rows, tracked=None) -> int:
        """Store the rows (the strongest ``max_contacts``); returns how many were stored."""
        cap = self._config.max_contacts
        items = sorted(rows.items(), key=lambda kv: -kv[1][0])[:cap] if len(rows) > cap \
            else rows.items()
        flat = []
        for (k0, k1), r in items:
            flat += (k0, k1, r[0], r[1], r[2], r[3])
        n = len(flat)
        if n:
            slots[:n] = flat
        end = len(slots) if tracked is None else _SLOT_FIELDS * tracked
        if n < end:
            slots[n:end] = -1.0
        return n // _SLOT_FIELDS

    # ------------------------------------------------------------------ events
    def _initialize(self, context, discrete_state):
        """Reset the discrete state (the contacts of the first block are adopted silently)."""
        x = discrete_state.get_mutable_vector(self._s_state).get_mutable_value()
        x[:] = 0.0
        x[2] = context.get_numeric_parameter(self._p_seed).GetAtIndex(0)
        x[self._slots_sl] = -1.0
        if self._sound_bodies:
            x[self._vprev_sl] = self._read_velocities(self._vel_port.Eval(context))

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
        x = discrete_state.get_mutable_vector(self._s_state).get_mutable_value()
        block, tracked, seed = int(x[0]), int(x[1]), int(x[2])
        modes, slots, vstate = x[self._modes_sl], x[self._slots_sl], x[self._vprev_sl]
        K = bank.num_modes
        ts = 1.0 / self._fs
        # counter-based random numbers: _hash(seed, block, stream) == mix(hbase ^ stream)
        hbase = ((seed * 0x100000001B3) ^ block) * 0x9E3779B97F4A7C15

        prev = {}
        if tracked:
            sl = slots[: _SLOT_FIELDS * tracked].tolist()
            for j in range(0, len(sl), _SLOT_FIELDS):
                prev[(int(sl[j]), int(sl[j + 1]))] = (sl[j + 2], sl[j + 3], int(sl[j + 4]),
                                                      sl[j + 5])
        V = self._vel_port.Eval(context) if self._sound_bodies else None
        kin = {}
        rows = self._evaluate_contacts(context, vstate if V is not None else None, V, prev,
                                       kin)
        if block == 0:
            # Contacts present in the first block are the initial condition, not onsets. (With
            # the plant's sampled output ports, the default, contact results only exist after
            # its first step, so the initialization event cannot see them.)
            prev = {k: (r[0], r[1], r[2], r[3]) for k, r in rows.items()}

        events: dict[tuple[int, str], list[tuple[int, float]]] = {}
        dense: dict[tuple[int, str], np.ndarray] = {}
        noise: dict[tuple[int, str], list[tuple[int, float, float]]] = {}
        if rows or prev:
            thr = cfg.force_change_threshold
            release = cfg.release_gain
            n_seg = self._num_segments
            for key, (Fn, scrape, mat, gain, dv, m_eff) in rows.items():
                stream = (key[0] << 20) ^ key[1]
                old = prev.pop(key, None)
                if old is None:  # onset at the start of the block: collision + load step
                    if m_eff * dv > 0:
                        events.setdefault((mat, "imp"), []).append((0, gain * m_eff * dv))
                    events.setdefault((mat, "step"), []).append((0, gain * Fn))
                    s0 = 0.0
                else:
                    dF = Fn - old[0]
                    if gain * abs(dF) > thr and (dF > 0 or release > 0):
                        n0 = _splitmix((hbase ^ stream ^ 0x5A5A5A5A) & _M64) % N
                        events.setdefault((mat, "step"), []).append(
                            (n0, gain * dF * (1.0 if dF > 0 else release)))
                    s0 = old[1] if old[2] == mat else 0.0
                if s0 >= _MIN_SCRAPE or scrape >= _MIN_SCRAPE:  # force noise s0 -> scrape
                    j = _splitmix((hbase ^ stream) & _M64) % n_seg
                    noise.setdefault((mat, "scr"), []).append((j, s0 * ts, (scrape - s0) * ts))
            for key, (F_old, s_old, mat, gain) in prev.items():  # contacts that ended
                stream = (key[0] << 20) ^ key[1]
                if release > 0 and gain * F_old > thr:
                    n0 = _splitmix((hbase ^ stream ^ 0x5A5A5A5A) & _M64) % N
                    events.setdefault((mat, "step"), []).append(
                        (n0, -release * gain * F_old))
                if s_old >= _MIN_SCRAPE:
                    j = _splitmix((hbase ^ stream) & _M64) % n_seg
                    noise.setdefault((mat, "scr"), []).append((j, s_old * ts, -s_old * ts))
        ext_y = None
        if self._ext_port is not None and self._ext_port.HasValue(context):
            ev = self._ext_port.Eval(context)
            if ev.any():
                ext_y = self._external(ev, modes[2 * K : 2 * K + 2 * self._n_ext], seed, block,
                                       dense)

        floor = cfg.noise_floor
        clip = cfg.clip_level
        slot = self._ring0 + (block % self._R) * N
        out = x[slot : slot + N]  # this block's slot of the ring, written in place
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
            if floor > 0:
                off = _splitmix((hbase ^ 0xF1002) & _M64) % (_NOISE_TABLE_LEN - N)
                y += floor * self._noise[off : off + N]
            if clip is not None:
                np.minimum(y, clip, out=y)
                np.maximum(y, -clip, out=y)
            out[:] = y
        elif floor > 0:  # silence: nothing excites or rings; only the noise floor
            off = _splitmix((hbase ^ 0xF1002) & _M64) % (_NOISE_TABLE_LEN - N)
            np.multiply(self._noise[off : off + N], floor, out=out)
            if clip is not None and floor * self._noise_max > clip:
                np.minimum(out, clip, out=out)
                np.maximum(out, -clip, out=out)
        else:
            out[:] = 0.0  # exact silence
        x[0] = block + 1
        if rows or tracked:
            x[1] = self._write_slots(slots, rows, tracked)
        if V is not None:
            vstate[:] = self._read_velocities(V, kin)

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
                lam = (-np.pi * eta_res * f_res + 2j * np.pi * f_res) * ts
                pw = np.exp(lam * n)  # p^0 .. p^N, p = e^lam (7 us against 44 us for p**n)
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
        x = context.get_discrete_state(self._s_state).value()
        count = int(x[0])
        if count == 0:
            output.SetFromVector(np.zeros(self._N))
            return
        slot = self._ring0 + ((count - 1) % self._R) * self._N
        output.SetFromVector(x[slot : slot + self._N])

    def _calc_buffer(self, context, output):
        output.SetFromVector(np.concatenate(self.blocks(context))[-self._B :])

    def _calc_count(self, context, output):
        output.SetAtIndex(0, context.get_discrete_state(self._s_state).GetAtIndex(0) * self._N)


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

