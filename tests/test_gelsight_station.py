"""GelSight in the packing station: what the two pads feel on the real bumps (GelSight issue).

Every episode here is a short push in the full station (Panda, gel pads, peg held by friction,
SAP at 2 ms, both sensors at 30 Hz): the peg starts 1-3 mm above the bump (the start offset in
x and y is drawn from the seed), stands still for 0.5 s (the sensor sample at 0.5 s is the
episode's reference, like the first frame of the learning pipeline), then descends at 0.5 mm
per 10 Hz tick until the contact has built up. Every sensor sample (30 Hz) is read from the
station's exported ports by an episode observer, right after it is taken; the pose of the peg
in the grasp comes from the plant at the same instant.

The grasp starts at its settled finger opening (measured once per module by holding the peg
still for 5 s). From the task's own start (1 mm preload) the fingers keep closing for seconds
at a constant 20 N, and the pressure stripe widens (peak pressure 157 kPa at 0.1 s, 129 kPa
after 6 s); that drift would swamp the small changes the bumps make (see docs/gelsight.md,
"In the packing station").

The "load" a pad set feels is the sensor's own reading: the change of the force along the
finger (x_S) summed over both pads' ``contact_wrench``, i.e. how much of the peg's support the
grasp hands over to the bump.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform

from mulsa_drake import geometry as g
from mulsa_drake.config import Scenario
from mulsa_drake.policies import ActionSequencePolicy
from mulsa_drake.sensors.gelsight_render import tactile_difference_image
from mulsa_drake.station import build_station
from mulsa_drake.tasks import packing
from mulsa_drake.tasks.common import EpisodeLoop, Outcome

SIDES = ("left", "right")
SETTLE_TICKS = 5  # policy ticks (0.5 s) standing still before the descent
TACTILE_INPUT_WH = (80, 60)  # the authors' tactile input size (FACTS.md): compare what a policy sees


# The TCP held sideways and in roll / pitch (robot.tcp_stiffness, see test_station.py) for the
# pushes with the gels' shear compliance (section 2b).
HOLD_TCP = [1500.0, 1500.0, 0.0, 8e4, 8e4, 0.0]


def _scenario(base: str, gel_shear: bool = False) -> Scenario:
    """The packing station on `base`; `gel_shear` turns on the gels' shear compliance
    (robot.gel_shear) and holds the TCP (HOLD_TCP)."""
    sc = Scenario()
    sc.packing.base = base
    sc.camera.enabled = False
    sc.microphone.enabled = False  # not needed to feel the bumps; saves time
    if gel_shear:
        sc.robot.gel_shear.enabled = True
        sc.robot.tcp_stiffness = list(HOLD_TCP)
    return sc.validate()


def _bump_top_depth(base: str, dx: float) -> float:
    """Depth below the rim (m) of the highest bump point under a peg centred dx from the pocket
    centre (for the slanted bases the slope rises towards -x, the peg's -x edge touches first)."""
    if base in ("back_flat", "left_flat"):
        return g.BUMP_DEPTH
    return g.SLOPE_OFFSET + max(g.SLOPE_X_HIGH, dx - g.PEG_RADIUS)


@dataclass
class PadSample:
    image: np.ndarray  # (H, W, 3) uint8
    pressure: np.ndarray  # (H, W) Pa
    markers: np.ndarray  # (rows, cols, 3) mm, in S
    wrench: np.ndarray  # (6,) [torque; force] on the pad in S
    R_WS: np.ndarray  # sensing frame orientation (from the plant)
    p_WSo: np.ndarray


@dataclass
class Sample:
    t: float
    measure: dict  # PackingTask.measure: depth, slip, tilt_deg, force
    a_W: np.ndarray  # peg axis (its +z, pointing down the grasp) in W
    R_TO: np.ndarray  # peg orientation in the TCP frame
    pads: dict = field(default_factory=dict)  # side -> PadSample
    # side -> the gel's shear [u_x, u_y (m), twist (rad)] in S (robot.gel_shear), else empty
    gel_u: dict = field(default_factory=dict)


@dataclass
class Episode:
    base: str
    seed: int
    offset_xy: np.ndarray
    samples: list  # one Sample per sensor sample (30 Hz), from t = 0
    ref_index: int  # the reference sample: the last one before the descent
    hit: int | None  # first sample after the reference whose load exceeded `load_threshold`

    @property
    def ref(self) -> Sample:
        return self.samples[self.ref_index]

    def load(self, k: int) -> float:
        """N the grasp no longer carries along the finger at sample k (sensor reading)."""
        return -sum(self.samples[k].pads[s].wrench[3] - self.ref.pads[s].wrench[3]
                    for s in SIDES)

    def marker_change(self, k: int, side: str) -> np.ndarray:
        return self.samples[k].pads[side].markers - self.ref.pads[side].markers


def _pad_sample(station, sctx, pctx, side) -> PadSample:
    d, plant = station.diagram, station.plant
    X_WS = plant.GetFrameByName(f"gelsight_{side}", station.hand).CalcPoseInWorld(pctx)
    return PadSample(
        image=d.GetOutputPort(f"gelsight_{side}.tactile_image").Eval(sctx).data.copy(),
        pressure=d.GetOutputPort(f"gelsight_{side}.pressure_map").Eval(sctx).data[..., 0].copy(),
        markers=d.GetOutputPort(f"gelsight_{side}.marker_displacement").Eval(sctx).reshape(
            station.scenario.gelsight.sensor.marker_rows,
            station.scenario.gelsight.sensor.marker_cols, 3).copy(),
        wrench=d.GetOutputPort(f"gelsight_{side}.contact_wrench").Eval(sctx).copy(),
        R_WS=X_WS.rotation().matrix().copy(), p_WSo=X_WS.translation().copy())


class _Push:
    """Task for one push: the seeded start near the bump, standing still, then descending.

    `stop(episode)` ends it (checked after every tick); `mass` overrides the peg's mass in the
    Context (gravity compensation keeps the nominal mass)."""

    def __init__(self, station, opening, *, xy_range, start_above, ticks, settle_ticks,
                 load_threshold, stop, mass=None):
        self.station, self.opening, self.xy_range = station, opening, xy_range
        self.start_above, self.n_ticks, self.load_threshold = start_above, ticks, load_threshold
        self.stop, self.mass = stop, mass
        self.rate_hz = station.scenario.gelsight.sensor.update_rate_hz
        self.ref_index = round(settle_ticks / station.scenario.policy_rate_hz * self.rate_hz)
        self.task = packing.PackingTask(station.scenario)
        self.episode = None

    def reset(self, st, root_context, seed):
        rng = np.random.default_rng([seed, 17])
        dxy = rng.uniform(-self.xy_range, self.xy_range, 2)
        above = rng.uniform(*self.start_above)
        depth = _bump_top_depth(st.scene.base_name, dxy[0]) - above
        p_tip = packing.pocket_centre_W(st.scene) + np.array([dxy[0], dxy[1], -depth])
        p_WT = p_tip - packing.R_WT_DOWN @ (st.scene.X_TO @ np.array(
            [0.0, 0.0, st.scene.object_half_length]))
        packing.set_grasped_start(st, root_context, RigidTransform(packing.R_WT_DOWN, p_WT))
        pctx = st.plant.GetMyMutableContextFromRoot(root_context)
        st.plant.SetPositions(pctx, st.hand, np.array([self.opening, self.opening]))
        if self.mass is not None:
            st.scene.object_body.SetMass(pctx, self.mass)
        self.episode = Episode(st.scene.base_name, seed, dxy, [], self.ref_index, None)
        return {}

    def observe(self, root_context):
        """Records the sample just taken (an EpisodeLoop observer at the sensor rate)."""
        st, ep = self.station, self.episode
        sctx = st.diagram.GetMyContextFromRoot(root_context)
        pctx = st.plant.GetMyContextFromRoot(root_context)
        X_WO = st.plant.EvalBodyPoseInWorld(pctx, st.scene.object_body)
        X_WT = st.tcp_frame().CalcPoseInWorld(pctx)
        sample = Sample(t=root_context.get_time(), measure=self.task.measure(st, root_context),
                        a_W=X_WO.rotation().matrix()[:, 2].copy(),
                        R_TO=(X_WT.inverse() @ X_WO).rotation().matrix().copy())
        for side in SIDES:
            sample.pads[side] = _pad_sample(st, sctx, pctx, side)
        sample.gel_u = {side: gs.displacement(pctx) for side, gs in st.gel_shear.items()}
        ep.samples.append(sample)
        k = len(ep.samples) - 1
        if ep.hit is None and k > ep.ref_index and ep.load(k) > self.load_threshold:
            ep.hit = k

    def check(self, st, root_context):
        return Outcome(True, "stopped") if self.stop(self.episode) else None

    def time_limit(self, st):
        return self.n_ticks / st.scenario.policy_rate_hz


def push(base, seed, opening, *, descend_ticks=30, xy_range=0.003, start_above=(0.001, 0.003),
         load_threshold=2.0, stop=None, mass=None, settle_ticks=SETTLE_TICKS,
         gel_shear=False) -> Episode:
    station = build_station(_scenario(base, gel_shear))
    actions = np.zeros((settle_ticks + descend_ticks, 3))
    actions[settle_ticks:, 2] = -1.0
    task = _Push(station, opening, xy_range=xy_range, start_above=start_above,
                 ticks=len(actions), settle_ticks=settle_ticks, load_threshold=load_threshold,
                 stop=stop or (lambda ep: False), mass=mass)
    EpisodeLoop(station, ActionSequencePolicy(actions), task).run(
        seed, observers=[(task.rate_hz, task.observe)])
    return task.episode


def _after_hit(n):
    """Stop rule (checked at the policy ticks): n samples after the load first exceeded the
    threshold."""
    return lambda ep: ep.hit is not None and len(ep.samples) - 1 >= ep.hit + n


def _settled_opening(gel_shear: bool) -> float:
    station = build_station(_scenario("back_flat", gel_shear))
    task = packing.PackingTask(station.scenario)
    out = {}

    class Hold:
        def reset(self, st, ctx, seed):
            return task.reset(st, ctx, seed)

        def check(self, st, ctx):
            return None

        def time_limit(self, st):
            return 5.0

    loop = EpisodeLoop(station, ActionSequencePolicy(np.zeros((50, 3))), Hold())

    def last(ctx):
        out["q"] = station.plant.GetPositions(station.plant.GetMyContextFromRoot(ctx), station.hand)

    loop.run(0, on_tick=last)
    q = out["q"]
    assert abs(q[0] - q[1]) < 1e-5 and g.PEG_RADIUS - 0.003 < q[0] < g.PEG_RADIUS
    return float(q.mean())


@pytest.fixture(scope="module")
def opening():
    """Settled finger opening (m): the peg held still for 5 s from the task's own start."""
    return _settled_opening(gel_shear=False)


@pytest.fixture(scope="module")
def opening_gel_shear():
    """The same with the gels' shear compliance and the TCP held."""
    return _settled_opening(gel_shear=True)


# ------------------------------------------------------------------------------ helpers
def stripe_angle_deg(pressure: np.ndarray) -> float:
    """Orientation of the pressure stripe in the pad plane: principal axis of the pressure's
    second moments, degrees from +x_S towards +y_S, in (-90, 90] (columns are x_S, rows y_S)."""
    w = pressure.astype(np.float64)
    rows, cols = np.indices(w.shape)
    m = w.sum()
    cx, cy = (w * cols).sum() / m, (w * rows).sum() / m
    mxx = (w * (cols - cx) ** 2).sum() / m
    myy = (w * (rows - cy) ** 2).sum() / m
    mxy = (w * (cols - cx) * (rows - cy)).sum() / m
    return math.degrees(0.5 * math.atan2(2.0 * mxy, mxx - myy))


def _wrap180(a: float) -> float:
    """Angle difference of two undirected lines, in (-90, 90]."""
    return (a + 90.0) % 180.0 - 90.0


def peg_angles_in_pad(pad: PadSample, a_W: np.ndarray) -> tuple[float, float]:
    """(in-plane angle of the peg axis from +x_S, out-of-plane tilt towards +z_S), degrees."""
    a_S = pad.R_WS.T @ a_W
    return (math.degrees(math.atan2(a_S[1], a_S[0])),
            math.degrees(math.asin(np.clip(a_S[2], -1.0, 1.0))))


_INK_KERNEL = np.ones((15, 15), np.uint8)


def marker_ink_centroid_px(image: np.ndarray, threshold: float = 12.0) -> np.ndarray:
    """(col, row) centroid of the marker dots' ink in a tactile image, pixels.

    Dots are what a closing with a 15 px square (larger than a dot, smaller than the pitch)
    removes (black-hat of the lightly blurred grey image). The ink centroid moves by the mean
    marker displacement, with no dot-to-dot tracking, even when markers move by more than
    their pitch."""
    grey = cv2.GaussianBlur(image.astype(np.float32).mean(axis=2), (0, 0), 1.0)
    ink = cv2.morphologyEx(grey, cv2.MORPH_BLACKHAT, _INK_KERNEL)
    ink[ink < threshold] = 0.0
    total = ink.sum()
    return np.array([(ink.sum(axis=0) * np.arange(ink.shape[1])).sum() / total,
                     (ink.sum(axis=1) * np.arange(ink.shape[0])).sum() / total])


def _plus_y_pad(ep: Episode) -> tuple[str, str]:
    """(pad at +y_W, i.e. on the left shelf's side; the other pad)."""
    ys = {s: ep.ref.pads[s].p_WSo[1] for s in SIDES}
    plus = max(SIDES, key=ys.get)
    return plus, next(s for s in SIDES if s != plus)


def load_share_asymmetry(ep: Episode, k: int, source: str) -> float:
    """(S+ - S-) / (S+ + S-), S = the pad's shear along -x_S (the upward drag of the peg's
    support) averaged over the pad: + the pad on the +y_W side, - the other. From the
    ``marker_displacement`` port (source 'markers') or from the tactile images (source 'image':
    shift of the marker-ink centroid against the reference frame, x_S = columns)."""
    plus, minus = _plus_y_pad(ep)
    shear = {}
    for s in (plus, minus):
        if source == "markers":
            shear[s] = -ep.marker_change(k, s)[..., 0].mean()
        else:
            shift = (marker_ink_centroid_px(ep.samples[k].pads[s].image)
                     - marker_ink_centroid_px(ep.ref.pads[s].image))
            shear[s] = -shift[0]
    return float((shear[plus] - shear[minus]) / (shear[plus] + shear[minus]))


def rotation_in_grasp(ep: Episode, k: int) -> np.ndarray:
    """Rotation vector (deg) of the peg in the TCP frame at sample k against the reference."""
    aa = AngleAxis(ep.ref.R_TO.T @ ep.samples[k].R_TO)
    return np.degrees(aa.angle()) * ep.ref.R_TO @ aa.axis()


# ------------------------------------------------------- 1. the stripe turns with the peg
@pytest.mark.parametrize("base", ["back_flat", "left_flat"])
def test_pressure_stripe_turns_with_the_peg_tilt_in_the_grasp(base, opening):
    """Pushed onto a flat bump, the peg's tip sticks on the shelf and the peg turns in the grasp
    (in the pad plane, see test 2's xfail for why the same way on both bumps). The contact
    stripe in each pad's ``pressure_map`` turns with it: its principal axis matches the peg axis
    projected into the pad plane (plant poses) within 3 deg while the tilt grows to 6 deg."""
    ep = push(base, 0, opening, descend_ticks=45, load_threshold=1.0,
              stop=lambda e: e.samples[-1].measure["tilt_deg"] >= 6.0)
    assert ep.samples[-1].measure["tilt_deg"] >= 6.0, "the peg never tilted 6 deg in the grasp"
    checked, rows = 0, []
    for smp in ep.samples[ep.ref_index:]:
        if smp.measure["tilt_deg"] < 1.0:
            continue
        for side in SIDES:
            in_plane, out_of_plane = peg_angles_in_pad(smp.pads[side], smp.a_W)
            if abs(out_of_plane) > 0.3 * abs(in_plane):
                continue  # not an in-plane rotation for this pad
            stripe = stripe_angle_deg(smp.pads[side].pressure)
            rows.append((round(smp.t, 2), side, round(smp.measure["tilt_deg"], 2),
                         round(in_plane, 2), round(out_of_plane, 3), round(stripe, 2)))
            assert abs(_wrap180(stripe - in_plane)) < 3.0, rows
            checked += 1
    # Both pads see the in-plane turn, at several tilts; the stripe really turned.
    assert checked >= 20 and {r[1] for r in rows} == set(SIDES), rows
    assert max(abs(r[5]) for r in rows) > 5.0, rows
    print(f"\n{base}: (t, pad, tilt, peg in-plane, peg out-of-plane, stripe) deg:", rows)


# ---------------------------------------------- 2. back flat vs left flat, from touch alone
TRAIN_SEEDS = (0, 1, 2)
TEST_SEEDS = tuple(range(100, 110))
FLAT_BASES = ("back_flat", "left_flat")
AFTER_HIT = 9  # samples (0.3 s) after the load first exceeded 2 N; features over 0.1-0.3 s
# Start offset: the expert's alignment spread plus its 1 mm dead band, so the axis lands 0-10 mm
# off the shelf's edge (geometry.FLAT_SHELF_EDGE), as in the demonstrations.
FLAT_XY_RANGE = packing.ALIGN_NOISE + packing.ALIGN_TOLERANCE


@pytest.fixture(scope="module")
def flat_pushes(opening):
    return {(base, seed): push(base, seed, opening, xy_range=FLAT_XY_RANGE,
                               stop=_after_hit(AFTER_HIT))
            for base in FLAT_BASES for seed in TRAIN_SEEDS + TEST_SEEDS}


def _flat_features(flat_pushes, source):
    """Load-share asymmetry averaged over the samples 0.1-0.3 s after the 2 N contact (the
    first 0.1 s holds the impact transient)."""
    out = {}
    for (base, seed), ep in flat_pushes.items():
        assert ep.hit is not None, f"{base} seed {seed}: the load never reached 2 N"
        out[(base, seed)] = float(np.mean([load_share_asymmetry(ep, ep.hit + j, source)
                                           for j in range(3, AFTER_HIT + 1)]))
    return out


def _nearest_centroid_labels_all(feats: dict, source: str) -> tuple[dict, str]:
    """Fits a nearest-centroid rule on the TRAIN_SEEDS of each flat base and asserts that it
    labels every TEST_SEEDS episode; returns the class centres and a message."""
    centre = {b: np.mean([feats[(b, s)] for s in TRAIN_SEEDS]) for b in FLAT_BASES}
    table = {b: [round(feats[(b, s)], 3) for s in TEST_SEEDS] for b in FLAT_BASES}
    msg = f"{source}: class centres {centre}, test features {table}"
    wrong = [(b, s) for b in FLAT_BASES for s in TEST_SEEDS
             if min(FLAT_BASES, key=lambda c: abs(feats[(b, s)] - centre[c])) != b]
    assert not wrong, f"misclassified {wrong}; {msg}"
    print("\n" + msg)
    return centre, msg


@pytest.mark.parametrize("source", ["markers", "image"])
def test_back_and_left_flat_are_told_apart_by_touch(flat_pushes, source):
    """The left shelf supports the peg off its axis towards +y_W, so the pad on that side takes
    more of the support (a moment about x_W carried as a difference of the two pads' shear);
    the back shelf's offset is along x_W, which both pads share. A nearest-centroid classifier
    on the load-share asymmetry, fitted on 3 seeds per base, labels all 10 test seeds of each
    base, from ``marker_displacement`` and, independently, from the tactile images, with the
    peg landing anywhere in the expert's alignment spread."""
    centre, msg = _nearest_centroid_labels_all(_flat_features(flat_pushes, source), source)
    assert centre["left_flat"] - centre["back_flat"] > 0.1, msg


# ------------- 2b. with the gels' shear compliance: the flat bumps tilt the peg about their own axes
# In the default station the two flat bumps turn the peg about the same axis, the pads' normal:
# the tip sticks on the shelf while the joint-PD arm yields sideways under the upward load, so
# the grasp drags the peg top the same way on every bump, and friction on the rigid-surfaced
# gels holds the peg against the bumps' own moments (docs/gelsight.md, 'In the packing
# station'). A real gel shears; with robot.gel_shear and the TCP held (HOLD_TCP), each bump's
# moment turns the peg about its own axis.
AFTER_HIT_LONG = 15  # samples (0.5 s) after the 2 N contact; the load has reached about 8.5 N


@pytest.fixture(scope="module")
def flat_pushes_gel_shear(opening_gel_shear):
    return {(base, seed): push(base, seed, opening_gel_shear, xy_range=FLAT_XY_RANGE,
                               descend_ticks=45, stop=_after_hit(AFTER_HIT_LONG), gel_shear=True)
            for base in FLAT_BASES for seed in TRAIN_SEEDS + TEST_SEEDS}


def test_flat_bumps_tilt_the_peg_about_different_axes(flat_pushes_gel_shear):
    """The back shelf supports the tip off the peg's axis along x_W and turns the peg about the
    pads' normal (y_T); the left shelf's offset is along y_W and turns it about x_T, out of the
    pads' plane. The peg's rotation in the grasp 0.5 s after the 2 N contact, 13 seeds per base
    (plant poses): the two bases' mean axes are more than 45 deg apart, the left one within
    20 deg of x_T, and each mean rotation exceeds 0.01 deg, ten times what friction creep gives
    on the back shelf with rigid-surfaced gels (0.001 deg)."""
    axes, means = {}, {}
    for base in FLAT_BASES:
        vs = [rotation_in_grasp(ep, ep.hit + AFTER_HIT_LONG)
              for (b, _), ep in flat_pushes_gel_shear.items() if b == base]
        unit = np.mean([v / np.linalg.norm(v) for v in vs], axis=0)
        axes[base] = unit / np.linalg.norm(unit)
        means[base] = np.mean(vs, axis=0)
    angle = math.degrees(math.acos(np.clip(axes["back_flat"] @ axes["left_flat"], -1, 1)))
    msg = (f"unit mean axes {({b: np.round(a, 2) for b, a in axes.items()})}, mean rotation "
           f"vectors (deg, TCP frame) {({b: np.round(m, 3) for b, m in means.items()})}; "
           f"{angle:.1f} deg apart")
    assert angle > 45.0, msg
    assert abs(axes["left_flat"][0]) > math.cos(math.radians(20.0)), msg
    assert all(np.linalg.norm(m) > 0.01 for m in means.values()), msg
    print("\n" + msg)


def pressure_centre_col(pad: PadSample) -> float:
    """Column (x_S, pixels) of the pad's pressure centroid."""
    P = pad.pressure.astype(np.float64)
    return float((P.sum(axis=0) * np.arange(P.shape[1])).sum() / P.sum())


def pressure_centre_split_px(ep: Episode, k: int) -> float:
    """How far the pressure centroid along x_S (down the finger, pixels) moved on the pad at +y_W
    minus on the other, sample k against the reference: a turn of the peg about x_W presses its
    upper part into one pad and its lower part into the other."""
    plus, minus = _plus_y_pad(ep)
    return ((pressure_centre_col(ep.samples[k].pads[plus]) - pressure_centre_col(ep.ref.pads[plus]))
            - (pressure_centre_col(ep.samples[k].pads[minus]) - pressure_centre_col(ep.ref.pads[minus])))


@pytest.mark.parametrize("source", ["pressure_map", "markers", "image"])
def test_flat_bumps_are_told_apart_by_touch_with_gel_shear(flat_pushes_gel_shear, source):
    """With the gels' shear, touch still tells the two flat bumps apart, now mainly through the
    left shelf's out-of-plane turn: it presses the peg's upper part into one pad and its lower
    part into the other, so the two pads' ``pressure_map`` centroids move apart along the
    finger (``pressure_centre_split_px``, 0.5 s after the 2 N contact), while the back
    shelf's in-plane turn leaves them together. The load-share asymmetry of test 2 (from
    ``marker_displacement`` and from the images, 0.1-0.3 s) shrinks, as the pads' pressure now
    carries most of the left shelf's moment, but still separates them. A nearest-centroid rule
    on each feature, fitted on 3 seeds per base, labels all 10 test seeds of each base."""
    if source == "pressure_map":
        feats = {key: pressure_centre_split_px(ep, ep.hit + AFTER_HIT_LONG)
                 for key, ep in flat_pushes_gel_shear.items()}
    else:
        feats = _flat_features(flat_pushes_gel_shear, source)
    centre, msg = _nearest_centroid_labels_all(feats, source)
    assert centre["left_flat"] > centre["back_flat"], msg


# ------------------------------------------ 3. hard and soft slanted feel alike at first touch
FIRST_TOUCH_N = 0.5


@pytest.fixture(scope="module")
def first_touch(opening):
    """Both pads' frames at the first sample (30 Hz) whose load exceeds 0.5 N, 3 seeds per
    base."""
    out = {}
    for base in ("hard_slanted", "soft_slanted", "back_flat"):
        for seed in (0, 1, 2):
            ep = push(base, seed, opening, descend_ticks=60, xy_range=0.002,
                      load_threshold=FIRST_TOUCH_N, stop=_after_hit(0))
            assert ep.hit is not None, f"{base} seed {seed}: no contact"
            k = ep.hit
            out[(base, seed)] = dict(
                load=ep.load(k),
                image=np.concatenate([cv2.resize(
                    tactile_difference_image(ep.samples[k].pads[s].image, ep.ref.pads[s].image),
                    TACTILE_INPUT_WH, interpolation=cv2.INTER_AREA) for s in SIDES]),
                markers=np.concatenate([ep.marker_change(k, s) for s in SIDES]))
    return out


def _mean_distance(first_touch, a, b, fn):
    keys = sorted(first_touch)
    vals = [fn(first_touch[i], first_touch[j]) for i in keys for j in keys
            if i[0] == a and j[0] == b and i != j]
    return float(np.mean(vals))


@pytest.mark.parametrize("what", ["image", "markers"])
def test_hard_and_soft_slanted_feel_alike_at_first_touch(first_touch, what):
    """At the first sample over 0.5 N the hard and the soft slope give nearly the same tactile
    frames (both pads), at least twice as close to each other as either is to the back flat
    bump: ``tactile_difference_image`` at the policy's 80 x 60 input (mean absolute difference,
    grey levels; the sensor noise alone gives about 1.7 between two frames) and the marker
    field change (RMS, um)."""
    if what == "image":
        fn = lambda p, q: float(np.abs(p["image"] - q["image"]).mean() * 255.0)  # noqa: E731
    else:
        fn = lambda p, q: float(np.sqrt(((p["markers"] - q["markers"]) ** 2).sum(-1).mean()) * 1e3)  # noqa: E731
    d = {pair: _mean_distance(first_touch, *pair, fn) for pair in [
        ("hard_slanted", "soft_slanted"), ("hard_slanted", "back_flat"),
        ("soft_slanted", "back_flat"), ("hard_slanted", "hard_slanted"),
        ("soft_slanted", "soft_slanted")]}
    loads = {k: round(v["load"], 2) for k, v in first_touch.items()}
    msg = f"{what} distances {d}; loads at the sample (N) {loads}"
    alike = d[("hard_slanted", "soft_slanted")]
    assert alike < 0.5 * min(d[("hard_slanted", "back_flat")], d[("soft_slanted", "back_flat")]), msg
    print("\n" + msg)


# ----------------------------------------------------------- 4. held weight shows as shear
MASSES = (0.03, 0.06, 0.12)


@pytest.fixture(scope="module")
def held(opening):
    """The peg held still for 1.5 s with each mass; both pads' last samples."""
    out = {}
    for m in MASSES:
        ep = push("back_flat", 0, opening, descend_ticks=0, settle_ticks=15, mass=m,
                  start_above=(0.010, 0.012))
        out[m] = ep.samples[-1]
    return out


def test_held_weight_shows_as_shear_along_gravity(held):
    """Held still, the peg's weight is carried by friction: the markers of both pads move along
    gravity projected into the pad plane (+x_S, down the finger), by an amount proportional to
    the mass. Summed over the pads in W, the mean marker displacement equals
    m g H / (G A_image) (gel thickness H, shear modulus G, imaged area A) within 5 %, and points
    along -z_W within 2 deg. How the weight is shared between the pads (and a small twist couple
    in y_S) is statically indeterminate and set by the start transient, so per pad only the
    along-gravity component is checked: positive and growing with the mass."""
    cfg = Scenario().gelsight.sensor
    w_mm, h_mm = cfg.field_of_view_mm
    per_kg = 9.81 * cfg.gel_thickness_m / (cfg.shear_modulus_pa * w_mm * h_mm * 1e-6) * 1e3  # mm/kg
    rows, along = [], {s: [] for s in SIDES}
    for m in MASSES:
        tick = held[m]
        total_W = np.zeros(3)
        for s in SIDES:
            pad = tick.pads[s]
            u = pad.markers[..., :2].mean(axis=(0, 1))  # mm, in S
            g_S = pad.R_WS.T @ np.array([0.0, 0.0, -1.0])
            g_in = g_S[:2] / np.linalg.norm(g_S[:2])
            assert g_in[0] > 0.99  # gravity in the pad plane is +x_S (down the finger)
            along[s].append(float(u @ g_in))
            total_W += pad.R_WS[:, :2] @ u
        angle = math.degrees(math.acos(-total_W[2] / np.linalg.norm(total_W)))
        rows.append((m, np.round(total_W * 1e3, 2), round(m * per_kg * 1e3, 2), round(angle, 2),
                     {s: round(along[s][-1] * 1e3, 2) for s in SIDES}))
        msg = f"(mass kg, total shear in W um, expected um, deg off gravity, per pad um): {rows}"
        assert angle < 2.0, msg
        assert np.linalg.norm(total_W) == pytest.approx(m * per_kg, rel=0.05), msg
    for s in SIDES:
        assert along[s][0] > 0 and np.all(np.diff(along[s]) > 0), msg
    print("\n" + msg)


@pytest.fixture(scope="module")
def held_gel_shear(opening_gel_shear):
    """As `held`, with the gels' shear compliance (robot.gel_shear) and the TCP held."""
    return {m: push("back_flat", 0, opening_gel_shear, descend_ticks=0, settle_ticks=15, mass=m,
                    start_above=(0.010, 0.012), gel_shear=True).samples[-1] for m in MASSES}


def test_gel_shear_carries_the_held_weight(held_gel_shear):
    """With robot.gel_shear the held peg's weight shears both gels down the finger (+x_S):
    k (u_left + u_right) = m g within 3 % (k = robot.gel_shear.shear_stiffness), and each pad's
    contact imprints move with the gels: from the lightest to the heaviest mass the two pads'
    ``pressure_map`` centroids move along x_S, on average by the gels' mean shear within 5 %
    (per pad they differ, by equal and opposite amounts: how the weight is shared between the
    pads is statically indeterminate, and as the share changes the peg turns slightly out of
    the pads' plane, see ``pressure_centre_split_px``)."""
    sc = _scenario("back_flat", gel_shear=True)
    k, px_mm = sc.robot.gel_shear.shear_stiffness, sc.gelsight.sensor.pixel_size_mm
    rows = []
    for m in MASSES:
        u = {s: held_gel_shear[m].gel_u[s] for s in SIDES}
        carried = k * sum(u[s][0] for s in SIDES)
        rows.append((m, {s: np.round(u[s][:2] * 1e6, 1) for s in SIDES}, round(carried, 4),
                     round(m * 9.81, 4)))
        assert carried == pytest.approx(m * 9.81, rel=0.03), rows
    lo, hi = held_gel_shear[MASSES[0]], held_gel_shear[MASSES[-1]]

    moved = {s: (pressure_centre_col(hi.pads[s]) - pressure_centre_col(lo.pads[s])) * px_mm for s in SIDES}
    sheared = {s: (hi.gel_u[s][0] - lo.gel_u[s][0]) * 1e3 for s in SIDES}
    rows.append({s: (round(moved[s] * 1e3, 1), round(sheared[s] * 1e3, 1)) for s in SIDES})
    assert np.mean(list(moved.values())) == pytest.approx(np.mean(list(sheared.values())), rel=0.05), rows
    assert all(m > 0 for m in moved.values()), rows
    print("\n(mass kg, gel shear um in S, k sum u N, m g N) ... {pad: (imprint moved, gel sheared) um}:",
          rows)


# --------------------------------------------------------------------------- 5. determinism
def _fingerprint(ep: Episode) -> list:
    return [(t.t, *(p.image.tobytes() for p in t.pads.values()),
             *(p.pressure.tobytes() for p in t.pads.values()),
             *(p.markers.tobytes() for p in t.pads.values()),
             *(p.wrench.tobytes() for p in t.pads.values())) for t in ep.samples]


def test_station_tactile_outputs_are_deterministic(opening):
    """The same short push (onto the back flat bump, seed 3) twice, each in a freshly built
    station: every image, pressure map, marker field and wrench is bit-identical at every
    tick. The contact is real (load > 2 N) and the images change over the episode."""
    runs = [push("back_flat", 3, opening, stop=_after_hit(3)) for _ in range(2)]
    a, b = (_fingerprint(ep) for ep in runs)
    assert runs[0].hit is not None and runs[0].load(runs[0].hit) > 2.0
    assert len(a) == len(b) and all(x == y for x, y in zip(a, b, strict=True))
    first, last = runs[0].samples[0].pads["left"], runs[0].samples[-1].pads["left"]
    assert np.abs(last.image.astype(int) - first.image.astype(int)).mean() > 1.0
