"""Live sensor panels in Meshcat: the image-to-mesh function, and a station publishing them."""

import msgspec
import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.framework import LeafSystem

from mulsa_drake.config import Scenario
from mulsa_drake.episodes import task_for
from mulsa_drake.sensor_panels import (
    AUDIO,
    CAMERA,
    LAYOUT,
    ROOT,
    SensorPanels,
    add_sensor_panels,
    image_panel_mesh,
    level_image,
    sample_indices,
)
from mulsa_drake.station import build_station
from mulsa_drake.tasks.common import EpisodeLoop


def _meshcat():
    params = MeshcatParams()
    params.port = 0
    return Meshcat(params)


def _published_mesh(meshcat, path):
    """(vertices (3, N), colors (3, N)) float32 of the mesh Meshcat holds at ``path``."""
    obj = msgspec.msgpack.decode(meshcat._GetPackedObject(path))["object"]
    attrs = obj["geometries"][0]["data"]["attributes"]
    arr = {k: np.frombuffer(attrs[k]["array"].data, np.float32).reshape(-1, 3).T for k in ("position", "color")}
    return arr["position"], arr["color"]


class _ZeroPolicy(LeafSystem):
    def __init__(self, d):
        super().__init__()
        self.DeclareVectorOutputPort("action", d, lambda context, out: out.SetFromVector(np.zeros(d)))


def test_image_panel_mesh_samples_known_pixels():
    img = np.zeros((6, 8, 4), np.uint8)
    img[..., 0] = np.arange(6)[:, None] * 40  # red encodes the row
    img[..., 1] = np.arange(8)[None, :] * 30  # green the column
    img[..., 2] = 7
    img[..., 3] = 255  # alpha is dropped
    v, f, c = image_panel_mesh(img, size=(0.8, 0.6), grid=(4, 3), centre=(1.0, 2.0), x=0.5)
    rows, cols = sample_indices(6, 3), sample_indices(8, 4)
    assert rows.tolist() == [0, 2, 5] and cols.tolist() == [0, 2, 5, 7]
    assert v.shape == (3, 12) and c.shape == (3, 12) and f.shape == (3, 2 * 3 * 2) and f.dtype == np.int32
    for i, r in enumerate(rows):
        for j, col in enumerate(cols):
            k = i * 4 + j
            assert c[:, k].tolist() == [r * 40 / 255, col * 30 / 255, 7 / 255]
    # Corners: top-left pixel at (-w/2, +h/2) of the centre, bottom-right at (+w/2, -h/2); plane x = 0.5.
    np.testing.assert_allclose(v[:, 0], [0.5, 0.6, 2.3])
    np.testing.assert_allclose(v[:, 11], [0.5, 1.4, 1.7])
    assert f.min() == 0 and f.max() == 11
    # A grid at least as fine as the image keeps every pixel.
    v, f, c = image_panel_mesh(img[..., :3], grid=(64, 48))
    np.testing.assert_array_equal(c.T.reshape(6, 8, 3), img[..., :3] / 255.0)


def test_level_meter_and_declared_ports():
    full = level_image(0.0, 8)  # full scale: all lit, red on top, green at the bottom
    assert (full != 40).any(axis=-1).all() and full[0, 0].tolist() == [230, 40, 40]
    assert full[-1, 0].tolist() == [40, 200, 60]
    assert (level_image(-80.0, 8) == 40).all()  # silence: dark
    meshcat = _meshcat()
    panels = SensorPanels(meshcat, [CAMERA])  # only the streams asked for get ports
    assert panels.num_input_ports() == 1 and panels.panel_paths() == [f"{ROOT}/camera"]
    assert meshcat.HasPath(f"{ROOT}/camera_label")
    with pytest.raises(ValueError, match="buffer_size"):
        SensorPanels(meshcat, [AUDIO])


def test_station_publishes_the_downsampled_sensor_images():
    sc = Scenario()  # all sensors on, small images (as tests/test_data.py)
    sc.packing.base = "left_flat"
    sc.packing.time_limit = 0.4
    sc.camera.width, sc.camera.height = 64, 48
    sc.gelsight.sensor.image_width, sc.gelsight.sensor.image_height = 80, 60
    sc.gelsight.sensor.pixel_size_mm = 0.3
    sc.validate()
    meshcat = _meshcat()
    station = build_station(sc, meshcat=meshcat)
    added = []

    def add(builder, station_system):
        added.append(add_sensor_panels(builder, station_system, meshcat, sc))

    policy = _ZeroPolicy(station.diagram.GetInputPort("action").size())
    loop = EpisodeLoop(station, policy, task_for(sc), add_systems=add)
    (panels,) = added
    assert panels.publish_hz == 5.0 and panels.num_input_ports() == 4
    assert not panels.HasAnyDirectFeedthrough() and panels.num_continuous_states() == 0
    # Publishes at 0, 0.2, 0.4; the episode times out at 0.4, so the scene shows the
    # sensors at t = 0.4, as the context does.
    outcome = loop.run(3)
    assert outcome.reason == "timeout" and loop.context.get_time() == pytest.approx(0.4)
    ctx = panels.GetMyContextFromRoot(loop.context)
    images = panels.panel_images(ctx)
    assert set(images) == {"camera", "gelsight_left", "gelsight_right", "microphone", "microphone_level"}
    assert images["camera"].shape == (48, 64, 4) and images["gelsight_left"].shape == (60, 80, 3)
    assert images["camera"][..., :3].std() > 1.0  # the camera sees the scene, not a blank image
    for name, image in images.items():
        path = f"{ROOT}/{name}"
        assert meshcat.HasPath(path) and meshcat.HasPath(path + "_label") == (name != "microphone_level")
        centre, size, grid = LAYOUT[name]
        v, _, c = image_panel_mesh(image, size, grid, centre)
        pv, pc = _published_mesh(meshcat, path)
        np.testing.assert_array_equal(pc, c.astype(np.float32))
        np.testing.assert_array_equal(pv, v.astype(np.float32))
    # The camera panel: 64 x 48 vertices, exactly the camera's pixels (same size here).
    _, pc = _published_mesh(meshcat, f"{ROOT}/camera")
    np.testing.assert_array_equal(pc.T.reshape(48, 64, 3), (images["camera"][..., :3] / 255.0).astype(np.float32))
