"""Contact microphone tests on a small hydroelastic scene (seeded, a few seconds in total).

Scene: a base welded to the world carrying a hard PLA block (x = -0.08 m) and, on a pad body
welded to the base, a sponge block (x = +0.08 m); a separate table welded to the world (y =
+0.2 m, not part of the microphone's body); pegs on prismatic x/z rails driven by the plant's
joint PD controllers (velocity or spring-force control). The microphone sits on the base.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    Box,
    Cylinder,
    ProximityProperties,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    PdControllerGains,
    PrismaticJoint,
    SpatialInertia,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from mulsa_drake.sensors.materials import MATERIALS, AcousticMaterial, MaterialLookup
from mulsa_drake.sensors.microphone import (
    AddContactMicrophone,
    ContactMicrophoneConfig,
    ExternalExcitation,
    ModalBank,
)

FS = 44100
T = 0.01
N = 441
TOP = 0.06  # top of the blocks [m]
PEG_HALF = 0.03
HARD_X, SPONGE_X, TABLE_Y = -0.08, 0.08, 0.2
MAPPING = {
    "base::hard_block": "pla",
    "base::sponge_block": "sponge",
    "base::table_top": "pla",
}


def _props(E, dissipation, mu=0.5):
    p = ProximityProperties()
    AddCompliantHydroelasticProperties(0.01, E, p)
    AddContactMaterial(dissipation, None, CoulombFriction(mu, mu), p)
    return p


def build_scene(commands, *, config=None, time_step=0.002, mapping=MAPPING, mic=True,
                approximation="sap", contact_model="hydroelastic_with_fallback"):
    """commands: one dict per peg: x0, y, z0, x_ctrl=(kp, kd, x_des, vx_des), z_ctrl=(...)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, contact_model=contact_model,
                             discrete_contact_approximation=approximation), builder)
    base_mi = plant.AddModelInstance("base")
    base = plant.AddRigidBody("base", base_mi, SpatialInertia.SolidBoxWithMass(2, .3, .3, .02))
    plant.WeldFrames(plant.world_frame(), base.body_frame())
    plant.RegisterCollisionGeometry(base, RigidTransform([HARD_X, 0, TOP / 2]), Box(.06, .06, .06),
                                    "hard_block", _props(1e7, 1.0))
    pad = plant.AddRigidBody("pad", base_mi, SpatialInertia.SolidBoxWithMass(.05, .06, .06, .06))
    plant.WeldFrames(base.body_frame(), pad.body_frame(), RigidTransform([SPONGE_X, 0, TOP / 2]))
    plant.RegisterCollisionGeometry(pad, RigidTransform(), Box(.06, .06, .06), "sponge_block",
                                    _props(3e4, 10.0))
    table = plant.AddRigidBody("table", base_mi, SpatialInertia.SolidBoxWithMass(5, .1, .1, .1))
    plant.WeldFrames(plant.world_frame(), table.body_frame(),
                     RigidTransform([HARD_X, TABLE_Y, TOP / 2]))
    plant.RegisterCollisionGeometry(table, RigidTransform(), Box(.06, .06, .06), "table_top",
                                    _props(1e7, 1.0))
    joints = []
    for i, cmd in enumerate(commands):
        mi = plant.AddModelInstance(f"peg{i}")
        rail = plant.AddFrame(FixedOffsetFrame(f"rail{i}", plant.world_frame(),
                                               RigidTransform([0, cmd.get("y", 0.0), 0]), mi))
        sled = plant.AddRigidBody("sled", mi, SpatialInertia.SolidBoxWithMass(.01, .01, .01, .01))
        peg = plant.AddRigidBody("peg", mi,
                                 SpatialInertia.SolidCylinderWithMass(.05, .01, .06, [0, 0, 1]))
        jx = plant.AddJoint(PrismaticJoint("x", rail, sled.body_frame(), [1, 0, 0]))
        jz = plant.AddJoint(PrismaticJoint("z", sled.body_frame(), peg.body_frame(), [0, 0, 1]))
        plant.RegisterCollisionGeometry(peg, RigidTransform(), Cylinder(.01, .06), "peg",
                                        _props(1e7, 1.0))
        for j, (kp, kd, _, _) in ((jx, cmd["x_ctrl"]), (jz, cmd["z_ctrl"])):
            plant.AddJointActuator(j.name(), j).set_controller_gains(
                PdControllerGains(p=kp, d=kd))
        joints.append((jx, jz))
    plant.Finalize()
    for i, cmd in enumerate(commands):
        (_, _, x_des, vx), (_, _, z_des, vz) = cmd["x_ctrl"], cmd["z_ctrl"]
        src = builder.AddSystem(ConstantVectorSource([x_des, z_des, vx, vz]))
        builder.Connect(src.get_output_port(),
                        plant.get_desired_state_input_port(plant.GetModelInstanceByName(f"peg{i}")))
    microphone = None
    if mic:
        microphone = AddContactMicrophone(builder, plant, "base", config=config,
                                          material_lookup=mapping)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pc = plant.GetMyMutableContextFromRoot(ctx)
    for (jx, jz), cmd in zip(joints, commands, strict=True):
        jx.set_translation(pc, cmd["x0"])
        jz.set_translation(pc, cmd["z0"])
    return sim, plant, microphone


