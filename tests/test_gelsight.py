"""Tests of the GelSight tactile sensor (mulsa_drake.sensors.gelsight).

Scenes (mulsa_drake.sensors.gelsight_scenes): a 24 x 18 x 3 mm compliant-hydroelastic pad
(3e5 Pa) welded to the world at a tilted pose, pressed by a rigid plate / sphere / cylinder on a
prismatic joint with a known actuator force (SAP, 2 ms); and a vertical pad holding a block
against gravity with a 10 N normal preload. Diagrams are built once per module.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydrake.geometry import Box
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import ImageDepth32F, ImageRgb8U

from mulsa_drake.sensors.gelsight import (
    AddGelSightSensor,
    GelSightConfig,
    GelSightRenderer,
    PadContact,
    pressure_heatmap,
    rasterize_linear,
    tactile_difference_image,
    write_png,
)
from mulsa_drake.sensors.gelsight_scenes import build_press_scene, build_shear_scene

# Gel E / H matching the scene's Drake pad: a 3 mm box has foundation depth 1.5 mm, so
# E_pad / 1.5 mm = 3e5 / 1.5e-3 = 6e5 / 3e-3.
CFG = GelSightConfig(gel_modulus_pa=6e5, gel_thickness_m=3e-3)
SETTLE_S = 0.3


def _settle(scene, force_n, q0=0.0, t=SETTLE_S, setup=None):
    ctx = scene.make_context(force_n, q0=q0)
    if setup is not None:
        setup(scene.plant.GetMyMutableContextFromRoot(ctx))
    sim = Simulator(scene.diagram, ctx)
    sim.AdvanceTo(t)
    return ctx, scene.sensor.GetMyContextFromRoot(ctx)


def _pixel_area_m2(cfg=CFG):
    return (cfg.pixel_size_mm * 1e-3) ** 2


@pytest.fixture(scope="module")
def sphere_scene():
    return build_press_scene("sphere", config=CFG)


@pytest.fixture(scope="module")
def plate_scene():
    return build_press_scene("plate", config=CFG)


@pytest.fixture(scope="module")
def sphere_runs(sphere_scene):
    """Sensor frames with the sphere pressed by 2, 5 and 10 N."""
    out = {}
    for f in (2.0, 5.0, 10.0):
        _, sctx = _settle(sphere_scene, f)
        out[f] = (sphere_scene.sensor.get_frame(sctx), sctx)
    return out


# ---------------------------------------------------------------------------- 1. no contact
def test_no_contact_gives_background_and_still_markers(sphere_scene):
    # Indenter held 5 mm above the pad, pulled away by 1 N.
    _, sctx = _settle(sphere_scene, -1.0, q0=0.005, t=0.11)
    sensor = sphere_scene.sensor
    frame = sensor.get_frame(sctx)
    assert frame.sample_index == 3 and frame.num_contacts == 0
    pressure = sensor.get_pressure_map_output_port().Eval(sctx)
    assert isinstance(pressure, ImageDepth32F)
    assert pressure.width() == 400 and pressure.height() == 300
    assert np.all(pressure.data == 0.0)
    markers = sensor.get_marker_displacement_output_port().Eval(sctx)
    assert markers.shape == (10 * 14 * 3,) and np.all(markers == 0.0)
    assert np.all(sensor.get_contact_wrench_output_port().Eval(sctx) == 0.0)
    image = sensor.get_tactile_image_output_port().Eval(sctx)
    assert isinstance(image, ImageRgb8U) and image.data.shape == (300, 400, 3)
    diff = image.data.astype(float) - sensor.renderer.reference_image.astype(float)
    sigma = CFG.noise_sigma * 255.0
    assert abs(diff.mean()) < 0.2
    assert 0.9 * sigma < diff.std() < 1.1 * sigma
    assert np.abs(diff).max() <= 6.5 * sigma


# ------------------------------------------------------------------- 2. normal force integral
@pytest.mark.parametrize("force_n", [2.0, 5.0, 10.0])
def test_plate_pressure_integral_matches_applied_force(plate_scene, force_n):
    _, sctx = _settle(plate_scene, force_n)
    sensor = plate_scene.sensor
    p = sensor.get_pressure_map_output_port().Eval(sctx).data[..., 0]
    integral = float(p.sum(dtype=np.float64)) * _pixel_area_m2()
    assert integral == pytest.approx(force_n, rel=0.05)
    wrench = sensor.get_contact_wrench_output_port().Eval(sctx)
    # Force on the pad pushes it along -z_S; no tangential load.
    assert wrench[5] == pytest.approx(-force_n, rel=0.02)
    assert np.linalg.norm(wrench[3:5]) < 0.02 * force_n


def test_sphere_pressure_integral_and_contact_area_grow_with_force(sphere_runs):
    areas = []
    for f, (frame, _) in sorted(sphere_runs.items()):
        integral = float(frame.pressure.sum(dtype=np.float64)) * _pixel_area_m2()
        assert integral == pytest.approx(f, rel=0.05), f
        areas.append(np.count_nonzero(frame.pressure > 0) * _pixel_area_m2())
        # Centred patch: pressure centroid near So.
        rows, cols = np.nonzero(frame.pressure)
        assert abs(cols.mean() - 199.5) < 3 and abs(rows.mean() - 149.5) < 3
        # Indentation from p H / E is consistent with the gel stiffness and visible in u_z.
        assert frame.markers[..., 2].min() < -0.1
        assert frame.max_indentation_mm < CFG.gel_thickness_m * 1e3
    assert areas[0] < areas[1] < areas[2]
    # Elastic foundation on a sphere: area ~ sqrt(force) (rough check of the scaling).
    assert areas[2] / areas[0] == pytest.approx(math.sqrt(5.0), rel=0.25)


def test_tactile_image_changes_only_around_the_contact(sphere_runs, sphere_scene):
    frame, _ = sphere_runs[5.0]
    diff = np.abs(frame.image.astype(float)
                  - sphere_scene.sensor.renderer.reference_image.astype(float)).max(axis=2)
    inside = np.zeros_like(diff, dtype=bool)
    inside[100:200, 150:250] = True  # ~6 mm square around the contact centre
    assert diff[inside].mean() > 3.0 * diff[~inside].mean()
    assert diff[inside].max() > 40


@pytest.mark.parametrize("variant", [
    dict(pad_on_body=True), dict(pad_registered_last=True), dict(indenter_hydroelastic=False)])
def test_pad_side_body_and_point_contact_fallback(variant):
    """Pad on a (welded) body, pad as id_N of the contact surface, and Drake's point-contact
    fallback all give the same force-consistent pressure and wrench."""
    scene = build_press_scene("sphere", config=CFG, **variant)
    ctx, sctx = _settle(scene, 5.0)
    cr = scene.plant.get_contact_results_output_port().Eval(
        scene.plant.GetMyContextFromRoot(ctx))
    pad = scene.sensor.pad_geometry_id
    if variant.get("indenter_hydroelastic", True):
        surface = cr.hydroelastic_contact_info(0).contact_surface()
        expected = surface.id_N() if variant.get("pad_registered_last") else surface.id_M()
        assert expected == pad
    else:
        assert cr.num_hydroelastic_contacts() == 0 and cr.num_point_pair_contacts() == 1
    frame = scene.sensor.get_frame(sctx)
    integral = float(frame.pressure.sum(dtype=np.float64)) * _pixel_area_m2()
    assert integral == pytest.approx(5.0, rel=0.05)
    assert frame.wrench[5] == pytest.approx(-5.0, rel=0.02)
    assert frame.markers[..., 2].min() < -0.1


# ------------------------------------------------------------------------------- 3. shear
@pytest.fixture(scope="module")
def shear_runs():
    scene = build_shear_scene(config=CFG)
    block = scene.plant.GetBodyByName("block")
    out = []
    for m in (0.05, 0.1, 0.2):
        _, sctx = _settle(scene, 10.0, setup=lambda pc, m=m: block.SetMass(pc, m))
        out.append((m, scene.sensor.get_frame(sctx)))
    return out


def test_shear_moves_markers_along_the_load(shear_runs):
    # In the shear scene x_S = world up, so gravity acts along -x_S in the pad plane.
    load_dir = np.array([-1.0, 0.0])
    mags = []
    for m, frame in shear_runs:
        uxy = frame.markers[..., :2].reshape(-1, 2)
        mean = uxy.mean(axis=0)
        cos = mean @ load_dir / np.linalg.norm(mean)
        assert cos > math.cos(math.radians(5.0)), (m, mean)
        mags.append(np.linalg.norm(mean))
        # Tangential force on the pad equals the weight.
        assert frame.wrench[3] == pytest.approx(-m * 9.81, rel=0.05)
        assert np.all(frame.markers[..., 2] <= 1e-9)  # pressed in, never pulled out
    assert mags[0] < mags[1] < mags[2]
    # Linear elastic shear: displacement proportional to the load.
    assert mags[2] / mags[0] == pytest.approx(4.0, rel=0.15)


def test_shear_traction_is_limited_by_friction():
    cfg = GelSightConfig(blur_sigma_mm=0.0, friction_coefficient=0.2, noise_sigma=0.0)
    r = GelSightRenderer(cfg)
    # A 10 x 10 mm square patch, uniform pressure, pulled sideways by more than mu N.
    V = np.array([[-5e-3, -5e-3, 0], [5e-3, -5e-3, 0], [5e-3, 5e-3, 0], [-5e-3, 5e-3, 0]])
    P = np.full(4, 1e4)  # 1 N over 1 cm^2
    T = np.array([[0, 1, 2], [0, 2, 3]])
    marker_x = []
    for ft in (0.1, 0.5, 5.0):
        F = np.array([0, 0, 0, ft, 0, -1.0])
        frame = r.render([PadContact(F_So_S=F, vertices_S=V, pressures=P, triangles=T)])
        marker_x.append(frame.markers[4:6, 6:8, 0].mean())
    u_cap = 0.2 * 1e4 * cfg.gel_thickness_m / cfg.shear_modulus_pa * 1e3  # mm
    assert marker_x[0] == pytest.approx(0.1e4 * cfg.gel_thickness_m / cfg.shear_modulus_pa
                                        * 1e3, rel=0.02)
    assert marker_x[1] == pytest.approx(u_cap, rel=0.02)
    assert marker_x[2] == pytest.approx(u_cap, rel=0.02)


def test_a_twisted_patch_inside_one_texel_stays_finite():
    """A contact patch smaller than one texel under torsion: its traction field's polar moment
    is at least one texel's (before, J was a rounding residue and the traction overflowed, as in a
    pouring demonstration of session 14). Markers stay finite and within the gel's thickness."""
    cfg = GelSightConfig(blur_sigma_mm=0.0, noise_sigma=0.0)
    r = GelSightRenderer(cfg)
    a = r.pc_m
    F = np.array([0, 0, 2e-3, 0.05, 0.0, -0.5])  # 2 mN m of torsion, 50 mN of shear, 0.5 N normal
    tri = np.array([[-0.1 * a, -0.1 * a, 0], [0.1 * a, -0.1 * a, 0], [0, 0.1 * a, 0]])
    for i, j in ((0, 0), (0, 7), (10, 14), (60, 70)):
        V = tri + [r.xc[j], r.yc[i], 0.0]
        with np.errstate(all="raise"):
            frame = r.render([PadContact(F_So_S=F, vertices_S=V, pressures=np.full(3, 2e4),
                                         triangles=np.array([[0, 1, 2]]))])
        assert np.isfinite(frame.markers).all()
        assert np.abs(frame.markers).max() < cfg.gel_thickness_m * 1e3


