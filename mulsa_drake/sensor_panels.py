"""Live sensor panels in Meshcat: the camera, both GelSight pads and the microphone.

:class:`SensorPanels` is a state-free LeafSystem with one periodic publish event
(default 5 Hz, never per physics step). At each publish it draws, into the Meshcat
3D scene, one flat panel per connected sensor stream, beside the robot and facing
the default Meshcat view (which looks at the origin from +x, so the board lies in a
plane x = const with the image's right along +y and its up along +z):

====================================  ===========================================
Meshcat path                          shows (input port)
====================================  ===========================================
``/sensor_panels/camera``             ``camera.rgb_image`` (ImageRgba8U)
``/sensor_panels/gelsight_left``      ``gelsight_left.tactile_image`` (ImageRgb8U)
``/sensor_panels/gelsight_right``     ``gelsight_right.tactile_image``
``/sensor_panels/microphone``         log-mel spectrogram (32 mels, 20 ms columns) of
                                      the last ``spectrogram_s`` (2 s) of
                                      ``microphone.audio_buffer``, scrolling: time to
                                      the right, high frequency up (magma)
``/sensor_panels/microphone_level``   level meter: rms of the newest 50 ms in dBFS,
                                      -80 (empty) to 0 (full)
``/sensor_panels/<name>_label``       the panel's name written above it (static)
====================================  ===========================================

A panel is a grid mesh (``Meshcat.SetTriangleColorMesh``) with one vertex per
sampled pixel, coloured with that pixel (three.js interpolates between vertices),
so it looks like a low-resolution texture; :func:`image_panel_mesh` is the pure
image-to-mesh function (nearest-pixel sampling on at most ``grid`` vertices, e.g.
64 x 48 for the 320 x 240 camera). Only the streams given to the constructor get
input ports; :func:`add_sensor_panels` connects the ones a station exports, so
disabled sensors simply have no panel.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgb8U, ImageRgba8U

ROOT = "/sensor_panels"
CAMERA = "camera.rgb_image"
TACTILE_LEFT = "gelsight_left.tactile_image"
TACTILE_RIGHT = "gelsight_right.tactile_image"
AUDIO = "microphone.audio_buffer"
IMAGE_STREAMS = (CAMERA, TACTILE_LEFT, TACTILE_RIGHT)
STREAMS = IMAGE_STREAMS + (AUDIO,)

#: panel name, centre (y, z) in the board frame, size (width, height) in m, vertex grid (cols, rows)
LAYOUT = {
    "camera": ((0.0, 1.02), (0.48, 0.36), (64, 48)),
    "gelsight_left": ((-0.125, 0.70), (0.23, 0.1725), (40, 30)),
    "gelsight_right": ((0.125, 0.70), (0.23, 0.1725), (40, 30)),
    "microphone": ((-0.03, 0.44), (0.42, 0.18), (100, 32)),  # 2 s of 20 ms hops, 32 mels
    "microphone_level": ((0.215, 0.44), (0.03, 0.18), (2, 32)),
}
PANEL_OF = {CAMERA: "camera", TACTILE_LEFT: "gelsight_left", TACTILE_RIGHT: "gelsight_right", AUDIO: "microphone"}
LABELS = {"camera": "camera", "gelsight_left": "GelSight left", "gelsight_right": "GelSight right",
          "microphone": "microphone (log-mel, level)"}
#: default pose of the board in the world: beside the robot (+y, on the default view's right)
DEFAULT_X_WB = RigidTransform([0.3, 0.95, 0.0])
LEVEL_RANGE_DB = (-80.0, 0.0)


def grid_faces(cols: int, rows: int) -> np.ndarray:
    """Faces (3, 2 (cols-1) (rows-1)) int32 of a row-major ``rows`` x ``cols`` vertex grid."""
    idx = np.arange(rows * cols, dtype=np.int32).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, c, b]), np.stack([b, c, d])], axis=1).astype(np.int32)


def sample_indices(n_pixels: int, n_vertices: int) -> np.ndarray:
    """Pixel indices sampled by ``min(n_vertices, n_pixels)`` vertices, first and last included."""
    n = max(1, min(int(n_vertices), int(n_pixels)))
    if n == 1:
        return np.zeros(1, dtype=int)
    return np.round(np.linspace(0.0, n_pixels - 1, n)).astype(int)


def image_panel_mesh(image, size=(0.48, 0.36), grid=(64, 48), centre=(0.0, 0.0), x: float = 0.0):
    """A flat image panel as a per-vertex-coloured grid mesh.

    Args:
        image: (H, W, C >= 3) uint8 (or float in [0, 1]) RGB(A) image, row 0 at the top.
        size: (width, height) of the panel in m.
        grid: at most (cols, rows) vertices; fewer when the image is smaller.
        centre: (y, z) of the panel's centre in the board frame.
        x: the board-frame x of the panel plane (the panel faces +x).

    Returns ``(vertices (3, N) float64, faces (3, M) int32, colors (3, N) float64 in
    [0, 1])``. Vertex ``k = i * cols + j`` (row ``i`` from the top, column ``j`` from
    the left) sits at ``y = centre_y - w/2 + j w / (cols - 1)``, ``z = centre_z + h/2 -
    i h / (rows - 1)`` and has the colour of pixel ``(rows_idx[i], cols_idx[j])`` with
    the indices of :func:`sample_indices` (nearest pixel, first and last row/column
    included); uint8 values are divided by 255.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"image must be (H, W, 3 or 4), got shape {img.shape}")
    H, W = img.shape[:2]
    r, c = sample_indices(H, grid[1]), sample_indices(W, grid[0])
    rows, cols = len(r), len(c)
    rgb = img[np.ix_(r, c)][..., :3].reshape(-1, 3).T.astype(np.float64)
    if np.issubdtype(img.dtype, np.integer):
        rgb /= 255.0
    rgb = np.clip(rgb, 0.0, 1.0)
    w, h = size
    ys = centre[0] - w / 2 + (np.arange(cols) * (w / (cols - 1)) if cols > 1 else np.full(1, w / 2))
    zs = centre[1] + h / 2 - (np.arange(rows) * (h / (rows - 1)) if rows > 1 else np.full(1, h / 2))
    Y, Z = np.meshgrid(ys, zs)  # (rows, cols)
    vertices = np.stack([np.full(Y.size, float(x)), Y.ravel(), Z.ravel()])
    if rows == 1 or cols == 1:  # degenerate grid: duplicate to get a drawable strip
        return image_panel_mesh(np.repeat(np.repeat(img[np.ix_(r, c)], 2, 0), 2, 1), size, (2 * cols, 2 * rows),
                                centre, x)
    return vertices, grid_faces(cols, rows), rgb


