"""The contact microphone's configuration (a plain dataclass, loadable from YAML).

Kept in its own module without postponed annotations so that
``pydrake.common.yaml.yaml_load_typed`` can read it inside a Scenario.
"""

import math
from dataclasses import dataclass


@dataclass
class ContactMicrophoneConfig:
    """Contact microphone settings (units in brackets).

    Attributes:
        sample_rate: audio rate [Hz] (> 0); 44.1 kHz like the paper's piezo interface.
        update_period: block period T [s] (> 0); ``sample_rate * update_period`` must be an
            integer (the block size N, 441 by default).
        buffer_duration: ring buffer length [s] exposed as ``audio_buffer`` (>= one block).
        noise_floor: std of the additive white noise [full scale] (>= 0); 0 turns it off.
        other_contact_gain_db: gain [dB] (<= 0) of contacts not touching the microphone body.
        transmission_hops: contacts this many touching bodies away from the microphone body
            are heard at ``transmission_gain_db`` per hop instead (0 = off, as the paper's
            "only the attached object" rule).
        transmission_gain_db: gain [dB] per hop of a contact chain (<= 0).
        release_gain: impulse of a force drop relative to a rise of the same size (>= 0).
        slip_threshold: slip speeds up to this [m/s] count as sticking (>= 0): scraping uses
            max(0, v_slip - slip_threshold). It mutes the creep of regularised friction
            (Drake's stiction tolerance, 1e-4 m/s by default), e.g. of a peg held in the
            gripper, which would otherwise hiss at the noise-floor level.
        force_change_threshold: changes of a contact's normal force, times its gain, below this
            [N] are solver noise and make no sound (>= 0).
        highpass_hz: corner [Hz] of the first-order AC coupling of the piezo and its preamp
            (>= 0, below the lowest mode; 0 = off): removes the DC drift that sustained loads
            and positive impulse trains (beads) would otherwise leave in the signal.
        output_gain: preamp gain (> 0) applied to the modal output (material gains are in
            relative units). The default 10 puts the packing expert's peg meeting the hard
            PLA bump (~1-2 N, sliding at a few mm/s) at ~0.05 peak / 0.01 rms of full scale,
            30-40 dB over the noise floor; a 50 g peg striking PLA at ~1 cm/s clips, as it
            would with a real interface set up for the task.
        clip_level: hard clip of the output [full scale] (> 0), or None for no clipping.
        max_contacts: contact pairs tracked per block (>= 1); the strongest are kept.
        num_external_sources: number of 8-value groups on ``external_excitation`` (>= 0);
            0 declares no such port.
        external_material: material excited by external sources; None: the dominant material
            of the microphone body's own geometries (the lookup's default if it has none).
        follow_world_welds: treat bodies welded to the world as welded to each other
            (default False: a table and the base are separate objects).
        seed: default random seed (>= 0); per-context via ``ContactMicrophone.set_seed``.
    """

    sample_rate: float = 44100.0
    update_period: float = 0.01
    buffer_duration: float = 4.0
    noise_floor: float = 1e-4
    other_contact_gain_db: float = -40.0
    transmission_hops: int = 0
    transmission_gain_db: float = -6.0
    release_gain: float = 0.25
    slip_threshold: float = 5e-4
    force_change_threshold: float = 1e-3
    highpass_hz: float = 20.0
    output_gain: float = 10.0
    clip_level: float | None = 1.0
    max_contacts: int = 32
    num_external_sources: int = 1
    external_material: str | None = None
    follow_world_welds: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def bad(name, allowed):
            raise ValueError(f"ContactMicrophoneConfig.{name} = {getattr(self, name)!r} is "
                             f"invalid; allowed: {allowed}")

        def finite(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        if not (finite(self.sample_rate) and self.sample_rate > 0):
            bad("sample_rate", "a finite number > 0 [Hz]")
        if not (finite(self.update_period) and self.update_period > 0):
            bad("update_period", "a finite number > 0 [s]")
        n = self.sample_rate * self.update_period
        if round(n) < 1 or abs(n - round(n)) > 1e-6 * max(1.0, n):
            bad("update_period", f"a period making sample_rate * update_period an integer >= 1 "
                                 f"(got {n!r} samples per block)")
        if not (finite(self.buffer_duration)
                and round(self.buffer_duration * self.sample_rate) >= round(n)):
            bad("buffer_duration", f">= one block ({self.update_period!r} s)")
        if not (finite(self.noise_floor) and self.noise_floor >= 0):
            bad("noise_floor", "a finite number >= 0 (0 = off)")
        for name in ("other_contact_gain_db", "transmission_gain_db"):
            if not (finite(getattr(self, name)) and getattr(self, name) <= 0):
                bad(name, "a finite number <= 0 [dB]")
        if not (isinstance(self.transmission_hops, int) and self.transmission_hops >= 0):
            bad("transmission_hops", "an integer >= 0")
        for name in ("release_gain", "slip_threshold", "force_change_threshold",
                     "highpass_hz"):
            if not (finite(getattr(self, name)) and getattr(self, name) >= 0):
                bad(name, "a finite number >= 0")
        if self.highpass_hz >= 0.45 * self.sample_rate:
            bad("highpass_hz", f"a corner below 0.45 * sample_rate ({0.45 * self.sample_rate})")
        if not (finite(self.output_gain) and self.output_gain > 0):
            bad("output_gain", "a finite number > 0")
        if self.clip_level is not None and not (finite(self.clip_level) and self.clip_level > 0):
            bad("clip_level", "None or a finite number > 0")
        if not (isinstance(self.max_contacts, int) and self.max_contacts >= 1):
            bad("max_contacts", "an integer >= 1")
        if not (isinstance(self.num_external_sources, int) and self.num_external_sources >= 0):
            bad("num_external_sources", "an integer >= 0")
        if self.external_material is not None and not isinstance(self.external_material, str):
            bad("external_material", "None or a material name")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            bad("seed", "an integer >= 0")

    @property
    def block_size(self) -> int:
        """Samples per block N = sample_rate * update_period."""
        return int(round(self.sample_rate * self.update_period))

    @property
    def buffer_size(self) -> int:
        """Samples in the ring buffer = round(buffer_duration * sample_rate)."""
        return int(round(self.buffer_duration * self.sample_rate))


#: Layout of one source's group of values on the ``external_excitation`` input port.
