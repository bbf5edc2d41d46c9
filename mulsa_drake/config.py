"""Typed scenario configuration, loadable from YAML (``diagrams/*.yaml``).

Like Drake's ``examples/hardware_sim``: a ``Scenario`` dataclass whose fields are
themselves dataclasses with documented defaults. Loading goes through
``pydrake.common.yaml.yaml_load_typed`` and rejects unknown keys with a message
naming the key and the allowed ones.
"""


import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from mulsa_drake import geometry as g
from mulsa_drake.sensors.gelsight_render import GelSightConfig
from mulsa_drake.sensors.microphone_config import ContactMicrophoneConfig

TASKS = ("packing", "pouring")


class ConfigError(ValueError):
    """A scenario value or YAML file that cannot be used; the message says why."""


def _check_positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")


@dataclass
class PlantParams:
    """MultibodyPlant settings: discrete SAP, hydroelastic contact."""

    time_step: float = 0.002  # s; the arm's joint PD runs at this rate (500 Hz)
    contact_model: str = "hydroelastic_with_fallback"
    discrete_contact_approximation: str = "sap"
    # False: the plant's output ports (contact_results, which the GelSight sensors and the
    # microphone read) are computed from the current state. Drake's default (True) reports
    # the last step's results, so at t = 0 there are none: the first tactile frame showed no
    # grasp, and the policies' tactile input (each frame minus the episode's first) carried
    # the whole grasp imprint instead of the change since the start. Costs ~1 % here.
    use_sampled_output_ports: bool = False

    def validate(self) -> None:
        _check_positive("plant.time_step", self.time_step)
        if self.time_step > 0.005:
            raise ConfigError(
                f"plant.time_step={self.time_step} s is too coarse: joint control must run at >= 200 Hz "
                "(time_step <= 0.005)"
            )


def _gel_shear_default(i: int) -> float:
    from mulsa_drake.sensors.gel_shear import gel_shear_stiffness

    return gel_shear_stiffness(GelSightConfig().shear_modulus_pa, g.GEL_THICKNESS, g.GEL_LENGTH,
                               g.GEL_WIDTH)[i]


@dataclass
class GelShearParams:
    """The gels' shear compliance (mulsa_drake.sensors.gel_shear), off by default.

    Off, each pad's hydroelastic gel compresses but its surface moves with the finger, so a
    held object turns in the grasp only by creep or slip. On, each pad's contact geometry sits
    on its own body that shears along the pad plane and twists about its normal on springs of
    the elastomer's stiffness, G A / H and G J / H over the pad (G = E / (2 (1 + nu)) of the
    GelSight config's defaults, H = 3 mm; sensors.gel_shear.gel_shear_stiffness). Three
    bodies per pad, their masses numerical (gravity off for them); the plant step must
    resolve their modes (checked)."""

    enabled: bool = False
    shear_stiffness: float = field(default_factory=lambda: _gel_shear_default(0))  # N/m (1.46e4)
    twist_stiffness: float = field(default_factory=lambda: _gel_shear_default(1))  # N m/rad (1.09)
    damping_time: float = 0.005  # s; damping = damping_time x stiffness
    link_mass: float = 0.03  # kg, each of the three bodies of a pad's chain

    def validate(self) -> None:
        for name in ("shear_stiffness", "twist_stiffness", "damping_time", "link_mass"):
            _check_positive(f"robot.gel_shear.{name}", getattr(self, name))