# ------------------------------------------------------------------------ 4. line contact
@pytest.mark.parametrize("angle_deg", [30.0, -55.0])
def test_cylinder_stripe_orientation(angle_deg):
    scene = build_press_scene("cylinder", angle_deg=angle_deg, config=CFG)
    _, sctx = _settle(scene, 5.0)
    p = scene.sensor.get_frame(sctx).pressure.astype(np.float64)
    rows, cols = np.mgrid[0:p.shape[0], 0:p.shape[1]]
    w = p / p.sum()
    cx, cy = (w * cols).sum(), (w * rows).sum()
    cxx = (w * (cols - cx) ** 2).sum()
    cyy = (w * (rows - cy) ** 2).sum()
    cxy = (w * (cols - cx) * (rows - cy)).sum()
    # Columns run along +x_S and rows along +y_S, so the image angle is the pad angle.
    theta = 0.5 * math.degrees(math.atan2(2 * cxy, cxx - cyy))
    err = (theta - angle_deg + 90.0) % 180.0 - 90.0
    assert abs(err) < 3.0, theta
    eig = np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))
    assert eig[1] > 4.0 * eig[0]  # a stripe, not a blob


# ---------------------------------------------------------------------------- 5. determinism
def _square_contact(force_n=2.0):
    V = np.array([[-4e-3, -3e-3, -1e-4], [4e-3, -3e-3, -1e-4], [4e-3, 3e-3, -1e-4],
                  [-4e-3, 3e-3, -1e-4]])
    P = np.array([1e4, 3e4, 2e4, 1e4])
    T = np.array([[0, 1, 2], [0, 2, 3]])
    F = np.array([0.0, 0.0, 0.0, 0.2, -0.1, -force_n])
    return [PadContact(F_So_S=F, vertices_S=V, pressures=P, triangles=T)]


