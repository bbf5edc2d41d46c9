"""Contact microphone in the real packing station (Panda, GelSight hand, SAP, hydroelastic).

Episodes are short: the expert (``ScriptedPackingPolicy(response="push")``) starts with the peg
tip 12-16 mm below the rim (the seeded start pose is kept, only the range is narrowed) and the
episode ends 0.5 s after the peg first touches the base; the free-motion and sliding tests drive
the arm with ``ActionSequencePolicy`` from a fixed start. Camera and GelSight are off (they do
not change the physics). A probe observer samples the plant's contact results and
``object.force_W`` at the plant rate (500 Hz: each sample shows the contacts of the physics step
starting then) and ``media.AudioRecorder`` collects every 10 ms block.

Measured (2-core machine; ranges over seeds 0-9, noise floor off unless stated):

* free motion (arm moving at up to 37 mm/s above the base, the peg held by the gel pads): the
  waveform is exactly 0 with ``noise_floor = 0``; with the default floor its std is within 0.3 %
  of 1e-4 (the grasp's gel-pad contacts are -40 dB and below the sensor's thresholds);
* hard vs soft slanted bump, same seed, same motion (first contact at the same instant):
  energy over the 0.5 s after contact 0.39-0.55 (hard) vs 2.8e-6-3.5e-6 (soft, 50 dB less);
  spectral centroid 1540-1830 Hz vs 90-99 Hz (>= 15x); attack (RMS over the first 20 ms /
  RMS over the 0.5 s) 0.49-1.09 vs 0.01-0.18: the PLA contact is at its full level at once,
  the sponge's sound swells over hundreds of ms as it is compressed;
* sliding along the left wall at 5 mm/s: normal force 0.75 / 1.58 / 2.77 N gives energy
  2.3 / 9.8 / 29 (~F_n^2, as the scraping model's amplitude ~ F_n v_slip);
* onset 0-6 ms after the first peg-base contact (always within the 10 ms block);
* identical waveforms for a seed (also with the noise floor, and whatever the observer rate),
  sample count = (number of blocks) x 441.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.math import RigidTransform

from mulsa_drake import geometry as g
from mulsa_drake.config import Scenario
from mulsa_drake.media import AudioRecorder
from mulsa_drake.policies import ActionSequencePolicy
from mulsa_drake.station import build_station
from mulsa_drake.tasks import packing
from mulsa_drake.tasks.common import EpisodeLoop, Outcome


@pytest.fixture(autouse=True)
def _same_starts_on_every_base(monkeypatch):
    """These tests compare bases under identical motions from the same seed, so every base
    draws its start and the expert's variation from the same random streams (the task keys
    them by base otherwise, to give each base's demonstrations their own starts)."""
    monkeypatch.setattr(packing, "base_code", lambda base: 0)


FS = 44100
N = 441
T = 0.01
FLOOR = 1e-4  # the default noise floor
SEEDS = list(range(10))
WINDOW = 0.5  # s of sound analysed after the first contact
PROBE_HZ = 500.0  # = 1 / plant.time_step


def _scenario(base: str = "hard_slanted", noise_floor: float | None = None, **packing_params):
    sc = Scenario()
    sc.packing.base = base
    sc.camera.enabled = False
    sc.gelsight.enabled = False
    if noise_floor is not None:
        sc.microphone.sensor.noise_floor = noise_floor
    for k, v in packing_params.items():
        setattr(sc.packing, k, v)
    return sc.validate()


