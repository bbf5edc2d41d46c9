"""Reduced-order model of 1 mm beads poured from the held cup into the fixed cup.

40 g of 1 mm glass beads are ~30,000 grains: far too many for free bodies. The bead
model (docs/pouring.md has the derivation and the numbers) keeps four masses in the
Context and moves them at a fixed rate (10 ms, the microphone's block):

* **held cup** (mass ``m_h``): the bed is bounded by a plane free surface inside a
  cylinder (radius r, depth h, frame O at the inner bottom centre, +z the axis). While
  the cup's tilt theta is below the angle of repose alpha the surface keeps its filling
  orientation (flat in the cup); beyond it the surface avalanches and stays at alpha to
  the horizontal, i.e. at beta = theta - alpha to the cup's cross-section, sloping down
  towards the lip. Its height follows from the volume m_h / rho_b (tabulated). The
  surface reaches the lip at the *threshold tilt* theta*(m_h): the fuller the cup, the
  smaller theta*.
* **flow**: the beads above the lip (height e of the surface above the rim at the lip)
  leave through the part of the mouth they cover, a circular segment of depth
  s = e / tan(beta); its hydraulic diameter is the opening D_eff and the mass flow is
  Beverloo's  W = C rho_b sqrt(g) (D_eff - k d)^2.5  (zero for D_eff <= k d).
* **in flight**: each step's outflow leaves the lip with speed c_v sqrt(g D_eff) down
  the surface slope, falls ballistically, and is queued with its landing time; it lands
  in the fixed cup if it crosses the rim plane inside the rim, else on the table
  (spilled).
* **fixed cup** (landed) and **spilled** masses. The scale weighs the landed beads
  plus the momentum flux of the landing stream (an hourglass on a scale).

Mass is conserved exactly: held + in flight + landed + spilled = initial.

The landing stream drives the contact microphone through its ``external_excitation``
input: Poisson bead impacts (rate = landing flow / bead mass, impulse = bead mass x
impact speed) on the fixed cup's modes plus the air column above the fill, a closed-open
pipe f = c / (4 (L + 0.61 r)) whose pitch rises as the cup fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from mulsa_drake import geometry as g

GRAVITY = 9.81
_MAX_BETA_DEG = 85.0  # the surface tilt in the cup is capped here (theta up to alpha + 85 deg)
_QUEUE = 64  # in-flight slots (64 x 10 ms: longer falls are landed early; never happens here)


# --------------------------------------------------------------------------------------
# The bed in the held cup


@lru_cache(maxsize=8)
def _bed_tables(radius: float, height: float, n_beta: int = 171, de: float = 2e-4, strips: int = 256):
    """V, first moments (about O) of the bed under the plane whose height at the lip side
    (x = +r) is ``e_l`` and whose tilt in the cup is beta, on a (beta, e_l) grid."""
    betas = np.radians(np.linspace(0.0, _MAX_BETA_DEG, n_beta))
    e_grid = np.arange(0.0, height + 0.03 + de / 2, de)
    x = (np.arange(strips) + 0.5) / strips * 2 * radius - radius
    dx = 2 * radius / strips
    w = 2.0 * np.sqrt(np.maximum(radius * radius - x * x, 0.0)) * dx
    V = np.empty((n_beta, e_grid.size))
    Mx = np.empty_like(V)
    Mz = np.empty_like(V)
    for i, b in enumerate(betas):
        col = np.maximum(e_grid[:, None] - (radius - x[None, :]) * math.tan(b), 0.0)  # (ne, strips)
        V[i] = col @ w
        Mx[i] = col @ (w * x)
        Mz[i] = 0.5 * (col * col) @ w
    j_rim = int(round(height / de))
    return betas, e_grid, V, Mx, Mz, j_rim


@dataclass
class BedState:
    """The bed in the held cup for a given mass and tilt (lengths m, angles rad)."""

    beta: float  # surface tilt relative to the cup's cross-section
    excess: float  # e: height of the surface above the rim at the lip (<= 0: no flow)
    com_O: np.ndarray  # bead centre of mass in O's lip plane: (along the lip direction, 0, up the axis)
    opening: float  # D_eff, the hydraulic diameter of the mouth segment under the surface
    excess_volume: float  # bead volume above the surface that just reaches the lip


class CupBed:
    """Geometry of a bead bed with a plane free surface in a cylindrical cup."""

    def __init__(self, radius: float, height: float, repose_rad: float):
        self.radius = float(radius)
        self.height = float(height)
        self.repose = float(repose_rad)
        (self._betas, self._e, self._V, self._Mx, self._Mz, self._j_rim) = _bed_tables(self.radius, self.height)
        self._cap = self._V[:, self._j_rim].copy()  # volume whose surface just reaches the lip
        self._dbeta = self._betas[1] - self._betas[0]

    @property
    def volume(self) -> float:
        return math.pi * self.radius ** 2 * self.height

    def beta_of(self, tilt: float) -> float:
        return min(max(0.0, tilt - self.repose), self._betas[-1])

    def capacity(self, tilt: float) -> float:
        """Bead volume (m^3) the cup holds at this tilt before beads flow over the lip."""
        b = self.beta_of(tilt)
        return float(np.interp(b, self._betas, self._cap))

    def threshold_tilt(self, volume: float) -> float:
        """The tilt (rad) at which the surface of ``volume`` m^3 of beads reaches the lip."""
        if volume <= self._cap[-1]:
            return self.repose + float(self._betas[-1])
        b = float(np.interp(volume, self._cap[::-1], self._betas[::-1]))
        return self.repose + b

    def state(self, volume: float, tilt: float) -> BedState:
        b = self.beta_of(tilt)
        u = b / self._dbeta
        i = min(int(u), len(self._betas) - 2)
        f = u - i
        e_l = 0.0
        mx = mz = 0.0
        for row, wgt in ((i, 1.0 - f), (i + 1, f)):
            if wgt == 0.0:
                continue
            Vr = self._V[row]
            el = float(np.interp(volume, Vr, self._e))
            e_l += wgt * el
            mx += wgt * float(np.interp(el, self._e, self._Mx[row]))
            mz += wgt * float(np.interp(el, self._e, self._Mz[row]))
        excess = e_l - self.height
        com = np.array([mx / volume, 0.0, mz / volume]) if volume > 1e-12 else np.zeros(3)
        cap = float(np.interp(b, self._betas, self._cap))
        opening = 0.0
        if excess > 0.0 and b > 1e-6:
            opening = segment_hydraulic_diameter(self.radius, excess / math.tan(b))
        elif excess > 0.0:
            opening = 2.0 * self.radius
        return BedState(beta=b, excess=excess, com_O=com, opening=opening,
                        excess_volume=max(0.0, volume - cap))


def segment_hydraulic_diameter(radius: float, depth: float) -> float:
    """4 A / P of the circular segment of ``depth`` (from the rim inwards) of a circle."""
    s = min(max(depth, 0.0), 2.0 * radius)
    if s <= 0.0:
        return 0.0
    r = radius
    a = math.acos(max(-1.0, min(1.0, (r - s) / r)))
    half_chord = math.sqrt(max(0.0, 2 * r * s - s * s))
    area = r * r * a - (r - s) * half_chord
    perimeter = 2 * r * a + 2 * half_chord
    return 4.0 * area / perimeter


def beverloo_rate(opening: float, params) -> float:
    """Beverloo mass flow (kg/s) through an opening of hydraulic diameter ``opening`` (m)."""
    d = opening - params.beverloo_k * params.diameter
    if d <= 0.0:
        return 0.0
    return params.beverloo_c * params.bulk_density * math.sqrt(GRAVITY) * d ** 2.5


def air_column_frequency(params, fill_height: float) -> float:
    """Closed-open pipe resonance of the air above the fill in the fixed cup (Hz)."""
    L = max(g.FIXED_CUP_HEIGHT - fill_height, 0.0)
    return params.speed_of_sound / (4.0 * (L + params.end_correction * g.FIXED_CUP_RADIUS))


def fill_height(landed_kg: float, params) -> float:
    """Height (m) of the beads in the fixed cup."""
    return landed_kg / (params.bulk_density * math.pi * g.FIXED_CUP_RADIUS ** 2)


def held_bed(params) -> CupBed:
    return CupBed(g.HELD_CUP_RADIUS, g.HELD_CUP_HEIGHT, math.radians(params.repose_deg))


class OutflowModel:
    """The held cup's outflow law alone (no fall, no fixed cup): for tests and for the
    scripted expert's prediction of how much more will leave the cup."""

    def __init__(self, params):
        self.params = params
        self.bed = held_bed(params)
        self.rho = params.bulk_density

    def rate(self, held_kg: float, tilt: float) -> float:
        """Mass flow (kg/s) leaving the cup at this held mass and tilt."""
        if held_kg <= 0.0:
            return 0.0
        st = self.bed.state(held_kg / self.rho, tilt)
        if st.excess <= 0.0:
            return 0.0
        return beverloo_rate(st.opening, self.params)

    def step(self, held_kg: float, tilt: float, dt: float) -> float:
        """Mass (kg) that leaves the cup in one step of ``dt``."""
        if held_kg <= 0.0:
            return 0.0
        st = self.bed.state(held_kg / self.rho, tilt)
        if st.excess <= 0.0:
            return 0.0
        w = beverloo_rate(st.opening, self.params)
        # Never more than the beads above the lip (no overshoot of the explicit step).
        return min(w * dt, st.excess_volume * self.rho, held_kg)

    def threshold_tilt(self, held_kg: float) -> float:
        return self.bed.threshold_tilt(held_kg / self.rho)

    def simulate(self, held_kg: float, tilts, dt: float) -> np.ndarray:
        """Outflow (kg) per step for a tilt trajectory sampled every ``dt``."""
        out = np.zeros(len(tilts))
        m = held_kg
        for i, th in enumerate(tilts):
            dm = self.step(m, float(th), dt)
            out[i] = dm
            m -= dm
        return out