def strike(x, v, gap, y=0.0, kd=500.0):
    """Peg above (x, y), its bottom ``gap`` above the block top, driven down at speed v.

    Velocity control with damping kd: the peg descends at v + m g / kd (1 mm/s of sag) and,
    once stopped, presses with kd v + m g.
    """
    return dict(x0=x, y=y, z0=TOP + PEG_HALF + gap, x_ctrl=(2000.0, 100.0, x, 0.0),
                z_ctrl=(0.0, kd, 0.0, -v))


def slide(force, v=0.005, x0=HARD_X - 0.02, y=0.0, kp=500.0):
    """Peg resting on the hard block, pressed by a spring force ``force`` and dragged in +x."""
    z_touch = TOP + PEG_HALF
    return dict(x0=x0, y=y, z0=z_touch, x_ctrl=(0.0, 1000.0, 0.0, v),
                z_ctrl=(kp, 5.0, z_touch - force / kp, 0.0))


def record(sim, mic, duration):
    """Run to ``duration`` (a multiple of T) and return all samples synthesised so far."""
    sim.AdvanceTo(duration)
    ctx = mic.GetMyContextFromRoot(sim.get_context())
    count = int(mic.GetOutputPort("sample_count").Eval(ctx)[0])
    buf = mic.GetOutputPort("audio_buffer").Eval(ctx)
    assert count <= len(buf)
    return buf[len(buf) - count:].copy()


def quiet(**kw):
    return ContactMicrophoneConfig(noise_floor=0.0, **kw)


def centroid(y):
    spec = np.abs(np.fft.rfft(y)) ** 2
    f = np.fft.rfftfreq(len(y), 1 / FS)
    return float((spec * f).sum() / spec.sum())


def onset_index(y, rel=1e-3):
    return int(np.argmax(np.abs(y) > rel * np.abs(y).max()))


# ------------------------------------------------------------------------------ the tests

def test_free_motion_is_silent():
    cmd = dict(x0=0.0, z0=0.2, x_ctrl=(0.0, 50.0, 0.0, 0.2), z_ctrl=(0.0, 50.0, 0.0, 0.1))
    sim, _, mic = build_scene([cmd], config=quiet())
    y = record(sim, mic, 0.3)
    assert len(y) == round(0.3 * FS)
    assert np.all(y == 0.0)  # exactly zero with the floor off
    floor = 2e-4
    sim, _, mic = build_scene([cmd], config=ContactMicrophoneConfig(noise_floor=floor))
    y = record(sim, mic, 0.3)
    assert abs(y.std() / floor - 1.0) < 0.05 and abs(y.mean()) < 0.1 * floor


def _strike_audio(x, seed, y_rail=0.0):
    """A robot-speed strike (1-3 mm/s from 0.1-0.5 mm above), varied with the seed."""
    rng = np.random.default_rng(seed)
    v, gap = rng.uniform(0.001, 0.003), rng.uniform(0.0001, 0.0005)
    sim, _, mic = build_scene([strike(x, v, gap, y=y_rail)], config=quiet(seed=seed))
    return record(sim, mic, 0.6)


def test_hard_strike_is_brighter_sharper_and_louder_than_sponge():
    hard = [_strike_audio(HARD_X, s) for s in range(10)]
    soft = [_strike_audio(SPONGE_X, s) for s in range(10)]
    e_hard = np.array([np.sum(y**2) for y in hard])
    e_soft = np.array([np.sum(y**2) for y in soft])
    assert e_hard.min() > e_soft.max(), (e_hard, e_soft)  # no overlap over 10 seeds each
    for yh, ys in zip(hard, soft, strict=True):
        assert centroid(yh) >= 2.0 * centroid(ys)
        # onset sharpness: samples from onset to half the peak amplitude
        rh = np.argmax(np.abs(yh) >= 0.5 * np.abs(yh).max()) - onset_index(yh)
        rs = np.argmax(np.abs(ys) >= 0.5 * np.abs(ys).max()) - onset_index(ys)
        assert rh < rs
        assert np.abs(yh).max() < 1.0  # not clipped