def test_images_are_deterministic_in_seed_and_sample_index():
    a = GelSightRenderer(GelSightConfig(seed=3))
    b = GelSightRenderer(GelSightConfig(seed=3))
    c = GelSightRenderer(GelSightConfig(seed=4))
    contact = _square_contact()
    fa, fb = a.render(contact, sample_index=7), b.render(contact, sample_index=7)
    assert np.array_equal(fa.image, fb.image)
    assert np.array_equal(fa.pressure, fb.pressure)
    assert np.array_equal(fa.markers, fb.markers)
    fc = c.render(contact, sample_index=7)
    assert not np.array_equal(fa.image, fc.image)
    assert np.array_equal(fa.pressure, fc.pressure)  # noise only touches the image
    fd = a.render(contact, sample_index=8)
    assert not np.array_equal(fa.image, fd.image)
    noise_diff = fa.image.astype(float) - fc.image.astype(float)
    assert 1.2 * 7 < noise_diff.std() < 1.6 * 7  # two independent sigma-7 noises
    quiet = GelSightRenderer(GelSightConfig(noise_sigma=0.0))
    assert np.array_equal(quiet.render([], 5).image, quiet.reference_image)


def test_simulation_is_deterministic(sphere_scene, sphere_runs):
    frame, _ = sphere_runs[2.0]
    _, sctx = _settle(sphere_scene, 2.0)
    again = sphere_scene.sensor.get_frame(sctx)
    assert again.sample_index == frame.sample_index
    assert np.array_equal(again.image, frame.image)
    assert np.array_equal(again.pressure, frame.pressure)