@dataclass
class RobotParams:
    """Panda arm, hand and their low-level control."""

    # Joint PD gains of the arm (implicit PD in the plant, at the plant rate).
    kp: list[float] = field(default_factory=lambda: [600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
    kd: list[float] = field(default_factory=lambda: [50.0, 50.0, 50.0, 50.0, 20.0, 12.0, 5.0])
    # Optional Cartesian stiffness added at the TCP (control.arm.TcpStiffness), per [rx, ry, rz]
    # (N m/rad) and [x, y, z] (N/m) in W, with integral action; 0 leaves a coordinate to the
    # joint PD, all 0 (the default) adds nothing. Joint PD alone drags the TCP about 0.5 mm in
    # +x and pitches the hand 0.12 deg per N of upward load on the held object; e.g.
    # [1500, 1500, 0, 8e4, 8e4, 0] holds them within a few um / 0.001 deg (z and yaw keep the
    # joint PD's compliance). See docs/gelsight.md, 'In the packing station'.
    tcp_stiffness: list[float] = field(default_factory=lambda: [0.0] * 6)
    grip_force: float = 20.0  # N, normal force of each finger on the held object
    gel_shear: GelShearParams = field(default_factory=GelShearParams)
    # Differential IK.
    diff_ik_rate_hz: float = 200.0
    max_tcp_speed: float = 0.10  # m/s clamp on the commanded TCP translational speed
    max_tcp_angular_speed: float = 0.5  # rad/s
    # Use Drake's drake_models Panda meshes for the arm's visuals (needs them installed).
    use_drake_models_meshes: bool = False

    def validate(self) -> None:
        if len(self.kp) != 7 or len(self.kd) != 7:
            raise ConfigError(f"robot.kp and robot.kd need 7 values each, got {len(self.kp)} and {len(self.kd)}")
        if len(self.tcp_stiffness) != 6 or any(not (k >= 0 and math.isfinite(k)) for k in self.tcp_stiffness):
            raise ConfigError(f"robot.tcp_stiffness needs 6 non-negative values, got {self.tcp_stiffness}")
        _check_positive("robot.grip_force", self.grip_force)
        self.gel_shear.validate()
        if self.grip_force > 70.0:
            raise ConfigError(f"robot.grip_force={self.grip_force} N exceeds the Panda hand's continuous 70 N")
        _check_positive("robot.diff_ik_rate_hz", self.diff_ik_rate_hz)


@dataclass
class CameraParams:
    """Third-person RGB camera (RgbdSensor on RenderEngineVtk)."""

    enabled: bool = True
    width: int = 320
    height: int = 240
    fps: float = 10.0  # the paper records at 60 Hz; the policy consumes 10 Hz
    fov_y_deg: float = 30.0
    # Camera position and the point it looks at, in W (m). It faces the robot across
    # the workspace from behind and to the left of the base (about 40 deg off its x
    # axis, so offsets along x and y both move the object across the image), 20 deg
    # above the rim, low enough that the base's back and left walls hide the pocket,
    # and framed on the workspace (about 5 mm per pixel at the quick preset's 64 x 48
    # frames: the whole robot at 45 deg left the peg a pixel or two wide there).
    position: list[float] = field(default_factory=lambda: [0.85, 0.30, 0.30])
    target: list[float] = field(default_factory=lambda: [0.50, 0.0, 0.12])

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"camera resolution must be positive, got {self.width}x{self.height}")
        _check_positive("camera.fps", self.fps)


@dataclass
class PackingParams:
    """The dense-packing task."""

    base: str = "hard_slanted"
    step: float = 0.0005  # m per action per axis per 10 Hz tick (authors' code)
    # Random start: TCP offset above the pocket centre (m), uniform in these ranges.
    start_xy_range: float = 0.020
    start_height_range: list[float] = field(default_factory=lambda: [0.015, 0.035])  # peg tip above rim
    time_limit: float = 40.0  # s of simulated time
    force_limit: float = 25.0  # N on the held object from the scene: "excessive force"
    slip_limit: float = 0.012  # m the object may slide in the grasp before it counts as lost
    # The object tilted further in the grasp: knocked askew, a failure. The expert tilts the peg
    # by at most 2.6 deg (pushing through the sponge; 0.3 deg on the flat bumps; 40
    # demonstrations, docs/reproduce.md session 25); pushing on a rigid bump turns it further
    # (10 deg until session 25, which let a blind 21 N push tip the peg off a shelf's edge).
    tilt_limit_deg: float = 5.0

    def validate(self) -> None:
        if self.base not in g.PACKING_BASES:
            raise ConfigError(f"unknown packing base {self.base!r}; allowed: {', '.join(g.PACKING_BASES)}")
        _check_positive("packing.step", self.step)
        _check_positive("packing.time_limit", self.time_limit)
        _check_positive("packing.force_limit", self.force_limit)


@dataclass
class BeadParams:
    """The reduced-order bead model of the pouring task (docs/pouring.md)."""

    diameter: float = g.BEAD_DIAMETER  # m
    bead_mass: float = g.BEAD_MASS  # kg per bead (1.31 mg: 1 mm glass)
    bulk_density: float = g.BEAD_BULK_DENSITY  # kg/m^3 of the packed beads
    repose_deg: float = g.BEAD_REPOSE_DEG  # angle of repose of the free surface
    beverloo_c: float = 0.58  # Beverloo discharge coefficient C
    beverloo_k: float = 1.4  # Beverloo empty-annulus coefficient k (D_eff - k d)
    exit_speed_factor: float = 0.5  # stream exit speed = factor * sqrt(g D_eff)
    update_period: float = 0.01  # s, bead-model step (the microphone's block period)
    # Sound of the beads landing in the fixed cup (microphone external excitation).
    impulse_spread: float = 0.3  # relative std of the per-bead impulses
    body_gain: float = 1.0  # weight on the fixed cup's own modes
    speed_of_sound: float = 343.0  # m/s, air column c / (4 (L + end_correction r))
    end_correction: float = 0.61
    air_column_loss_factor: float = 0.04  # eta of the air-column resonance
    air_column_gain: float = 30.0  # its amplitude per unit impulse (cup modes: ~10)

    def validate(self) -> None:
        for name in ("diameter", "bead_mass", "bulk_density", "beverloo_c", "exit_speed_factor",
                     "update_period", "speed_of_sound"):
            _check_positive(f"pouring.beads.{name}", getattr(self, name))
        for name in ("beverloo_k", "impulse_spread", "body_gain", "end_correction", "air_column_gain"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"pouring.beads.{name} must be a number >= 0, got {v!r}")
        if not (0 < self.repose_deg < 60):
            raise ConfigError(f"pouring.beads.repose_deg={self.repose_deg!r} must be in (0, 60) degrees")
        if not (0 < self.air_column_loss_factor < 2):
            raise ConfigError(f"pouring.beads.air_column_loss_factor={self.air_column_loss_factor!r} "
                              "must be in (0, 2)")


PLACEMENT_JITTER_MAX = 0.03  # m: the fixed cup's re-placement between demonstrations, at most


@dataclass
class PouringParams:
    """The pouring task: 1 mm beads from the held cup into the fixed cup on a scale."""

    initial_mass_g: float = 100.0  # g of beads in the held cup at the start (paper: 60 or 100)
    target_mass_g: float = 40.0  # g to pour into the fixed cup
    # Actions (x, phi) per 10 Hz tick (authors' code): x 0.5 mm; phi +0.004 (pour) / -0.0012 (back).
    step_x: float = 0.0005  # m
    step_phi_plus: float = 0.004  # rad
    step_phi_minus: float = 0.0012  # rad
    # What phi rotates about (the axis is W y): "lip", a point on the held cup's pouring
    # lip, as people pour (the stream's origin stays put while the cup tilts), or "tcp".
    rotation_pivot: str = "lip"
    # Episode start: the held cup tilted (rad about W y, lip towards +x) and short of the
    # fixed cup along x; uniform in these ranges.
    start_tilt_deg_range: list[float] = field(default_factory=lambda: [37.0, 40.0])
    start_offset_range: list[float] = field(default_factory=lambda: [-0.025, -0.010])  # m along W x
    # Test trials: the fixed cup (with its scale) shifted along W x by +-U(range) m.
    test_trial: bool = False
    test_shift_range: list[float] = field(default_factory=lambda: [0.005, 0.015])
    # Other episodes (demonstrations): the fixed cup placed at U(-jitter, jitter) m along W x
    # from its training position, as a person puts it back after emptying it between
    # demonstrations (0: exactly the same place every time, which a simulation, unlike a
    # lab, can do: policies then learn the absolute position and miss a shifted test cup).
    placement_jitter: float = 0.0
    # Electronic scale under the fixed cup: first-order lag and display resolution.
    scale_lag: float = 0.4  # s, time constant
    scale_resolution: float = 0.1  # g
    # The held cup's mass and centre of mass follow the bead model at this rate.
    mass_update_rate_hz: float = 50.0
    # End of an episode: no bead left the cup or was in flight for settle_time, and the
    # cup is tilted back return_margin_deg below the tilt at which flow would start again.
    settle_time: float = 0.5  # s
    return_margin_deg: float = 1.0
    success_tolerance: float = 2.0  # g: |poured - target| within this counts as success
    time_limit: float = 60.0  # s of simulated time
    slip_limit: float = 0.012  # m the cup may slide in the grasp before it counts as dropped
    beads: BeadParams = field(default_factory=BeadParams)

    @property
    def capacity(self) -> float:
        """Bead mass (g) that fills the held cup to its rim."""
        return g.cup_capacity_g(g.HELD_CUP_RADIUS, g.HELD_CUP_HEIGHT)

    def validate(self) -> None:
        cap = self.capacity
        m0 = self.initial_mass_g
        if not (isinstance(m0, (int, float)) and math.isfinite(m0) and 0 < m0 <= cap):
            raise ConfigError(f"pouring.initial_mass_g={m0!r} g is out of range: allowed (0, {cap:.1f}] g "
                              f"({cap:.1f} g fill the held cup to its rim)")
        t = self.target_mass_g
        if not (isinstance(t, (int, float)) and math.isfinite(t) and 0 < t <= m0):
            raise ConfigError(f"pouring.target_mass_g={t!r} g is out of range: allowed (0, {m0:g}] g "
                              "(at most the initial mass)")
        fixed_cap = g.cup_capacity_g(g.FIXED_CUP_RADIUS, g.FIXED_CUP_HEIGHT)
        if t > fixed_cap:
            raise ConfigError(f"pouring.target_mass_g={t!r} g exceeds the fixed cup's capacity {fixed_cap:.1f} g")
        if self.rotation_pivot not in ("lip", "tcp"):
            raise ConfigError(f"pouring.rotation_pivot={self.rotation_pivot!r} is unknown; allowed: lip, tcp")
        for name in ("step_x", "step_phi_plus", "step_phi_minus", "scale_lag", "scale_resolution",
                     "mass_update_rate_hz", "settle_time", "success_tolerance", "time_limit", "slip_limit"):
            _check_positive(f"pouring.{name}", getattr(self, name))
        for name, lo, hi in (("start_tilt_deg_range", 0.0, 80.0), ("start_offset_range", -0.05, 0.05),
                             ("test_shift_range", 0.0, 0.03)):
            r = getattr(self, name)
            if len(r) != 2 or not (lo <= r[0] <= r[1] <= hi):
                raise ConfigError(f"pouring.{name}={r!r} must be [low, high] with {lo} <= low <= high <= {hi}")
        j = self.placement_jitter
        if not (isinstance(j, (int, float)) and 0.0 <= j <= PLACEMENT_JITTER_MAX):
            raise ConfigError(f"pouring.placement_jitter={j!r} m must be in [0, {PLACEMENT_JITTER_MAX:g}]")
        if self.return_margin_deg < 0:
            raise ConfigError(f"pouring.return_margin_deg={self.return_margin_deg!r} must be >= 0")
        self.beads.validate()


def _validate_sensor(section: str, sensor) -> None:
    """A sensor config's own validation, reported as a ConfigError under its section."""
    try:
        sensor.validate()
    except ValueError as e:
        raise ConfigError(f"{section}.sensor: {e}") from None


@dataclass
class GelSightParams:
    """The two fingertip GelSight sensors (``gelsight_left``, ``gelsight_right``)."""

    enabled: bool = True
    sensor: GelSightConfig = field(default_factory=GelSightConfig)  # both pads; seeds differ

    def validate(self) -> None:
        _validate_sensor("gelsight", self.sensor)


@dataclass
class MicrophoneParams:
    """The contact microphone on the task's object of interest (packing base; receiving cup)."""

    enabled: bool = True
    sensor: ContactMicrophoneConfig = field(default_factory=ContactMicrophoneConfig)

    def validate(self) -> None:
        _validate_sensor("microphone", self.sensor)


@dataclass
class RecordingParams:
    """What an EpisodeRecorder stores (mulsa_drake.data)."""

    # GelSight images and pressure maps are stored at this rate (the policy reads
    # 10 Hz); markers and wrenches at the sensor's full rate. Must divide it.
    tactile_image_hz: float = 10.0

    def validate(self) -> None:
        _check_positive("recording.tactile_image_hz", self.tactile_image_hz)


@dataclass
class Scenario:
    """Everything needed to build a station and run an episode of a task."""

    task: str = "packing"
    plant: PlantParams = field(default_factory=PlantParams)
    robot: RobotParams = field(default_factory=RobotParams)
    camera: CameraParams = field(default_factory=CameraParams)
    gelsight: GelSightParams = field(default_factory=GelSightParams)
    microphone: MicrophoneParams = field(default_factory=MicrophoneParams)
    recording: RecordingParams = field(default_factory=RecordingParams)
    packing: PackingParams = field(default_factory=PackingParams)
    pouring: PouringParams = field(default_factory=PouringParams)
    policy_rate_hz: float = 10.0

    def validate(self) -> "Scenario":
        if self.task not in TASKS:
            raise ConfigError(f"unknown task {self.task!r}; allowed: {', '.join(TASKS)}")
        self.plant.validate()
        self.robot.validate()
        self.camera.validate()
        self.gelsight.validate()
        self.microphone.validate()
        self.recording.validate()
        if self.gelsight.enabled:
            rate = self.gelsight.sensor.frame_rate_hz
            ratio = rate / self.recording.tactile_image_hz
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ConfigError(
                    f"recording.tactile_image_hz={self.recording.tactile_image_hz} must divide the GelSight frame "
                    f"rate {rate:g} Hz (gelsight.sensor.update_rate_hz / frame_stride)")
        self.packing.validate()
        self.pouring.validate()
        _check_positive("policy_rate_hz", self.policy_rate_hz)
        return self


def _field_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _check_keys(data: Any, cls, where: str) -> None:
    """Reject unknown keys with a message naming them and the allowed ones."""
    if not isinstance(data, dict):
        return
    hints = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in hints:
            raise ConfigError(
                f"unknown key {where}{key!r}; allowed keys: {', '.join(_field_names(cls))}"
            )
        sub = hints[key].default_factory if hints[key].default_factory is not dataclasses.MISSING else None
        if sub is not None and dataclasses.is_dataclass(sub()):
            _check_keys(value, type(sub()), f"{where}{key}.")


def load_scenario(path: str | Path | None = None, *, data: str | None = None) -> Scenario:
    """Loads a Scenario from a YAML file (or string); missing keys keep their defaults."""
    import yaml

    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"scenario file {str(path)!r} does not exist")
        text = path.read_text()
    else:
        text = data or "{}"
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        where = str(path) if path else "scenario"
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"malformed YAML in {where}{at}: {problem}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"a scenario must be a YAML mapping, got {type(raw).__name__}")
    _check_keys(raw, Scenario, "")
    try:
        scenario = yaml_load_typed(schema=Scenario, data=text or "{}", allow_schema_with_no_yaml=True)
    except Exception as e:  # yaml_load_typed raises RuntimeError on type errors
        raise ConfigError(f"invalid scenario {str(path) if path else ''}: {e}") from None
    return scenario.validate()


def dump_scenario(scenario: Scenario) -> str:
    return yaml_dump_typed(scenario)