def test_sliding_sound_grows_with_pressing_force():
    # "lagged": SAP's convex friction model makes a sliding peg glide up (normal velocity
    # mu * slip speed) and chatter; the lagged approximation slides smoothly, so this tests the
    # scraping model rather than chatter impacts.
    energies = []
    for force in (1.0, 2.0, 4.0):
        sim, plant, mic = build_scene([slide(force)], config=quiet(), approximation="lagged")
        y = record(sim, mic, 0.4)
        energies.append(np.sum(y[int(0.15 * FS):] ** 2))  # steady sliding only
        results = plant.get_contact_results_output_port().Eval(
            plant.GetMyContextFromRoot(sim.get_context()))
        assert results.num_hydroelastic_contacts() == 1  # still on the block
    assert energies[0] > 0 and energies[0] < energies[1] < energies[2], energies
    # amplitude ~ F * v_slip (the weight, 0.49 N, adds to the spring force)
    assert energies[2] / energies[0] > 2.0


def test_contacts_present_at_the_start_make_no_onset():
    # a peg resting on the block at t = 0 (the plant's sampled contact results only appear
    # after its first step): no strike, only the faint settling of the contact force
    resting = slide(2.0, v=0.0)
    resting["z0"] -= 3e-5
    sim, _, mic = build_scene([resting], config=quiet())
    y_rest = record(sim, mic, 0.1)
    touching = slide(2.0, v=0.0)
    touching["z0"] += 1e-4  # just above: the contact starts in the first blocks
    sim, _, mic = build_scene([touching], config=quiet())
    y_onset = record(sim, mic, 0.1)
    assert np.all(y_rest[:N] == 0.0)
    assert np.abs(y_rest).max() < 0.05 * np.abs(y_onset).max()


def test_onset_within_one_block_of_contact():
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        v, gap = rng.uniform(0.05, 0.1), rng.uniform(0.005, 0.02)
        h = 0.002
        sim, plant, mic = build_scene([strike(HARD_X, v, gap)], config=quiet(), time_step=h)
        pc = plant.GetMyContextFromRoot(sim.get_context())
        t, t_contact = 0.0, None
        while t < 0.5 and t_contact is None:
            t = round(t + h, 6)
            sim.AdvanceTo(t)
            # the plant's (sampled) contact results at t are those of the step that began at
            # t - h: the contact started in that step
            if plant.get_contact_results_output_port().Eval(pc).num_hydroelastic_contacts():
                t_contact = t - h
        assert t_contact is not None
        y = record(sim, mic, 0.5)
        t_sound = np.argmax(y != 0.0) / FS
        assert 0.0 <= t_sound - t_contact <= T + 2.0 / FS, (t_contact, t_sound)


def test_deterministic_counts_and_ring_buffer():
    cfg = ContactMicrophoneConfig(noise_floor=1e-4, buffer_duration=0.1, seed=3)
    runs = []
    for _ in range(2):
        sim, _, mic = build_scene([slide(2.0)], config=cfg)
        ctx = mic.GetMyContextFromRoot(sim.get_context())
        blocks, counts = [], []
        for k in range(25):
            sim.AdvanceTo(k * T + T / 2)  # updates at 0, T, ..., kT have run: block k
            blocks.append(mic.GetOutputPort("audio").Eval(ctx).copy())
            counts.append(int(mic.GetOutputPort("sample_count").Eval(ctx)[0]))
        assert counts == [N * (k + 1) for k in range(25)]  # no dropped / duplicated blocks
        ring = mic.GetOutputPort("audio_buffer").Eval(ctx)
        assert len(ring) == round(0.1 * FS)
        np.testing.assert_array_equal(ring, np.concatenate(blocks)[-len(ring):])
        runs.append(np.concatenate(blocks))
    np.testing.assert_array_equal(runs[0], runs[1])
    # irregular stepping (1 ms, not aligned with the blocks or the 5-block filing), a wrapped
    # buffer: every block seen once, and the ring buffer is their concatenation
    sim, _, mic = build_scene([slide(2.0)], config=cfg)
    ctx = mic.GetMyContextFromRoot(sim.get_context())
    blocks, last = [], 0
    for i in range(1, 371):
        sim.AdvanceTo(i * 0.001)
        count = int(mic.GetOutputPort("sample_count").Eval(ctx)[0])
        if count != last:
            assert count == last + N
            blocks.append(mic.GetOutputPort("audio").Eval(ctx).copy())
            last = count
    assert len(blocks) == 37
    np.testing.assert_array_equal(np.concatenate(blocks)[: 25 * N], runs[0])
    ring = mic.GetOutputPort("audio_buffer").Eval(ctx)
    np.testing.assert_array_equal(ring, np.concatenate(blocks)[-len(ring):])
    # sample count = duration x rate; another seed gives other noise
    sim, _, mic = build_scene([slide(2.0)], config=ContactMicrophoneConfig(seed=4))
    y4 = record(sim, mic, 0.25)
    assert len(y4) == round(0.25 * FS)
    assert not np.array_equal(y4[:1000], runs[0][:1000])
    # the per-context seed parameter overrides the config's
    sim, _, mic = build_scene([slide(2.0)], config=ContactMicrophoneConfig(noise_floor=1e-4,
                                                                           seed=3))
    mic.set_seed(mic.GetMyMutableContextFromRoot(sim.get_mutable_context()), 4)
    assert not np.array_equal(record(sim, mic, 0.25), runs[0][: round(0.25 * FS)])