class _Probe:
    """Observer: which base geometries the peg touches and the scene's force on the peg.

    An observer reads after the instant's events, i.e. after the plant's step from t. With
    sampled output ports its contact results are those of that step; with unsampled ones
    (the station's default) they are computed from the state the step produced, the start of
    the next step: the probe labels them t + time_step."""

    def __init__(self, station):
        self.station = station
        plant_params = station.scenario.plant
        self._label_shift = 0.0 if plant_params.use_sampled_output_ports else plant_params.time_step
        plant, insp = station.plant, station.scene_graph.model_inspector()
        self._body = {gid.get_value(): int(plant.GetBodyFromFrameId(insp.GetFrameId(gid)).index())
                      for gid in insp.GetAllGeometryIds()}
        self._name = {gid.get_value(): insp.GetName(gid) for gid in insp.GetAllGeometryIds()}
        self._peg = int(station.scene.object_body.index())
        self._base = int(station.scene.base_body.index())
        self.times, self.touched, self.forces, self.num_contacts = [], [], [], []
        self.t_contact = None  # start of the first physics step with a peg-base contact

    def __call__(self, root_context) -> None:
        d = self.station.diagram
        sctx = d.GetMyContextFromRoot(root_context)
        results = d.GetOutputPort("plant.contact_results").Eval(sctx)
        names = set()
        for i in range(results.num_hydroelastic_contacts()):
            s = results.hydroelastic_contact_info(i).contact_surface()
            m, n = s.id_M().get_value(), s.id_N().get_value()
            if {self._body[m], self._body[n]} == {self._peg, self._base}:
                names.add(self._name[m if self._body[m] == self._base else n])
        t = root_context.get_time() + self._label_shift
        self.times.append(t)
        self.touched.append(frozenset(names))
        self.forces.append(d.GetOutputPort("object.force_W").Eval(sctx).copy())
        self.num_contacts.append(results.num_hydroelastic_contacts()
                                 + results.num_point_pair_contacts())
        if names and self.t_contact is None:
            self.t_contact = t


class _StopAfterContact:
    """The packing task's start (seeded pose), ending ``after`` s after the first contact."""

    def __init__(self, scenario, probe: _Probe, after: float, limit: float = 15.0):
        self.inner = packing.PackingTask(scenario)
        self.probe = probe
        self.after, self.limit = after, limit

    def time_limit(self, station) -> float:
        return self.limit

    def reset(self, station, root_context, seed):
        return self.inner.reset(station, root_context, seed)

    def check(self, station, root_context):
        t_c = self.probe.t_contact
        if t_c is not None and root_context.get_time() >= t_c + self.after - 1e-9:
            return Outcome(False, "stopped_after_contact")
        return None


class _FixedStart:
    """Starts with the peg tip at ``p_tip_B`` (pocket-rim frame B), runs ``duration`` s."""

    def __init__(self, p_tip_B, duration: float):
        self.p_tip_B, self.duration = np.asarray(p_tip_B, float), duration

    def time_limit(self, station) -> float:
        return self.duration

    def reset(self, station, root_context, seed):
        scene = station.scene
        p_tip_W = scene.X_WB.translation() + self.p_tip_B
        p_WT = p_tip_W - packing.R_WT_DOWN @ (scene.X_TO @ [0.0, 0.0, scene.object_half_length])
        packing.set_grasped_start(station, root_context, RigidTransform(packing.R_WT_DOWN, p_WT))
        return {}

    def check(self, station, root_context):
        return None


@dataclass
class _Episode:
    y: np.ndarray  # the recorded waveform (float64)
    sample_count: int  # microphone.sample_count at the end
    buffer_end: np.ndarray  # microphone.audio_buffer at the end
    end_time: float
    t_contact: float | None
    times: np.ndarray
    touched: list
    forces: np.ndarray
    num_contacts: np.ndarray  # all contacts of the plant at the probe samples
    V_peg: np.ndarray  # peg velocity (m/s) at the probe samples


def _run(station, policy, task, seed, probe, probe_hz=PROBE_HZ) -> _Episode:
    """One episode with the AudioRecorder (100 Hz) and the probe as an observer at
    ``probe_hz`` (0: the probe runs at the policy ticks instead, no extra observer)."""
    loop = EpisodeLoop(station, policy, task)
    rec = AudioRecorder(station)
    plant = station.plant
    vel = []

    def probe_and_velocity(ctx):
        probe(ctx)
        pc = plant.GetMyContextFromRoot(ctx)
        vel.append(plant.EvalBodySpatialVelocityInWorld(pc, station.scene.object_body)
                   .translational().copy())

    observers = [(1.0 / T, rec)]
    if probe_hz:
        observers.append((probe_hz, probe_and_velocity))
    loop.run(seed, observers=observers, on_tick=None if probe_hz else probe)
    sctx = station.diagram.GetMyContextFromRoot(loop.context)
    return _Episode(
        y=rec.waveform.astype(float),
        sample_count=int(station.diagram.GetOutputPort("microphone.sample_count").Eval(sctx)[0]),
        buffer_end=station.diagram.GetOutputPort("microphone.audio_buffer").Eval(sctx).copy(),
        end_time=loop.context.get_time(), t_contact=probe.t_contact,
        times=np.array(probe.times), touched=probe.touched, forces=np.array(probe.forces),
        num_contacts=np.array(probe.num_contacts), V_peg=np.array(vel).reshape(-1, 3))