# ---------------------------------------------------------------------- 6. bad values / names
@pytest.mark.parametrize("field,value", [
    ("gel_modulus_pa", -3e5), ("gel_modulus_pa", 0.0), ("image_width", 0),
    ("image_height", -5), ("internal_scale", 3), ("update_rate_hz", 0.0),
    ("pixel_size_mm", float("nan")), ("gel_thickness_m", 0.0), ("poisson_ratio", 0.5),
    ("noise_sigma", -0.01), ("marker_rows", 0), ("friction_coefficient", -1.0),
    ("light_elevation_deg", 95.0), ("indentation_source", "magic"),
    ("pressure_normalization", "none"), ("light_colors", ((1, 0, 0), (0, 1, 0))),
    ("marker_darkness", 1.5), ("seed", -1), ("frame_stride", 0), ("frame_stride", 1.5),
])
def test_bad_config_raises_with_name_and_range(field, value):
    with pytest.raises(ValueError, match=field) as info:
        GelSightConfig(**{field: value})
    assert "must" in str(info.value)


def test_missing_background_file_raises(tmp_path):
    with pytest.raises(ValueError, match="background_image"):
        GelSightRenderer(GelSightConfig(background_image=str(tmp_path / "nope.png")))


def _bare_pad_plant():
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=0.002, contact_model="hydroelastic_with_fallback",
                             discrete_contact_approximation="sap"), builder)
    body = plant.AddRigidBody("finger")
    plant.RegisterCollisionGeometry(body, RigidTransform(), Box(0.02, 0.02, 0.003),
                                    "gelsight_pad", _compliant())
    plant.RegisterCollisionGeometry(body, RigidTransform([0, 0, 0.01]), Box(0.02, 0.02, 0.003),
                                    "knuckle", _compliant())
    plant.Finalize()
    return builder, plant, scene_graph