# --------------------------------------------------------------------------------------
# The Drake systems


# Discrete state layout of BeadFlow (one vector).
_HELD, _LANDED, _SPILLED, _OUTFLOW, _LANDFLOW, _TILT, _T_ACTIVE, _LOAD, _STEP = range(9)
_COM = slice(9, 12)  # bead centre of mass in O (m)
_LIP = slice(12, 15)  # lip point in W
_CROSS = slice(15, 18)  # where the stream crosses the fixed cup's rim plane (or lands), in W
_SURF = slice(18, 21)  # (surface height at the lip side e_l, beta, lip azimuth in O)
_EXC = slice(21, 29)  # the microphone excitation (8)
_OPEN = 29  # opening D_eff
_Q0 = 30  # queue: masses, landing times, inside flags, impact speeds (_QUEUE each)
_SIZE = _Q0 + 4 * _QUEUE


class BeadFlow(LeafSystem):
    """The bead model as a Drake system (see the module docstring).

    Input ``body_poses`` (the plant's). Outputs (all from the discrete state, updated
    every ``params.update_period``): ``held_g``, ``in_flight_g``, ``landed_g``,
    ``spilled_g`` (1 each, g), ``outflow_g_per_s`` (leaving the held cup),
    ``landing_flow_g_per_s`` (landing in the fixed cup), ``tilt`` (rad, the held cup's
    axis from the vertical), ``scale_load_g`` (what the scale's load cell feels: landed
    beads + stream momentum flux / g), ``excitation`` (8, the microphone's
    ``external_excitation``: see ``mulsa_drake.sensors.microphone.ExternalExcitation``).
    """

    def __init__(self, params, held_body_index: int, fixed_body_index: int, initial_mass_g: float):
        super().__init__()
        self.params = params
        self._held = int(held_body_index)
        self._fixed = int(fixed_body_index)
        self._dt = float(params.update_period)
        self._model = OutflowModel(params)
        self.bed = self._model.bed
        self._rho = params.bulk_density
        self._initial_kg = initial_mass_g * 1e-3
        self._lip_r = g.HELD_CUP_RADIUS + g.CUP_WALL
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        x0 = np.zeros(_SIZE)
        x0[_HELD] = self._initial_kg
        x0[_T_ACTIVE] = -1.0
        self._x = self.DeclareDiscreteState(x0)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)
        deps = {self.xd_ticket()}

        def scalar(name, fn):
            self.DeclareVectorOutputPort(name, 1, lambda c, o: o.SetAtIndex(0, fn(self._xv(c))),
                                         prerequisites_of_calc=deps)

        scalar("held_g", lambda x: 1e3 * x[_HELD])
        scalar("in_flight_g", lambda x: 1e3 * x[_Q0:_Q0 + _QUEUE].sum())
        scalar("landed_g", lambda x: 1e3 * x[_LANDED])
        scalar("spilled_g", lambda x: 1e3 * x[_SPILLED])
        scalar("outflow_g_per_s", lambda x: 1e3 * x[_OUTFLOW])
        scalar("landing_flow_g_per_s", lambda x: 1e3 * x[_LANDFLOW])
        scalar("tilt", lambda x: x[_TILT])
        scalar("scale_load_g", lambda x: 1e3 * x[_LOAD])
        self.DeclareVectorOutputPort("excitation", 8, self._calc_excitation, prerequisites_of_calc=deps)

    # ------------------------------------------------------------------ helpers
    def _xv(self, context) -> np.ndarray:
        return context.get_discrete_state(self._x).get_value()

    def set_initial_mass(self, context, mass_g: float) -> None:
        """Resets the model: ``mass_g`` in the held cup, nothing elsewhere."""
        x = np.zeros(_SIZE)
        x[_HELD] = mass_g * 1e-3
        x[_T_ACTIVE] = -1.0
        context.get_mutable_discrete_state(self._x).SetFromVector(x)

    def masses_g(self, context) -> dict:
        x = self._xv(context)
        return {"held": 1e3 * x[_HELD], "in_flight": 1e3 * x[_Q0:_Q0 + _QUEUE].sum(),
                "landed": 1e3 * x[_LANDED], "spilled": 1e3 * x[_SPILLED]}

    def last_activity_time(self, context) -> float:
        """Sim time of the last update at which beads were leaving the cup or in flight (-1: never)."""
        return float(self._xv(context)[_T_ACTIVE])

    def bead_com_O(self, context) -> np.ndarray:
        return self._xv(context)[_COM].copy()

    def visual_state(self, context) -> dict:
        """What the Meshcat illustration draws (stream, surface in the held cup, level)."""
        x = self._xv(context)
        return {"lip_W": x[_LIP].copy(), "cross_W": x[_CROSS].copy(), "outflow": x[_OUTFLOW],
                "surface": x[_SURF].copy(), "landed": x[_LANDED], "held": x[_HELD],
                "in_flight": x[_Q0:_Q0 + _QUEUE].sum()}

    def _calc_excitation(self, context, output: BasicVector):
        output.SetFromVector(self._xv(context)[_EXC])

    @staticmethod
    def tilt_and_lip(X_WO: RigidTransform) -> tuple[float, np.ndarray]:
        """The cup's tilt (rad) and the unit lip direction in O's xy plane (lowest rim point)."""
        R = X_WO.rotation().matrix()
        up_O = R[2, :]  # world +z in O
        hor = math.hypot(up_O[0], up_O[1])
        tilt = math.atan2(hor, up_O[2])
        lip = np.array([-up_O[0] / hor, -up_O[1] / hor]) if hor > 1e-9 else np.array([1.0, 0.0])
        return tilt, lip

    # ------------------------------------------------------------------ update
    def _update(self, context, discrete_state):
        p = self.params
        x = self._xv(context).copy()
        t = context.get_time()
        dt = self._dt
        poses = self.get_input_port().Eval(context)
        X_WO, X_WF = poses[self._held], poses[self._fixed]
        q_m = x[_Q0:_Q0 + _QUEUE]
        q_t = x[_Q0 + _QUEUE:_Q0 + 2 * _QUEUE]
        q_in = x[_Q0 + 2 * _QUEUE:_Q0 + 3 * _QUEUE]
        q_v = x[_Q0 + 3 * _QUEUE:_Q0 + 4 * _QUEUE]

        # 1. Landings due by now.
        due = (q_m > 0.0) & (q_t <= t + 1e-9)
        m_in = float(q_m[due & (q_in > 0.5)].sum())
        mv_in = float((q_m * q_v)[due & (q_in > 0.5)].sum())
        x[_LANDED] += m_in
        x[_SPILLED] += float(q_m[due & (q_in <= 0.5)].sum())
        q_m[due] = 0.0

        # 2. The bed in the held cup and the outflow of this step.
        tilt, lip = self.tilt_and_lip(X_WO)
        held = x[_HELD]
        V = held / self._rho
        st = self.bed.state(V, tilt) if held > 0 else None
        dm = 0.0
        if st is not None and st.excess > 0.0:
            w = beverloo_rate(st.opening, p)
            dm = min(w * dt, st.excess_volume * self._rho, held)
        x[_HELD] = held - dm
        x[_OUTFLOW] = dm / dt
        x[_TILT] = tilt
        x[_OPEN] = st.opening if st is not None else 0.0
        if st is not None:
            c = st.com_O
            x[_COM] = [c[0] * lip[0], c[0] * lip[1], c[2]]
            x[_SURF] = [st.excess + g.HELD_CUP_HEIGHT, st.beta, math.atan2(lip[1], lip[0])]
        else:
            x[_COM] = 0.0

        # 3. The stream: exit at the lip, ballistic fall, inside the fixed cup or spilled.
        p_lip = X_WO @ np.array([self._lip_r * lip[0], self._lip_r * lip[1], g.HELD_CUP_HEIGHT])
        x[_LIP] = p_lip
        u = X_WO.rotation().matrix() @ np.array([lip[0], lip[1], 0.0])
        uh = np.array([u[0], u[1], 0.0])
        n = np.linalg.norm(uh)
        uh = uh / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        a = math.radians(p.repose_deg)
        v0 = p.exit_speed_factor * math.sqrt(GRAVITY * max(x[_OPEN], 0.0))
        v0_W = v0 * (math.cos(a) * uh - math.sin(a) * np.array([0.0, 0.0, 1.0]))
        c_F = X_WF.translation()
        z_rim = c_F[2] + g.FIXED_CUP_HEIGHT
        z_fill = c_F[2] + fill_height(x[_LANDED], p)
        if p_lip[2] > z_rim:  # where the stream crosses the rim plane
            p_cross = p_lip + v0_W * _fall_time(p_lip[2], v0_W[2], z_rim)
            p_cross[2] = z_rim
        else:  # the lip is below the rim: in if it is over the opening
            p_cross = p_lip.copy()
        r_in = g.FIXED_CUP_RADIUS - p.diameter
        inside = math.hypot(p_cross[0] - c_F[0], p_cross[1] - c_F[1]) <= r_in
        if inside:
            t_fall = _fall_time(p_lip[2], v0_W[2], z_fill)
            v_imp = math.sqrt(v0 * v0 + 2 * GRAVITY * max(0.0, p_lip[2] - z_fill))
        else:
            t_fall = _fall_time(p_lip[2], v0_W[2], 0.0)
            v_imp = 0.0
        x[_CROSS] = p_cross
        if dm > 0.0:
            k = int(round(x[_STEP])) % _QUEUE
            if q_m[k] > 0.0:  # slot still in flight after _QUEUE steps: land it now
                if q_in[k] > 0.5:
                    x[_LANDED] += q_m[k]
                else:
                    x[_SPILLED] += q_m[k]
            q_m[k], q_t[k], q_in[k], q_v[k] = dm, t + t_fall, 1.0 if inside else 0.0, v_imp
        x[_STEP] += 1

        # 4. Landing flow, scale load, sound.
        flow_in = m_in / dt
        v_mean = mv_in / m_in if m_in > 0 else 0.0
        x[_LANDFLOW] = flow_in
        x[_LOAD] = x[_LANDED] + flow_in * v_mean / GRAVITY
        if dm > 0.0 or q_m.any():
            x[_T_ACTIVE] = t
        f_air = air_column_frequency(p, fill_height(x[_LANDED], p))
        x[_EXC] = [flow_in / p.bead_mass, p.bead_mass * v_mean, p.impulse_spread, p.body_gain,
                   f_air, p.air_column_loss_factor, p.air_column_gain, 0.0]
        discrete_state.get_mutable_vector(self._x).SetFromVector(x)