def test_point_contacts_are_heard():
    audio = {}
    for x in (HARD_X, SPONGE_X):
        sim, plant, mic = build_scene([strike(x, 0.002, 0.0003)], config=quiet(),
                                      contact_model="point")
        audio[x] = record(sim, mic, 0.4)
        results = plant.get_contact_results_output_port().Eval(
            plant.GetMyContextFromRoot(sim.get_context()))
        assert results.num_point_pair_contacts() >= 1
        assert results.num_hydroelastic_contacts() == 0
    assert np.abs(audio[HARD_X]).max() > 1e-3
    assert np.sum(audio[HARD_X] ** 2) > 10 * np.sum(audio[SPONGE_X] ** 2) > 0
    assert centroid(audio[HARD_X]) > 2 * centroid(audio[SPONGE_X])


def test_contacts_off_the_microphone_body_are_attenuated():
    on_base = _strike_audio(HARD_X, 7)
    on_table = _strike_audio(HARD_X, 7, y_rail=TABLE_Y)  # same strike on the separate table
    ratio_db = 10 * np.log10(np.sum(on_table**2) / np.sum(on_base**2))
    assert -45.0 < ratio_db < -35.0, ratio_db  # default -40 dB


def test_bodies_welded_to_the_microphone_body_are_heard():
    sim, _, mic = build_scene([strike(HARD_X, 0.05, 0.01)], config=quiet())
    plant = sim.get_system().GetSubsystemByName("plant")
    heard = {plant.get_body(i).name() for i in map(_bi, mic.heard_bodies)}
    assert heard == {"base", "pad"}  # pad is welded to base; table only to the world


def _bi(i):
    from pydrake.multibody.tree import BodyIndex

    return BodyIndex(i)


def test_external_excitation_resonance_pitch():
    cfg = quiet(num_external_sources=1)
    results = {}
    for f_res in (700.0, 1500.0):
        sim, _, mic = build_scene([], config=cfg)
        ctx = mic.GetMyMutableContextFromRoot(sim.get_mutable_context())
        src = ExternalExcitation(impulse_rate=2000.0, impulse_mean=2e-6, impulse_spread=0.3,
                                 body_gain=1.0, resonance_frequency=f_res,
                                 resonance_loss_factor=0.05, resonance_gain=200.0)
        mic.GetInputPort("external_excitation").FixValue(ctx, src.to_vector())
        y = record(sim, mic, 0.3)
        spec = np.abs(np.fft.rfft(y)) ** 2
        f = np.fft.rfftfreq(len(y), 1 / FS)
        results[f_res] = f[np.argmax(spec)]
        assert np.abs(y).max() > 1e-3
    for f_res, f_peak in results.items():
        assert abs(f_peak - f_res) < 0.05 * f_res, results  # within the resonance bandwidth
    # AC coupling: the positive impulse train leaves no DC offset
    assert abs(y.mean()) < 0.01 * y.std()
    # the pitch may change every block without a click at the block edge
    sim, _, mic = build_scene([], config=cfg)
    ctx = mic.GetMyMutableContextFromRoot(sim.get_mutable_context())
    port = mic.GetInputPort("external_excitation")
    src = ExternalExcitation(impulse_rate=2000.0, impulse_mean=2e-6, resonance_frequency=700.0,
                             resonance_loss_factor=0.05, resonance_gain=200.0)
    port.FixValue(ctx, src.to_vector())
    sim.AdvanceTo(0.15)
    src.resonance_frequency = 1500.0
    port.FixValue(ctx, src.to_vector())
    y = record(sim, mic, 0.3)
    jumps = np.abs(np.diff(y))
    edge = round(0.15 * FS)
    assert jumps[edge - 2 : edge + 2].max() <= np.percentile(jumps[edge : edge + 4410], 99)
    # a zero input is silence
    sim, _, mic = build_scene([], config=cfg)
    ctx = mic.GetMyMutableContextFromRoot(sim.get_mutable_context())
    mic.GetInputPort("external_excitation").FixValue(ctx, np.zeros(8))
    assert np.all(record(sim, mic, 0.1) == 0.0)