def _compliant():
    from pydrake.geometry import AddCompliantHydroelasticProperties, ProximityProperties

    props = ProximityProperties()
    AddCompliantHydroelasticProperties(1e-3, 3e5, props)
    return props


def test_unknown_names_raise_and_list_the_available_ones():
    builder, plant, scene_graph = _bare_pad_plant()
    with pytest.raises(ValueError, match=r"unknown pad geometry 'pad'.*gelsight_pad.*knuckle"):
        AddGelSightSensor(builder, plant, scene_graph, "finger", "pad", "finger", CFG)
    with pytest.raises(ValueError, match=r"unknown body 'fingr'.*finger"):
        AddGelSightSensor(builder, plant, scene_graph, "fingr", "gelsight_pad", "finger", CFG)
    with pytest.raises(ValueError, match=r"unknown sensing frame 'gelsight_left'.*finger"):
        AddGelSightSensor(builder, plant, scene_graph, "finger", "gelsight_pad",
                          "gelsight_left", CFG)
    # The body frame itself is a valid sensing frame; the sensor wires into the plant.
    with pytest.warns(UserWarning, match="stiffness"):
        sensor = AddGelSightSensor(builder, plant, scene_graph, "finger", "gelsight_pad",
                                   "finger", GelSightConfig(gel_modulus_pa=1e5))
    assert sensor.get_name() == "gelsight_finger"
    assert {sensor.get_input_port(i).get_name() for i in range(sensor.num_input_ports())} \
        == {"contact_results", "body_poses"}
    assert {sensor.get_output_port(i).get_name() for i in range(sensor.num_output_ports())} \
        == {"tactile_image", "pressure_map", "marker_displacement", "contact_wrench"}


