"""The shipped models: generated from mulsa_drake.geometry, parse offline, match the Panda data."""

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

import mulsa_drake
from mulsa_drake import geometry as g
from mulsa_drake import modelgen
from mulsa_drake.paths import add_model_packages, model_url, models_dir


def test_committed_models_match_generator():
    for rel, text in modelgen.generated_files().items():
        path = models_dir() / rel
        assert path.is_file(), f"{rel} missing: run python -m mulsa_drake.modelgen"
        now = path.read_bytes() if isinstance(text, bytes) else path.read_text()
        assert now == text, f"{rel} is stale: run python -m mulsa_drake.modelgen"


def _panda_plant():
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    add_model_packages(parser.package_map())
    arm = parser.AddModels(url=model_url("panda/panda_arm.urdf"))[0]
    hand = parser.AddModels(url=model_url("panda/panda_hand_gelsight.urdf"))[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0"))
    plant.WeldFrames(plant.GetFrameByName("panda_link8"), plant.GetFrameByName("panda_hand"),
                     RigidTransform(RotationMatrix.MakeZRotation(g.HAND_YAW_ON_FLANGE)))
    plant.Finalize()
    return plant, arm, hand


def test_panda_kinematics_limits_and_masses():
    plant, arm, hand = _panda_plant()
    assert plant.num_positions(arm) == 7 and plant.num_positions(hand) == 2
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    for i, (l, h) in enumerate(g.PANDA_JOINT_LIMITS):
        assert lo[i] == pytest.approx(l) and hi[i] == pytest.approx(h)
    assert lo[7:] == pytest.approx([0, 0]) and hi[7:] == pytest.approx([g.FINGER_TRAVEL] * 2)
    for i, m in enumerate(g.PANDA_LINK_MASSES):
        assert plant.GetBodyByName(f"panda_link{i + 1}").default_mass() == pytest.approx(m)
    for i in range(7):
        joint = plant.GetJointByName(f"panda_joint{i + 1}")
        assert joint.velocity_upper_limits()[0] == pytest.approx(g.PANDA_MAX_VELOCITY[i])
        act = plant.GetJointActuatorByName(f"panda_motor{i + 1}")
        assert act.effort_limit() == pytest.approx(g.PANDA_MAX_TORQUE[i])
    # Inertias are physically valid (triangle inequality holds for all links).
    ctx = plant.CreateDefaultContext()
    for i in range(1, 8):
        M = plant.GetBodyByName(f"panda_link{i}").CalcSpatialInertiaInBodyFrame(ctx)
        assert M.IsPhysicallyValid()
    # Ready pose: the flange of a real Panda sits at (0.307, 0, 0.590) m pointing down.
    plant.SetPositions(ctx, arm, np.array(g.PANDA_READY_Q))
    X_WF = plant.GetFrameByName("panda_link8").CalcPoseInWorld(ctx)
    assert X_WF.translation() == pytest.approx([0.3069, 0.0, 0.5903], abs=2e-3)
    assert X_WF.rotation().matrix()[:, 2] == pytest.approx([0, 0, -1], abs=1e-6)
    X_WT = plant.GetFrameByName("panda_hand_tcp").CalcPoseInWorld(ctx)
    assert X_WF.translation()[2] - X_WT.translation()[2] == pytest.approx(g.FINGERTIP_Z)


def test_gelsight_pads_and_sensing_frames():
    plant, arm, hand = _panda_plant()
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, arm, np.array(g.PANDA_READY_Q))
    plant.SetPositions(ctx, hand, np.array([0.02, 0.02]))
    X_L = plant.GetFrameByName("gelsight_left").CalcPoseInWorld(ctx)
    X_R = plant.GetFrameByName("gelsight_right").CalcPoseInWorld(ctx)
    # The two gel surfaces face each other, 2 x 20 mm apart, normals (+z) pointing inwards.
    gap = X_R.translation() - X_L.translation()
    assert np.linalg.norm(gap) == pytest.approx(0.04, abs=1e-6)
    assert X_L.rotation().matrix()[:, 2] == pytest.approx(gap / np.linalg.norm(gap), abs=1e-5)
    assert X_R.rotation().matrix()[:, 2] == pytest.approx(-gap / np.linalg.norm(gap), abs=1e-5)
    # +x points along the finger towards the tip (down at the ready pose).
    assert X_L.rotation().matrix()[:, 0] == pytest.approx([0, 0, -1], abs=1e-5)


def test_packing_bases_parse_offline():
    for base in g.PRINTED_BASES:
        plant = MultibodyPlant(0.001)
        parser = Parser(plant)
        add_model_packages(parser.package_map())
        parser.AddModels(url=model_url(f"packing/base_{base}.sdf"))
        parser.AddModels(url=model_url("packing/peg.sdf"))
        plant.Finalize()
        assert plant.GetBodyByName("peg").default_mass() == pytest.approx(g.PEG_MASS)


def test_slope_geometry_is_45_degrees():
    box = [b for b in g.bump_boxes("hard_slanted") if b.name == "bump_slope"][0]
    assert box.pitch == pytest.approx(math.pi / 4)
    # The slope's top edge midpoint lies on z = -(SLOPE_OFFSET + x).
    R = RotationMatrix.MakeYRotation(box.pitch).matrix()
    top_mid = np.array(box.center) + R @ np.array([0, 0, box.size[2] / 2])
    assert top_mid[2] == pytest.approx(-(g.SLOPE_OFFSET + top_mid[0]))