def _magma(values01: np.ndarray) -> np.ndarray:
    """(H, W) in [0, 1] -> (H, W, 3) uint8 RGB with OpenCV's magma colour map."""
    import cv2

    u8 = np.round(np.clip(values01, 0.0, 1.0) * 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA)[..., ::-1].copy()


def spectrogram_image(audio: np.ndarray, sample_rate: float, *, n_mels: int = 32, hop_s: float = 0.02,
                      dynamic_range: float = 12.0, decimate: int = 2) -> np.ndarray:
    """Log-mel spectrogram of ``audio`` as an RGB image (n_mels rows, high frequency at
    the top; one column per ``hop_s``), for display.

    mulsa_drake.audio's log-mel (25 ms Hann windows) in float32 on the signal averaged
    over ``decimate`` consecutive samples (22.05 kHz from 44.1 kHz: half the cost, all
    the contact sound that matters on screen). Colours (magma) span ``[max -
    dynamic_range, max]`` of the natural-log power (12 ~ 52 dB); silence is uniformly dark.
    """
    from mulsa_drake.audio import LOG_EPS, log_mel_spectrogram

    x = np.asarray(audio, np.float32)
    if decimate > 1:
        x = x[: len(x) // decimate * decimate].reshape(-1, decimate).mean(axis=1)
        sample_rate = sample_rate / decimate
    S = np.asarray(log_mel_spectrogram(x, sample_rate, n_mels=n_mels, hop_s=hop_s), np.float64)
    floor = float(np.log(LOG_EPS))  # exact silence
    lo = max(float(S.max()) - dynamic_range, floor) if S.size else floor
    return _magma(((S - lo) / dynamic_range)[::-1])


def level_db(audio: np.ndarray) -> float:
    """rms level in dBFS (full scale 1), floored at the meter's bottom."""
    a = np.asarray(audio, np.float64)
    rms = float(np.sqrt(np.mean(a * a))) if a.size else 0.0
    return max(LEVEL_RANGE_DB[0], 20.0 * np.log10(rms) if rms > 0 else LEVEL_RANGE_DB[0])


def level_image(db: float, rows: int = 32) -> np.ndarray:
    """A (rows, 2, 3) uint8 meter: lit from the bottom up to ``db`` (green, yellow over
    -20 dB, red over -6 dB), dark grey above."""
    lo, hi = LEVEL_RANGE_DB
    lit = int(round(np.clip((db - lo) / (hi - lo), 0.0, 1.0) * rows))
    img = np.full((rows, 2, 3), 40, np.uint8)
    for k in range(lit):  # k = 0 is the bottom row
        level = lo + (k + 0.5) / rows * (hi - lo)
        img[rows - 1 - k] = (230, 40, 40) if level > -6 else (230, 200, 40) if level > -20 else (40, 200, 60)
    return img


def label_image(text: str, height_px: int = 20, width_px: int | None = None) -> np.ndarray:
    """White text on a dark strip (OpenCV Hershey font), for the panel labels."""
    import cv2

    scale = height_px / 32.0
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    img = np.full((height_px, width_px or tw + 8, 3), 25, np.uint8)
    cv2.putText(img, text, (4, int(height_px * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


class SensorPanels(LeafSystem):
    """Publishes the sensor streams to Meshcat as image panels (see the module docstring).

    Args:
        meshcat: the pydrake.geometry.Meshcat to draw into.
        streams: the input ports to declare, a subset of :data:`STREAMS` (station port names).
        publish_hz: panel refresh rate (a periodic publish event; default 5 Hz).
        sample_rate: the microphone's sample rate (for the spectrogram), Hz.
        spectrogram_s: how much of ``microphone.audio_buffer`` the spectrogram shows, s.
        X_WB: pose of the panel board in the world.
        labels: whether to draw the panel names above the panels.
    """

    def __init__(self, meshcat, streams=STREAMS, *, publish_hz: float = 5.0, sample_rate: float = 44100.0,
                 spectrogram_s: float = 2.0, X_WB: RigidTransform = DEFAULT_X_WB, labels: bool = True,
                 buffer_size: int | None = None):
        super().__init__()
        if not publish_hz > 0:
            raise ValueError(f"publish_hz must be > 0, got {publish_hz}")
        unknown = [s for s in streams if s not in STREAMS]
        if unknown:
            raise ValueError(f"unknown sensor stream {unknown[0]!r}; allowed: {', '.join(STREAMS)}")
        self.meshcat = meshcat
        self.streams = tuple(s for s in STREAMS if s in streams)
        self.sample_rate = float(sample_rate)
        self.spectrogram_s = float(spectrogram_s)
        self.publish_hz = float(publish_hz)
        for s in self.streams:
            if s == AUDIO:
                if buffer_size is None:
                    raise ValueError("the microphone panel needs buffer_size (length of microphone.audio_buffer)")
                self.DeclareVectorInputPort(s, int(buffer_size))
            else:
                model = ImageRgba8U() if s == CAMERA else ImageRgb8U()
                self.DeclareAbstractInputPort(s, AbstractValue.Make(model))
        self.DeclarePeriodicPublishEvent(1.0 / self.publish_hz, 0.0, self._publish)
        meshcat.SetTransform(ROOT, X_WB)
        if labels:
            for s in self.streams:
                self._draw_label(PANEL_OF[s])

    def panel_paths(self) -> list[str]:
        """The Meshcat paths this system draws (labels excluded)."""
        names = [PANEL_OF[s] for s in self.streams] + (["microphone_level"] if AUDIO in self.streams else [])
        return [f"{ROOT}/{n}" for n in names]

    def _draw_label(self, name: str) -> None:
        (y, z), (w, h), _ = LAYOUT[name]
        if name == "microphone":  # spans the spectrogram and the level meter
            y, w = y + 0.0225, w + 0.045
        img = label_image(LABELS[name])
        lh = min(0.035, w * img.shape[0] / img.shape[1])
        lw = lh * img.shape[1] / img.shape[0]
        v, f, c = image_panel_mesh(img, (lw, lh), (img.shape[1], img.shape[0]),
                                   (y - w / 2 + lw / 2, z + h / 2 + 0.008 + lh / 2))
        self.meshcat.SetTriangleColorMesh(f"{ROOT}/{name}_label", v, f, c)

    def _draw(self, name: str, image: np.ndarray) -> None:
        centre, size, grid = LAYOUT[name]
        v, f, c = image_panel_mesh(image, size, grid, centre)
        self.meshcat.SetTriangleColorMesh(f"{ROOT}/{name}", v, f, c)

    def panel_images(self, context) -> dict[str, np.ndarray]:
        """The images the panels show now: panel name -> (H, W, 3 or 4) uint8."""
        out = {}
        for s in self.streams:
            port = self.GetInputPort(s)
            if not port.HasValue(context):
                continue
            if s == AUDIO:
                buf = np.asarray(port.Eval(context))
                n = min(len(buf), max(1, int(round(self.spectrogram_s * self.sample_rate))))
                out["microphone"] = spectrogram_image(buf[len(buf) - n:], self.sample_rate)
                m = min(len(buf), max(1, int(round(0.05 * self.sample_rate))))
                out["microphone_level"] = level_image(level_db(buf[len(buf) - m:]), LAYOUT["microphone_level"][2][1])
            else:
                out[PANEL_OF[s]] = np.asarray(port.Eval(context).data)
        return out

    def _publish(self, context):
        for name, image in self.panel_images(context).items():
            self._draw(name, image)


def add_sensor_panels(builder, station_system, meshcat, scenario=None, **kwargs) -> SensorPanels | None:
    """Adds a :class:`SensorPanels` fed by the sensor ports ``station_system`` (the station
    diagram, already in ``builder``) exports; None when it exports none.

    ``scenario`` (the station's) gives the microphone's sample rate; ``kwargs`` go to
    :class:`SensorPanels` (e.g. ``publish_hz``).
    """
    available = [s for s in STREAMS if station_system.HasOutputPort(s)]
    if not available:
        return None
    if AUDIO in available:
        kwargs.setdefault("buffer_size", station_system.GetOutputPort(AUDIO).size())
        if scenario is not None:
            kwargs.setdefault("sample_rate", scenario.microphone.sensor.sample_rate)
    panels = builder.AddNamedSystem("sensor_panels", SensorPanels(meshcat, available, **kwargs))
    for s in available:
        builder.Connect(station_system.GetOutputPort(s), panels.GetInputPort(s))
    return panels