# ---------------------------------------------------------------- 7. learning preprocessing
def test_tactile_difference_image_hand_made():
    first = np.array([[[0, 128, 255], [100, 100, 100]]], dtype=np.uint8)
    frame = np.array([[[255, 128, 0], [151, 49, 100]]], dtype=np.uint8)
    out = tactile_difference_image(frame, first)
    assert out.dtype == np.float32 and out.shape == (1, 2, 3)
    expected = np.array([[[1.0, 0.5, 0.0], [0.5 + 51 / 255, 0.5 - 51 / 255, 0.5]]])
    np.testing.assert_allclose(out, expected, atol=1e-6)
    floats = tactile_difference_image(np.array([0.9, 0.1, 0.3]), np.array([0.2, 0.8, 0.3]))
    np.testing.assert_allclose(floats, [1.0, 0.0, 0.5], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        tactile_difference_image(frame, first[:, :1])


# ---------------------------------------------------------- 8. periodic, not per physics step
def test_frames_are_sampled_periodically_not_per_step(sphere_scene, monkeypatch):
    renderer = sphere_scene.sensor.renderer
    calls = []
    original = renderer.render

    def counting(contacts, sample_index=0, t=float("nan"), timings=None):
        calls.append(sample_index)
        return original(contacts, sample_index, t, timings)

    monkeypatch.setattr(renderer, "render", counting)
    ctx = sphere_scene.make_context(5.0, q0=0.0)
    sim = Simulator(sphere_scene.diagram, ctx)
    sctx = sphere_scene.sensor.GetMyContextFromRoot(ctx)
    port = sphere_scene.sensor.get_tactile_image_output_port()
    sim.AdvanceTo(0.040)
    img_a = port.Eval(sctx).data.copy()
    sim.AdvanceTo(0.060)  # same 30 Hz sample window [1/30, 2/30)
    img_b = port.Eval(sctx).data.copy()
    assert np.array_equal(img_a, img_b)
    sim.AdvanceTo(0.25)
    assert calls == list(range(8))  # t = 0, 1/30, ..., 7/30 over 125 physics steps
    assert sphere_scene.sensor.get_frame(sctx).sample_index == 7


def test_frame_stride_computes_every_nth_frame_at_the_full_rate_sample_times():
    """frame_stride 3: frames 0, 3, 6 of the 30 Hz sensor, identical to the full-rate ones
    (same sample time, index and noise), each held until the next."""
    images = {}
    for stride in (1, 3):
        scene = build_press_scene("sphere", config=dataclasses.replace(CFG, frame_stride=stride))
        assert scene.sensor.config.frame_rate_hz == 30.0 / stride
        ctx = scene.make_context(5.0, q0=0.0)
        sim = Simulator(scene.diagram, ctx)
        sctx = scene.sensor.GetMyContextFromRoot(ctx)
        for k in range(8):
            sim.AdvanceTo(k / 30.0 + 1e-4)
            frame = scene.sensor.get_frame(sctx)
            images[stride, k] = (frame.sample_index, frame.image.copy(), frame.wrench.copy())
    for k in range(8):
        held = 3 * (k // 3)
        assert images[3, k][0] == held
        np.testing.assert_array_equal(images[3, k][1], images[1, held][1])
        np.testing.assert_array_equal(images[3, k][2], images[1, held][2])
    assert not np.array_equal(images[1, 6][1], images[1, 0][1])  # the sphere pressed in between


# --------------------------------------------------------------------------- image helpers
def test_rasteriser_matches_brute_force_on_random_triangles():
    rng = np.random.default_rng(1)
    tri = rng.uniform(-5, 45, size=(40, 3, 2))
    vals = rng.uniform(0, 10, size=(40, 3, 1))
    rows, cols = 40, 50
    yy, xx = np.mgrid[0:rows, 0:cols].astype(float)
    for t, v in zip(tri, vals, strict=True):
        out = rasterize_linear(t[None], v[None], (rows, cols))[0]
        (x0, y0), (x1, y1), (x2, y2) = t
        den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        l0 = ((y1 - y2) * (xx - x2) + (x2 - x1) * (yy - y2)) / den
        l1 = ((y2 - y0) * (xx - x2) + (x0 - x2) * (yy - y2)) / den
        l2 = 1 - l0 - l1
        inside = (l0 >= 1e-9) & (l1 >= 1e-9) & (l2 >= 1e-9)
        ref = l0 * v[0, 0] + l1 * v[1, 0] + l2 * v[2, 0]
        np.testing.assert_allclose(out[inside], ref[inside], rtol=1e-5, atol=1e-5)
        outside = (l0 < -1e-6) | (l1 < -1e-6) | (l2 < -1e-6)
        assert np.all(out[outside] == 0)


def test_rasterised_integral_matches_exact_integral():
    # Fine fan of triangles (a hexagon) with a linear field: sum * pixel area = exact integral.
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    pts = np.c_[50 + 30 * np.cos(ang), 37 + 25 * np.sin(ang)]
    tris = np.array([[pts[0], pts[i], pts[i + 1]] for i in range(1, 5)])
    vals = (1.0 + 0.01 * tris[..., 0] + 0.02 * tris[..., 1])[..., None]
    out = rasterize_linear(tris, vals, (75, 100))[0]
    a = tris[:, 1] - tris[:, 0]
    b = tris[:, 2] - tris[:, 0]
    exact = (0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) * vals[..., 0].mean(1)).sum()
    assert out.sum() == pytest.approx(exact, rel=0.01)


def test_pressure_heatmap_and_png(tmp_path, sphere_runs):
    import cv2

    frame, _ = sphere_runs[5.0]
    heat = pressure_heatmap(frame.pressure)
    assert heat.dtype == np.uint8 and heat.shape == (300, 400, 3)
    assert np.array_equal(pressure_heatmap(np.zeros((3, 4))), pressure_heatmap(np.zeros((3, 4))))
    path = tmp_path / "gel.png"
    write_png(path, frame.image)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, frame.image)


def test_other_resolution_and_rate():
    cfg = GelSightConfig(image_width=160, image_height=120, pixel_size_mm=0.15,
                         internal_scale=2, update_rate_hz=10.0, marker_rows=5, marker_cols=7,
                         gel_modulus_pa=6e5)
    scene = build_press_scene("sphere", config=cfg)
    _, sctx = _settle(scene, 5.0, t=0.25)
    frame = scene.sensor.get_frame(sctx)
    assert frame.image.shape == (120, 160, 3) and frame.sample_index == 2
    assert frame.markers.shape == (5, 7, 3)
    integral = float(frame.pressure.sum(dtype=np.float64)) * (0.15e-3) ** 2
    assert integral == pytest.approx(5.0, rel=0.05)
    assert scene.sensor.get_marker_displacement_output_port().size() == 5 * 7 * 3