@functools.lru_cache(maxsize=None)
def _push(base: str, seed: int, noise_floor: float = 0.0, probe_hz: float = PROBE_HZ):
    """The expert's "push" on ``base`` from the seeded start, until 0.5 s after contact."""
    sc = _scenario(base, noise_floor, start_height_range=[-0.016, -0.012], start_xy_range=0.004)
    st = build_station(sc)
    probe = _Probe(st)
    return _run(st, packing.ScriptedPackingPolicy(st.scene, response="push", align_noise=0.0),
                _StopAfterContact(sc, probe, WINDOW), seed, probe, probe_hz)


def _after_contact(ep: _Episode) -> np.ndarray:
    """The WINDOW seconds of sound from the first block that hears the contact."""
    k0 = int(np.ceil(ep.t_contact / T - 1e-6)) * N
    return ep.y[k0 : k0 + int(WINDOW * FS)]


def _centroid(y: np.ndarray) -> float:
    spec = np.abs(np.fft.rfft(y)) ** 2
    return float((spec * np.fft.rfftfreq(len(y), 1.0 / FS)).sum() / spec.sum())


def _attack(y: np.ndarray, onset_s: float = 0.02) -> float:
    """RMS over the first ``onset_s`` relative to the RMS of the whole window (1 = at full
    level at once, << 1 = the sound swells later)."""
    return float(np.sqrt(np.mean(y[: int(onset_s * FS)] ** 2)) / np.sqrt(np.mean(y**2)))


# ------------------------------------------------------------------------------ the tests

def test_free_motion_is_at_the_noise_floor():
    """The arm moves the grasped peg in the air above the base (up to ~37 mm/s, direction
    changes every 0.4 s): the only contacts are the two gel pads on the peg (-40 dB, not on
    the base, below the thresholds), so the microphone hears nothing but its noise floor:
    exactly 0 with ``noise_floor = 0``, std = the floor within 5 % with the default."""
    pattern = ([[1, 0, 0]] * 4 + [[0, 1, 1]] * 4 + [[-1, -1, 0]] * 4 + [[0, 0, -1]] * 4
               + [[1, -1, 1]] * 4)
    out = {}
    for floor in (0.0, FLOOR):
        st = build_station(_scenario("hard_slanted", floor, step=0.002))  # 2 mm per tick
        ep = _run(st, ActionSequencePolicy(np.array(pattern, float)),
                  _FixedStart([0.0, 0.0, 0.030], len(pattern) * 0.1 + 0.2), 0, _Probe(st),
                  probe_hz=100.0)
        assert all(not names for names in ep.touched)  # never touches the base
        assert np.all(ep.num_contacts == 2)  # the grasp: both gel pads on the peg, always
        speed = np.linalg.norm(ep.V_peg, axis=1)
        assert speed.max() > 0.02  # it really moved (m/s)
        out[floor] = ep
    y0 = out[0.0].y
    assert len(y0) == out[0.0].sample_count == round((out[0.0].end_time + T) * FS)
    assert np.all(y0 == 0.0), np.abs(y0).max()
    y = out[FLOOR].y
    print(f"\nfree motion: peak speed {speed.max() * 1e3:.1f} mm/s; floor off: max |y| = "
          f"{np.abs(y0).max()}; floor 1e-4: std {y.std():.4g}, mean {y.mean():.2g}")
    assert abs(y.std() / FLOOR - 1.0) < 0.05
    assert abs(y.mean()) < 0.05 * FLOOR
    assert np.abs(y).max() < 6.0 * FLOOR