def test_camera_renders_low_poly_arm_and_meshcat_the_primitives():
    # The camera (perception role) gets one capsule mesh per arm link instead of the
    # cylinder + two spheres Meshcat shows (VTK's spheres cost ~0.6 ms a frame each).
    from pydrake.geometry import Mesh, Role, SceneGraph

    plant = MultibodyPlant(0.0)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    parser = Parser(plant)
    add_model_packages(parser.package_map())
    parser.AddModels(url=model_url("panda/panda_arm.urdf"))
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    seen = {r: {inspector.GetName(i).split("::")[-1]: i for i in inspector.GetAllGeometryIds(r)}
            for r in (Role.kIllustration, Role.kPerception)}
    for i in range(8):
        camera = seen[Role.kPerception][f"link{i}_camera"]
        assert isinstance(inspector.GetShape(camera), Mesh)
        assert f"link{i}_camera" not in seen[Role.kIllustration]
        assert {f"link{i}_body", f"link{i}_cap0", f"link{i}_cap1"} <= set(seen[Role.kIllustration])
    assert not any("_cap" in n or n.endswith("_body") for n in seen[Role.kPerception])
    # Each mesh is the capsule of the same size: every vertex lies at distance r from the
    # segment the primitives span.
    for i, (p0, p1, r) in modelgen._arm_capsules().items():
        v = np.array([[float(x) for x in line.split()[1:]] for line in
                      (models_dir() / f"panda/meshes/link{i}_camera.obj").read_text().splitlines()
                      if line.startswith("v ")])[: modelgen.capsule_vertex_count()]  # then the housing
        a, b = np.asarray(p0, float), np.asarray(p1, float)
        u = np.clip((v - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        dist = np.linalg.norm(v - (a + u[:, None] * (b - a)), axis=1)
        assert dist == pytest.approx(np.full(len(v), r), abs=2e-6)


@pytest.mark.parametrize("task,base", [("pouring", None), ("packing", "soft_slanted")])
def test_camera_meshes_render_like_the_primitives(task, base):
    """The camera draws one mesh per body (palette textures for several colours); drawing the
    primitives Meshcat shows instead gives the same frame (mean difference < 0.3 grey levels,
    under 0.3 % of the pixels off by more than 10: edge pixels of the low-poly capsules)."""
    from pydrake.geometry import PerceptionProperties, RenderLabel, Role

    from mulsa_drake.config import Scenario
    from mulsa_drake.station import build_station

    def frame(primitives: bool):
        sc = Scenario()
        sc.task = task
        if base:
            sc.packing.base = base
        sc.gelsight.enabled = sc.microphone.enabled = False
        station = build_station(sc.validate())
        sg, ins = station.scene_graph, station.scene_graph.model_inspector()
        perceived = set(ins.GetAllGeometryIds(Role.kPerception))
        bodies = [ins.GetFrameId(i) for i in perceived]
        assert len(bodies) == len(set(bodies)), "one camera geometry per body"
        if primitives:
            sid = station.plant.get_source_id()
            for gid in perceived:
                if ins.GetName(gid).endswith(("camera", "camera_mesh")):
                    sg.RemoveRole(sid, gid, Role.kPerception)
            for gid in ins.GetAllGeometryIds(Role.kIllustration):
                if gid in perceived:
                    continue
                props = PerceptionProperties()
                props.AddProperty("phong", "diffuse",
                                  ins.GetIllustrationProperties(gid).GetProperty("phong", "diffuse"))
                props.AddProperty("label", "id", RenderLabel(1))
                sg.AssignRole(sid, gid, props)
        ctx = station.diagram.CreateDefaultContext()
        cam = station.systems["camera"].sensor
        return cam.color_image_output_port().Eval(cam.GetMyContextFromRoot(ctx)).data[..., :3].astype(int)

    meshes, prims = frame(False), frame(True)
    d = np.abs(meshes - prims)
    assert d.mean() < 0.3 and (d.max(-1) > 10).mean() < 0.003, (d.mean(), (d.max(-1) > 10).mean())
    assert meshes.std() > 10  # the scene is in view, not a blank frame


def test_models_dir_belongs_to_the_checkout_the_package_was_imported_from(tmp_path):
    """Another checkout on PYTHONPATH reads its own models, not the editable install's:
    with the installed package data taken first, a model edited and regenerated in a second
    checkout was silently simulated from the first checkout's files."""
    src = Path(mulsa_drake.__file__).resolve().parent
    (tmp_path / "mulsa_drake").mkdir()
    for name in ("__init__.py", "paths.py"):
        shutil.copy(src / name, tmp_path / "mulsa_drake" / name)
    (tmp_path / "models").mkdir()
    shutil.copy(models_dir() / "package.xml", tmp_path / "models" / "package.xml")
    out = subprocess.run([sys.executable, "-c", "from mulsa_drake.paths import models_dir; print(models_dir())"],
                         cwd=tmp_path, env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, check=True).stdout.strip()
    assert Path(out) == tmp_path / "models"
    assert models_dir() == src.parent / "models"  # this checkout's own