def _fall_time(z0: float, vz0: float, z1: float) -> float:
    """Time for a ballistic fall from height z0 (vertical speed vz0) to z1 (0 if z0 <= z1)."""
    h = z0 - z1
    if h <= 0.0:
        return 0.0
    return (vz0 + math.sqrt(vz0 * vz0 + 2 * GRAVITY * h)) / GRAVITY


class ElectronicScale(LeafSystem):
    """The scale under the fixed cup: a first-order lag and a display resolution.

    Input ``load_g`` (what the load cell feels, in grams-force, tared with the empty cup);
    output ``mass_g`` = the filtered reading rounded to ``resolution`` g. The filter runs
    at ``update_period`` with the exact discretisation y += (1 - exp(-dt / lag)) (u - y).
    """

    def __init__(self, lag: float, resolution: float, update_period: float = 0.01):
        super().__init__()
        self._alpha = 1.0 - math.exp(-update_period / lag)
        self._res = float(resolution)
        self.lag, self.resolution = float(lag), float(resolution)
        self.DeclareVectorInputPort("load_g", 1)
        self._y = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(update_period, 0.0, self._update)
        self.DeclareVectorOutputPort("mass_g", 1, self._calc, prerequisites_of_calc={self.xd_ticket()})

    def reset(self, context) -> None:
        context.get_mutable_discrete_state(self._y).SetFromVector([0.0])

    def _update(self, context, discrete_state):
        y = context.get_discrete_state(self._y).GetAtIndex(0)
        u = self.get_input_port().Eval(context)[0]
        discrete_state.get_mutable_vector(self._y).SetAtIndex(0, y + self._alpha * (u - y))

    def _calc(self, context, output):
        y = context.get_discrete_state(self._y).GetAtIndex(0)
        output.SetAtIndex(0, round(y / self._res) * self._res)