def test_hard_bump_strike_is_brighter_sharper_and_louder_than_the_sponge():
    """Same seed, same expert motion (push straight down at 5 mm/s) on the hard and the soft
    slanted bump, noise floor off. Over the 0.5 s after the first contact: the PLA contact
    has >= 2x the spectral centroid (measured ~1.6-1.8 kHz vs ~90 Hz), a sharper onset (its
    attack ratio, RMS of the first 20 ms over the window's RMS, is >= 2x the sponge's: the
    stiff contact's force, and its sound, are at full level within a block, the sponge's
    grow over hundreds of ms as it compresses), and the two bases' energies do not overlap
    over 10 seeds."""
    rows = []
    for seed in SEEDS:
        hard, soft = _push("hard_slanted", seed), _push("soft_slanted", seed)
        assert hard.t_contact is not None and soft.t_contact is not None
        # the same motion until the first contact (identical top surfaces of the two slopes)
        assert abs(hard.t_contact - soft.t_contact) <= 0.002 + 1e-9
        assert any(n & {"packing_base::bump_slope", "packing_base::bump_flat"}
                   for n in hard.touched)
        assert any(n & {"packing_base::sponge_slope", "packing_base::sponge_flat"}
                   for n in soft.touched)
        yh, ys = _after_contact(hard), _after_contact(soft)
        assert len(yh) == len(ys) == int(WINDOW * FS)
        assert np.abs(yh).max() < 1.0  # not clipped
        rows.append((seed, np.sum(yh**2), np.sum(ys**2), _centroid(yh), _centroid(ys),
                     _attack(yh), _attack(ys)))
    r = np.array(rows)
    e_h, e_s, c_h, c_s, a_h, a_s = r[:, 1], r[:, 2], r[:, 3], r[:, 4], r[:, 5], r[:, 6]
    print(f"\nenergy over {WINDOW} s after contact: hard {e_h.min():.3g}-{e_h.max():.3g}, soft "
          f"{e_s.min():.3g}-{e_s.max():.3g}\ncentroid (Hz): hard {c_h.min():.0f}-{c_h.max():.0f}"
          f", soft {c_s.min():.0f}-{c_s.max():.0f}\nattack ratio: hard {a_h.min():.3f}-"
          f"{a_h.max():.3f}, soft {a_s.min():.3f}-{a_s.max():.3f}")
    assert e_h.min() > 100.0 * e_s.max(), (e_h, e_s)  # no overlap, by > 20 dB
    assert np.all(c_h >= 2.0 * c_s), (c_h, c_s)
    assert np.all(a_h >= 2.0 * a_s), (a_h, a_s)
    assert a_h.min() > a_s.max(), (a_h, a_s)