def test_modal_bank_blocks_equal_sample_recursion():
    bank = ModalBank([MATERIALS["pla"], MATERIALS["sponge"]], FS, N)
    rng = np.random.default_rng(0)
    blocks = [({(0, "imp"): [(0, 1e-3)], (1, "step"): [(100, 2.0)]}, {}),
              ({}, {(0, "scr"): rng.standard_normal(N) * 1e-5}),
              ({(0, "step"): [(440, -1.0)]}, {(1, "imp"): rng.standard_normal(N) * 1e-5}),
              ({}, {})]
    z = np.zeros(bank.num_modes, complex)
    ys = []
    for ev, dense in blocks:
        y, z = bank.step(z, ev, dense)
        ys.append(y)
    # reference: one resonator recursion per sample over the whole signal
    zr = np.zeros(bank.num_modes, complex)
    ref = []
    for ev, dense in blocks:
        for n in range(N):
            u = np.zeros(bank.num_modes)
            for (m, kind), items in ev.items():
                for n0, val in items:
                    if n0 == n:
                        u[bank.slices[m]] += bank.w[kind][bank.slices[m]] * val
            for (m, kind), d in dense.items():
                u[bank.slices[m]] += bank.w[kind][bank.slices[m]] * d[n]
            zr = bank.p * zr + u
            ref.append(zr.imag.sum())
    np.testing.assert_allclose(np.concatenate(ys), ref, rtol=0, atol=1e-12)
    # an impulse rings as a_k S(f tau) exp(-pi eta f t) sin(2 pi f t)
    bank1 = ModalBank([AcousticMaterial("one", (1000.0,), (0.01,), (2.0,), 1e-5, 0.0)], FS, N)
    y, _ = bank1.step(np.zeros(1, complex), {(0, "imp"): [(0, 1.0)]}, {})
    t = np.arange(N) / FS
    s = 1.0 / (1.0 + (2 * 1000.0 * 1e-5) ** 2)
    np.testing.assert_allclose(y, 2.0 * s * np.exp(-np.pi * 0.01 * 1000 * t)
                               * np.sin(2 * np.pi * 1000 * t), atol=1e-12)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"'marble'.*allowed materials: .*pla.*sponge"):
        build_scene([], mapping={"base::hard_block": "marble"})
    with pytest.raises(ValueError, match=r"sample_rate = 0.*> 0"):
        ContactMicrophoneConfig(sample_rate=0)
    with pytest.raises(ValueError, match=r"sample_rate = -44100"):
        ContactMicrophoneConfig(sample_rate=-44100.0)
    with pytest.raises(ValueError, match=r"update_period"):
        ContactMicrophoneConfig(update_period=0.0101)  # 445.41 samples per block
    with pytest.raises(ValueError, match=r"noise_floor"):
        ContactMicrophoneConfig(noise_floor=-1.0)
    with pytest.raises(ValueError, match=r"'base::no_such_geometry'.*match no"):
        build_scene([], mapping={"base::no_such_geometry": "pla"})
    sim, plant, _ = build_scene([], mic=False)
    builder = DiagramBuilder()
    with pytest.raises(ValueError,
                       match=r"'packing_base' does not exist; allowed bodies: .*base::base"):
        AddContactMicrophone(builder, plant, "packing_base", scene_graph=_scene_graph(sim))
    with pytest.raises(ValueError, match=r"unknown default material 'granite'.*allowed"):
        MaterialLookup(plant, _scene_graph(sim), {}, default="granite")


def _scene_graph(sim):
    return sim.get_system().GetSubsystemByName("scene_graph")


def test_material_lookup_resolution():
    sim, plant, _ = build_scene([strike(0.0, 0.1, 0.1)], mic=False)
    sg = _scene_graph(sim)
    lookup = MaterialLookup(plant, sg, {"base::sponge_block": "sponge", "peg": "glass",
                                        "base::table": "wood"}, default="pla")
    names = lookup.as_dict()
    assert names["base::hard_block"] == "pla"  # default
    assert names["base::sponge_block"] == "sponge"  # scoped geometry name
    assert names["peg0::peg"] == "glass"  # bare geometry (or body) name
    assert names["base::table_top"] == "wood"  # scoped body name