def test_sound_starts_within_one_block_of_the_first_contact():
    """Onset latency over the 20 push episodes: the first sample of sound (noise floor off,
    nothing before it: free motion is exact silence) lies within one block (10 ms) after the
    start of the first physics step in which the peg touches the base (plant contact results
    sampled at every 2 ms step). Measured 0-6 ms. Sampled at 100 Hz (the block rate) instead,
    the contact is first seen at exactly the block where the sound starts."""
    lat = []
    for base in ("hard_slanted", "soft_slanted"):
        for seed in SEEDS:
            ep = _push(base, seed)
            k = int(np.argmax(np.abs(ep.y) > 1e-15))
            assert np.all(ep.y[: (k // N) * N] == 0.0)  # exact silence before that block
            latency = k / FS - ep.t_contact
            lat.append(latency)
            assert 0.0 <= latency <= T + 1e-9, (base, seed, ep.t_contact, k / FS)
            # the 100 Hz view: the first probe sample at a block time that shows the contact
            blocks = [t for t, n in zip(ep.times, ep.touched, strict=True)
                      if n and abs(t / T - round(t / T)) < 1e-6]
            assert k // N == round(blocks[0] / T), (base, seed, blocks[0], k / FS)
            assert k % N <= 1  # from the first sample(s) of that block
    print(f"\nonset latency after the first contact: {min(lat) * 1e3:.2f}-"
          f"{max(lat) * 1e3:.2f} ms over {len(lat)} episodes")


def _slide(press_ticks: int) -> tuple[_Episode, float]:
    """Peg beside the left wall (above the rim, 2 mm gap): press +y for 5 + press_ticks ticks
    (the first 4 close the gap), hold 0.5 s, slide -x along the wall for 2 s at 5 mm/s."""
    st = build_station(_scenario("hard_slanted", 0.0))
    gap = 0.002
    start = [0.0, g.POCKET_HALF - g.PEG_RADIUS - gap, 0.010]
    acts = ([[0, 0, 0]] * 3 + [[0, 1, 0]] * (5 + press_ticks) + [[0, 0, 0]] * 5
            + [[-1, 0, 0]] * 20)
    ep = _run(st, ActionSequencePolicy(np.array(acts, float)),
              _FixedStart(start, len(acts) * 0.1 + 0.1), 0, _Probe(st), probe_hz=100.0)
    return ep, (3 + 5 + press_ticks + 5) * 0.1  # the slide's start time


def test_sliding_along_a_wall_gets_louder_with_the_pressing_force():
    """The peg pressed sideways against the base's left wall with 3 increasing lateral
    commands, then dragged along it at 5 mm/s. The normal force (the -y component of
    ``object.force_W``, the wall being the peg's only contact with the base) and the slip
    speed are measured over the steady part of the slide (0.5-2 s after it starts): the peg
    keeps touching the wall and slides at the commanded speed for all three, and the sound
    energy grows with the normal force, close to F_n^2 (the scraping amplitude is
    roughness * F_n * v_slip). Measured: 0.75 / 1.58 / 2.77 N, slip 4.8 / 4.8 / 4.6 mm/s,
    energy 2.3 / 9.8 / 29.

    Discrete contact approximation: the station's default SAP. Against the station's wall
    the grasped peg slides smoothly (its speed steady at ~4.8 mm/s, the contact never lost);
    the glide-and-chatter artifact seen with SAP on the unit tests' rail-driven pegs does not
    appear here, so no "lagged" is needed."""
    levels = []
    for press in (1, 3, 6):
        ep, t_slide = _slide(press)
        steady = (ep.times >= t_slide + 0.5) & (ep.times <= t_slide + 2.0)
        assert all("packing_base::wall_left" in n for n, s in zip(ep.touched, steady,
                                                                   strict=True) if s)
        f_n = -ep.forces[steady, 1]  # the wall pushes the peg towards -y
        v = -ep.V_peg[steady, 0]  # along the wall (-x)
        y = ep.y[int((t_slide + 0.5) * FS) : int((t_slide + 2.0) * FS)]
        levels.append((float(f_n.mean()), float(f_n.std()), float(v.mean()), float(v.std()),
                       float(np.sum(y**2))))
    print("\nsliding: " + "; ".join(f"F_n {f:.2f} +- {fs:.2f} N, slip {v * 1e3:.2f} +- "
                                     f"{vs * 1e3:.2f} mm/s, energy {e:.3g}"
                                     for f, fs, v, vs, e in levels))
    f = np.array([lv[0] for lv in levels])
    e = np.array([lv[4] for lv in levels])
    assert np.all(np.diff(f) > 0.3 * f[:-1]), f  # three distinct force levels
    for f_mean, f_std, v, v_std, _ in levels:
        assert 0.8 * 0.005 < v < 1.05 * 0.005  # sliding at the commanded 5 mm/s
        assert v_std < 0.2 * v and f_std < 0.2 * f_mean  # smoothly: no stick-slip
    assert np.all(np.diff(e) > 0), e  # louder with the force
    ratio = (e[1:] / e[0]) / (f[1:] / f[0]) ** 2  # energy ~ F_n^2
    assert np.all((ratio > 0.67) & (ratio < 1.5)), ratio


def test_deterministic_and_no_dropped_blocks():
    """Two runs of the same seed (default noise floor) give identical waveforms; the recorder
    has every block exactly once: its length equals the microphone's sample count, which is
    (number of block updates) x 441 = (end time + 10 ms) x 44100 (the update at the end time
    has run), and its last 4 s equal the microphone's ring buffer. Stepping does not matter
    either: with the noise floor off the same episode recorded without the 500 Hz probe (so
    the simulator advances in 10 ms instead of 2 ms strides) is identical too."""
    a = _push("hard_slanted", 1, FLOOR, 0.0)
    b = _push.__wrapped__("hard_slanted", 1, FLOOR, 0.0)  # a fresh station, another run
    assert a.t_contact is not None
    np.testing.assert_array_equal(a.y, b.y)
    for ep in (a, b):
        assert len(ep.y) == ep.sample_count == round((ep.end_time + T) * FS)
        assert ep.sample_count % N == 0
        m = min(len(ep.y), len(ep.buffer_end))  # the ring holds the last 4 s (zeros before)
        ring = ep.buffer_end.astype(np.float32)  # AudioRecorder keeps float32 samples
        np.testing.assert_array_equal(ep.y[len(ep.y) - m :], ring[len(ring) - m :])
        assert np.all(ep.buffer_end[: len(ep.buffer_end) - m] == 0.0)
    assert np.abs(a.y).max() > 10 * FLOOR  # it did hear the contact
    quiet_ticks = _push("hard_slanted", 1, 0.0, 0.0)
    quiet_probe = _push("hard_slanted", 1, 0.0)
    n = min(len(quiet_ticks.y), len(quiet_probe.y))
    np.testing.assert_array_equal(quiet_ticks.y[:n], quiet_probe.y[:n])
    # the noise floor is added after everything else: the difference is the floor alone
    d = a.y[:n] - quiet_ticks.y[:n]
    assert abs(d.std() / FLOOR - 1.0) < 0.05
