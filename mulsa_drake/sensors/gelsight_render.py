"""GelSight image model: configuration, numpy/OpenCV renderer and image helpers.

This module has no Drake dependency: it turns contact patches already expressed in the pad
sensing frame S (see :class:`PadContact`) into one :class:`GelSightFrame` (tactile image,
pressure map, marker displacements, contact wrench). :mod:`mulsa_drake.sensors.gelsight`
wraps it in a Drake ``LeafSystem``. The physics is documented in ``docs/gelsight.md``.

Grid convention (all images): the camera looks at the gel from behind, along +z_S. Pixel
(row r, column c) has its centre at ``x_S = (c + 0.5 - W/2) * pixel_size``,
``y_S = (r + 0.5 - H/2) * pixel_size``: columns run along +x_S, rows along +y_S, and the image
centre is the sensing-frame origin So.
"""


import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "GelSightConfig",
    "GelSightFrame",
    "GelSightRenderer",
    "PadContact",
    "SampleFields",
    "pressure_heatmap",
    "rasterize_linear",
    "tactile_difference_image",
    "write_png",
]

_INDENTATION_SOURCES = ("pressure", "geometric")
_PRESSURE_NORMALIZATIONS = ("solver_force", "field")
_STAMP_Q = 4  # sub-pixel quantisation of marker dot positions (1/4 pixel)


def _fail(name: str, value, allowed: str):
    raise ValueError(f"GelSightConfig.{name} = {value!r} is invalid: {allowed}")


@dataclass
class GelSightConfig:
    """Parameters of one GelSight pad sensor. Units are in the field names; defaults model a
    GelSight-style sensor (paper: 400 x 300 at 30 Hz) on a 24 x 18 mm, 3 mm thick pad."""

    image_width: int = 400
    """Tactile image width W in pixels (columns run along +x of the sensing frame)."""
    image_height: int = 300
    """Tactile image height H in pixels (rows run along +y of the sensing frame)."""
    update_rate_hz: float = 30.0
    """Sampling rate of all outputs (periodic update); never per physics step."""
    frame_stride: int = 1
    """Compute only every frame_stride-th frame of update_rate_hz (``frame_rate_hz``); the
    outputs hold it until the next one. Frames keep their sample times and indices (and so
    their noise), so a reader at the lower rate (the 10 Hz policy) gets the very frames of the
    full-rate sensor for 1 / frame_stride of the contact extraction."""
    pixel_size_mm: float = 0.06
    """Edge of one image pixel on the gel, mm. Default: 400 x 300 px cover 24 x 18 mm."""
    internal_scale: int = 4
    """Rasterisation / shading run on a grid `internal_scale` times coarser than the image and
    are upsampled bilinearly. Must divide image_width and image_height; 1 = full resolution."""
    gel_modulus_pa: float = 3.0e5
    """Young's modulus E of the elastomer, Pa (soft silicone 1e5..1e6)."""
    gel_thickness_m: float = 3.0e-3
    """Elastomer thickness H, m (GelSight gels are 2..4 mm). Elastic foundation: delta = p H / E."""
    poisson_ratio: float = 0.48
    """Poisson ratio nu of the gel (silicone is nearly incompressible); G = E / (2 (1 + nu))."""
    friction_coefficient: float = 1.0
    """Gel/object friction mu limiting the reconstructed shear traction, |tau| <= mu p."""
    indentation_source: str = "pressure"
    """'pressure': delta = p H / E (elastic foundation, default); 'geometric': delta = depth of
    the contact surface below the undeformed gel surface (-z_S of the surface)."""
    pressure_normalization: str = "solver_force"
    """'solver_force': scale each patch's hydroelastic pressure field so that its integral over
    the patch equals the normal force the contact solver applied (Drake's SAP model does not
    make the two agree; see docs/gelsight.md); 'field': use the reported field as is."""
    blur_sigma_mm: float = 0.6
    """Gaussian spreading of the elastomer applied to indentation and shear fields, mm."""
    light_azimuths_deg: list[float] = field(default_factory=lambda: [90.0, 210.0, 330.0])
    """Azimuth of each light about +z_S, measured from +x_S towards +y_S, degrees."""
    light_elevation_deg: float = 30.0
    """Elevation of the lights above the gel plane (grazing illumination), degrees, (0, 90)."""
    light_colors: list[list[float]] = field(default_factory=lambda: [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
    ])
    """RGB colour (each component in [0, 1]) of each light, same order as the azimuths."""
    light_gain: float = 150.0
    """Image levels (0..255) per unit change of cos(incidence) of a light (Lambertian)."""
    noise_sigma: float = 7.0 / 255.0
    """Standard deviation of additive Gaussian pixel noise, as a fraction of full scale."""
    noise_bank_size: int = 4
    """Number of precomputed noise fields (each frame uses a seeded random window of one)."""
    marker_rows: int = 10
    """Marker grid rows (along y_S)."""
    marker_cols: int = 14
    """Marker grid columns (along x_S)."""
    marker_radius_mm: float = 0.25
    """Radius of a drawn marker dot, mm."""
    marker_darkness: float = 0.75
    """Fraction of light a marker dot absorbs, [0, 1]."""
    draw_markers: bool = True
    """Draw the markers as dark dots (turn off if the background image already has them)."""
    point_contact_radius_mm: float = 1.0
    """Gaussian radius (sigma) used to spread a point-contact (non-hydroelastic) force, mm."""
    seed: int = 0
    """Seed of the sensor noise; images are a deterministic function of (seed, sample index)."""
    background_image: str | None = None
    """Optional path to a no-contact RGB image (resized to W x H); default: synthetic."""

    def __post_init__(self):
        self.validate()

    @property
    def frame_rate_hz(self) -> float:
        """The rate frames are computed at: update_rate_hz / frame_stride."""
        return self.update_rate_hz / self.frame_stride

    def validate(self) -> None:
        """Raises ValueError naming the first bad value and the allowed range."""
        for name in ("image_width", "image_height", "internal_scale", "marker_rows",
                     "marker_cols", "noise_bank_size", "frame_stride"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                _fail(name, v, "must be an integer >= 1")
        s = self.internal_scale
        if self.image_width % s or self.image_height % s:
            _fail("internal_scale", s, f"must divide image_width={self.image_width} and "
                  f"image_height={self.image_height}")

        def positive(name, hi=math.inf, note=""):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= hi):
                _fail(name, v, f"must be a finite number in (0, {hi}]{note}")

        positive("update_rate_hz", 1e4, " Hz")
        positive("pixel_size_mm", 10.0, " mm")
        positive("gel_modulus_pa", 1e9, " Pa (soft silicone gel: 1e5..1e6)")
        positive("gel_thickness_m", 0.05, " m (GelSight gels: 2e-3..4e-3)")
        positive("light_gain", 1e4)
        positive("marker_radius_mm", 5.0, " mm")
        positive("point_contact_radius_mm", 20.0, " mm")
        v = self.poisson_ratio
        if not (isinstance(v, (int, float)) and -1.0 < v < 0.5):
            _fail("poisson_ratio", v, "must be in (-1, 0.5)")
        for name, hi in (("friction_coefficient", 10.0), ("blur_sigma_mm", 10.0),
                         ("noise_sigma", 1.0), ("marker_darkness", 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= hi):
                _fail(name, v, f"must be a finite number in [0, {hi}]")
        if self.indentation_source not in _INDENTATION_SOURCES:
            _fail("indentation_source", self.indentation_source,
                  f"must be one of {_INDENTATION_SOURCES}")
        if self.pressure_normalization not in _PRESSURE_NORMALIZATIONS:
            _fail("pressure_normalization", self.pressure_normalization,
                  f"must be one of {_PRESSURE_NORMALIZATIONS}")
        e = self.light_elevation_deg
        if not (isinstance(e, (int, float)) and 0 < e < 90):
            _fail("light_elevation_deg", e, "must be in (0, 90) degrees")
        az, col = tuple(self.light_azimuths_deg), tuple(self.light_colors)
        if not 1 <= len(az) <= 4:
            _fail("light_azimuths_deg", az, "must list 1 to 4 lights")
        if len(az) != len(col):
            _fail("light_colors", col, f"must have one RGB triple per azimuth ({len(az)} azimuths)")
        for c in col:
            if len(c) != 3 or not all(0.0 <= float(x) <= 1.0 for x in c):
                _fail("light_colors", col, "each colour must be 3 values in [0, 1]")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) \
                or self.seed < 0:
            _fail("seed", self.seed, "must be an integer >= 0")

    @property
    def shear_modulus_pa(self) -> float:
        """G = E / (2 (1 + nu))."""
        return self.gel_modulus_pa / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def field_of_view_mm(self) -> tuple[float, float]:
        """(width along x_S, height along y_S) of the imaged gel area, mm."""
        return (self.image_width * self.pixel_size_mm, self.image_height * self.pixel_size_mm)


@dataclass
class PadContact:
    """One contact patch on the pad, expressed in the sensing frame S (SI units).

    Hydroelastic patches carry a triangulated contact surface with a piecewise-linear pressure
    field; point contacts (fallback) carry only the force and the contact point.
    """

    F_So_S: np.ndarray
    """Spatial force on the pad at So, expressed in S: [torque (N m, 3); force (N, 3)]."""
    vertices_S: np.ndarray | None = None
    """(n, 3) contact-surface vertices p_SV, m."""
    pressures: np.ndarray | None = None
    """(n,) pressure at the vertices, Pa."""
    triangles: np.ndarray | None = None
    """(m, 3) vertex indices of the surface triangles."""
    p_SC: np.ndarray | None = None
    """Point-contact point (3,), m; only for point contacts."""

    @property
    def is_point(self) -> bool:
        return self.vertices_S is None


class _Immutable:
    """Frames are shared between Drake state copies; never mutated after construction."""

    def __deepcopy__(self, memo):
        return self

    def __copy__(self):
        return self


@dataclass(frozen=True, eq=False)
class SampleFields(_Immutable):
    """What a contact sample renders to, apart from its wrench (see GelSightFrame)."""

    pressure_coarse: np.ndarray
    """(H / s, W / s) float32 contact pressure, Pa, on the internal grid (s = pressure_scale)."""
    markers: np.ndarray
    """(rows, cols, 3) float64 marker displacement [u_x, u_y, u_z] in S, mm (u_z < 0: in)."""
    image_source: object
    """The (H, W, 3) uint8 image, or a callable with no arguments that renders it."""
    num_contacts: int = 0
    pressure_force_n: float = 0.0
    max_indentation_mm: float = 0.0
    indentation_ratio: float = float("nan")
    field_force_ratio: float = float("nan")


@dataclass(frozen=True, eq=False)
class GelSightFrame(_Immutable):
    """One sample of the sensor (what the output ports expose). Arrays are read-only.

    A sample stores the pad's contacts (and its net wrench) when it is taken; the pressure
    field, the markers, the RGB image and the full-resolution pressure map are computed on
    first use (e.g. when an output port is evaluated) and then kept, so a sample nobody
    looks at costs only the contact extraction. They depend only on the sample (its contacts,
    the configuration and the sample index), not on when they are computed."""

    wrench: np.ndarray
    """(6,) net spatial force on the pad at So in S: [torque (N m); force (N)]."""
    sample_index: int = -1
    time: float = float("nan")
    pressure_scale: int = 1
    """Image pixels per internal-grid pixel (GelSightConfig.internal_scale)."""
    fields_source: object = None
    """A SampleFields, or a callable with no arguments that computes it."""

    @functools.cached_property
    def fields(self) -> SampleFields:
        src = self.fields_source
        return src() if callable(src) else src

    @property
    def pressure_coarse(self) -> np.ndarray:
        """(H / s, W / s) float32 contact pressure, Pa, on the internal grid."""
        return self.fields.pressure_coarse

    @property
    def markers(self) -> np.ndarray:
        """(rows, cols, 3) float64 marker displacement [u_x, u_y, u_z] in S, mm (u_z < 0:
        pressed in)."""
        return self.fields.markers

    @property
    def num_contacts(self) -> int:
        """Contact patches that pressed the pad."""
        return self.fields.num_contacts

    @property
    def pressure_force_n(self) -> float:
        """Integral of the pressure map over the image, N."""
        return self.fields.pressure_force_n

    @property
    def max_indentation_mm(self) -> float:
        """Peak (unblurred) indentation used for shading, mm."""
        return self.fields.max_indentation_mm

    @property
    def indentation_ratio(self) -> float:
        """Cross-check: sum(p H / E) / sum(geometric depth) over pressed surface vertices."""
        return self.fields.indentation_ratio

    @property
    def field_force_ratio(self) -> float:
        """Integral of the reported hydroelastic pressure field / solver normal force (all
        patches)."""
        return self.fields.field_force_ratio

    @functools.cached_property
    def image(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB tactile image."""
        src = self.fields.image_source
        img = src() if callable(src) else src
        img.setflags(write=False)
        return img

    @functools.cached_property
    def pressure(self) -> np.ndarray:
        """(H, W) float32 contact pressure, Pa, on the image grid: the internal grid upsampled
        bilinearly."""
        s, pc = self.pressure_scale, self.pressure_coarse
        if s == 1:
            return pc
        h, w = pc.shape
        if not pc.any():
            out = np.zeros((h * s, w * s), np.float32)
        else:
            out = cv2.resize(pc, (w * s, h * s), interpolation=cv2.INTER_LINEAR)
        out.setflags(write=False)
        return out


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


def rasterize_linear(xy_px: np.ndarray, values: np.ndarray, shape: tuple[int, int],
                     out: np.ndarray | None = None) -> np.ndarray:
    """Samples piecewise-linear fields on triangles at pixel centres (vectorised scanline).

    Args:
      xy_px: (T, 3, 2) triangle corners in pixel coordinates (pixel (r, c) centre at (c, r)).
      values: (T, 3, K) field values at the corners.
      shape: (rows, cols) of the grid.
      out: optional (K, rows, cols) float array to write into (pixels outside all triangles
        keep their value); a zero array is made if None.
    Returns (K, rows, cols). Every pixel centre inside (or on the edge of) a triangle gets the
    triangle's linear interpolant. Within one non-overlapping surface a pixel on a shared edge
    gets the same (continuous) value from both sides: assignment, no double counting.

    Work is proportional to the covered pixels: each triangle is cut into row spans.
    """
    rows, cols = shape
    k_fields = values.shape[2]
    if out is None:
        out = np.zeros((k_fields, rows, cols), dtype=np.float32)
    if len(xy_px) == 0:
        return out
    X, Y = xy_px[:, :, 0], xy_px[:, :, 1]
    ymin, ymax = Y.min(axis=1), Y.max(axis=1)
    xmin, xmax = X.min(axis=1), X.max(axis=1)
    ex1, ey1 = X[:, 1] - X[:, 0], Y[:, 1] - Y[:, 0]
    ex2, ey2 = X[:, 2] - X[:, 0], Y[:, 2] - Y[:, 0]
    den = ex1 * ey2 - ex2 * ey1
    eps = 1e-7  # pixels; closes cracks where an edge passes exactly through pixel centres
    r0 = np.maximum(np.ceil(ymin - eps), 0).astype(np.int64)
    r1 = np.minimum(np.floor(ymax + eps), rows - 1).astype(np.int64)
    keep = (r1 >= r0) & (np.abs(den) > 1e-12) & (xmax >= 0) & (xmin <= cols - 1)
    if not keep.any():
        return out
    if not keep.all():
        idx = np.flatnonzero(keep)
        X, Y, values = X[idx], Y[idx], values[idx]
        ex1, ey1, ex2, ey2, den = ex1[idx], ey1[idx], ex2[idx], ey2[idx], den[idx]
        r0, r1 = r0[idx], r1[idx]
    # Plane coefficients v = alpha x + beta y + gamma of every field on every triangle.
    dv1 = values[:, 1, :] - values[:, 0, :]
    dv2 = values[:, 2, :] - values[:, 0, :]
    inv = (1.0 / den)[:, None]
    alpha = (dv1 * ey2[:, None] - dv2 * ey1[:, None]) * inv
    beta = (ex1[:, None] * dv2 - ex2[:, None] * dv1) * inv
    gamma = values[:, 0, :] - alpha * X[:, 0:1] - beta * Y[:, 0:1]
    # Row spans: (triangle, row) pairs and the x-interval of the triangle on that row.
    nrows = r1 - r0 + 1
    tri = np.repeat(np.arange(len(nrows)), nrows)
    y = (np.repeat(r0 - (np.cumsum(nrows) - nrows), nrows) + np.arange(len(tri))).astype(np.float64)
    # The three edges (corner i to corner j = i + 1 mod 3) at once, as (3, spans) arrays.
    xa, ya = X[tri].T, Y[tri].T
    xb, yb = xa[[1, 2, 0]], ya[[1, 2, 0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        dy = yb - ya
        ok = (y >= np.minimum(ya, yb) - eps) & (y <= np.maximum(ya, yb) + eps) & (dy != 0)
        u = np.clip((y - ya) / dy, 0.0, 1.0)  # bounded even for near-flat edges
        x = xa + u * (xb - xa)
    xl = np.where(ok, x, np.inf).min(axis=0)
    xr = np.where(ok, x, -np.inf).max(axis=0)
    valid = xr >= xl
    c0 = np.maximum(np.ceil(np.where(valid, xl, 0.0) - eps), 0).astype(np.int64)
    c1 = np.minimum(np.floor(np.where(valid, xr, -1.0) + eps), cols - 1).astype(np.int64)
    n = np.maximum(c1 - c0 + 1, 0)
    # Pixel j of the concatenated spans: flat index and value from per-span terms
    # (v = alpha col + beta row + gamma is linear in j along a span).
    start = np.cumsum(n) - n
    j = np.arange(int(n.sum()))
    flat = np.repeat(y.astype(np.int64) * cols + c0 - start, n) + j
    a_span = alpha[tri]
    v0 = gamma[tri] + beta[tri] * y[:, None] + a_span * (c0 - start)[:, None]
    jf = j.astype(np.float64)
    for k in range(k_fields):
        v = np.repeat(a_span[:, k], n) * jf + np.repeat(v0[:, k], n)
        if out.flags.c_contiguous:
            out[k].reshape(-1)[flat] = v
        else:
            out[k, flat // cols, flat % cols] = v
    return out


class GelSightRenderer:
    """Turns pad contacts (in S) into a :class:`GelSightFrame`. Stateless per frame."""

    def __init__(self, config: GelSightConfig):
        config.validate()
        self.config = cfg = config
        self.W, self.H = cfg.image_width, cfg.image_height
        self.s = cfg.internal_scale
        self.Wc, self.Hc = self.W // self.s, self.H // self.s
        self.px_m = cfg.pixel_size_mm * 1e-3
        self.pc_m = self.px_m * self.s  # coarse pixel edge, m
        self.area_c = self.pc_m**2
        # Coarse pixel centre coordinates in S, m.
        self.xc = (np.arange(self.Wc) + 0.5 - self.Wc / 2.0) * self.pc_m
        self.yc = (np.arange(self.Hc) + 0.5 - self.Hc / 2.0) * self.pc_m
        self.blur_c = cfg.blur_sigma_mm * 1e-3 / self.pc_m  # blur sigma in coarse pixels
        self._px_origin = np.array([self.Wc / 2.0 - 0.5, self.Hc / 2.0 - 0.5])  # So in pixels
        az = np.deg2rad(np.asarray(cfg.light_azimuths_deg, dtype=np.float64))
        el = math.radians(cfg.light_elevation_deg)
        self._light_cos = np.cos(az) * math.cos(el)  # horizontal part of l (x_S)
        self._light_sin = np.sin(az) * math.cos(el)  # (y_S)
        self._sin_el = math.sin(el)
        self._color_mat = (np.asarray(cfg.light_colors, dtype=np.float32)
                           * np.float32(cfg.light_gain))  # (J, 3)
        # m . l_j = [1, gx, gy] / norm . [sin(el), -cos(el) cos(az_j), -cos(el) sin(az_j)]
        self._light_mat_t = np.stack([np.full(len(az), self._sin_el), -self._light_cos,
                                      -self._light_sin]).astype(np.float32).T.copy()  # (J, 3)
        self._color_mat_t = self._color_mat.T.copy()  # (3, J)
        self.background = self._make_background()
        self._bg16 = self.background.astype(np.int16)
        # Marker rest positions (rows, cols, 2) in S, mm; and their stamp.
        fov_w, fov_h = cfg.field_of_view_mm
        mx = (np.arange(cfg.marker_cols) + 0.5) * fov_w / cfg.marker_cols - fov_w / 2.0
        my = (np.arange(cfg.marker_rows) + 0.5) * fov_h / cfg.marker_rows - fov_h / 2.0
        gx, gy = np.meshgrid(mx, my)
        self.marker_rest_mm = np.stack([gx, gy], axis=-1)
        self._make_stamps(cfg.marker_radius_mm / cfg.pixel_size_mm)
        self._zero_markers = np.zeros((cfg.marker_rows, cfg.marker_cols, 3))
        self._zero_markers.setflags(write=False)
        # cv2.remap maps (coarse-pixel coordinates) of the marker rest positions.
        rest = self.marker_rest_mm.reshape(1, -1, 2) * 1e-3 / self.pc_m
        self._marker_map_x = (rest[..., 0] + self.Wc / 2.0 - 0.5).astype(np.float32)
        self._marker_map_y = (rest[..., 1] + self.Hc / 2.0 - 0.5).astype(np.float32)
        self._rest_marker_px = self._marker_px(self._zero_markers)
        ref = self._bg16.copy()
        self._stamp_markers(ref, self._rest_marker_px)
        self._ref16 = ref
        self.reference_image = np.clip(ref, 0, 255).astype(np.uint8)
        """Noise-free no-contact image (background with markers at rest)."""
        self.reference_image.setflags(write=False)
        # Noise bank: seeded Gaussian fields; each frame takes a window chosen from a hash of
        # (seed, sample index), so images are deterministic and cheap.
        self._noise_pad = 64
        self._noise_bank = None
        if cfg.noise_sigma > 0:
            rng = np.random.default_rng(cfg.seed)
            shape = (cfg.noise_bank_size, self.H + self._noise_pad, self.W + self._noise_pad, 3)
            bank = rng.standard_normal(shape, dtype=np.float32) * np.float32(
                cfg.noise_sigma * 255.0)
            self._noise_bank = np.rint(bank).astype(np.int16)
        self._zero_pressure = np.zeros((self.Hc, self.Wc), np.float32)
        self._zero_pressure.setflags(write=False)

    # ----------------------------------------------------------------------------- setup
    def _make_background(self) -> np.ndarray:
        cfg = self.config
        if cfg.background_image:
            img = cv2.imread(str(cfg.background_image), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"GelSightConfig.background_image = {cfg.background_image!r} "
                                 "could not be read as an image file (PNG/JPEG)")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            return cv2.resize(img, (self.W, self.H), interpolation=cv2.INTER_AREA)
        # Synthetic: each light brightens the side it sits on (falls off across the gel), plus
        # a mild vignette, as in real GelSight no-contact frames.
        x = (np.arange(self.W) + 0.5 - self.W / 2.0)[None, :]
        y = (np.arange(self.H) + 0.5 - self.H / 2.0)[:, None]
        R = 0.5 * math.hypot(self.W, self.H)
        bg = np.full((self.H, self.W, 3), 95.0, np.float32)
        az = np.deg2rad(np.asarray(cfg.light_azimuths_deg, dtype=np.float64))
        for a, c in zip(az, cfg.light_colors, strict=True):
            u = (x * math.cos(a) + y * math.sin(a)) / R
            bg += (np.asarray(c, np.float32) * (45.0 + 30.0 * u).astype(np.float32)[..., None])
        bg -= (25.0 * (x**2 + y**2) / R**2).astype(np.float32)[..., None]
        return np.clip(np.rint(bg), 0, 255).astype(np.uint8)

    def _marker_px(self, markers_mm: np.ndarray) -> np.ndarray:
        """(N, 2) full-resolution pixel coordinates (col, row) of displaced marker centres."""
        p = self.marker_rest_mm + markers_mm[..., :2]
        ps = self.config.pixel_size_mm
        col = p[..., 0] / ps + self.W / 2.0 - 0.5
        row = p[..., 1] / ps + self.H / 2.0 - 0.5
        return np.stack([col.ravel(), row.ravel()], axis=1)

    def _make_stamps(self, r_px: float, nch: int = 3):
        """Precomputes anti-aliased disk stamps for _STAMP_Q x _STAMP_Q sub-pixel offsets:
        per-pixel keep factors (256 = untouched) and flat index offsets (incl. channels)."""
        half = int(math.ceil(r_px + 1.0))
        oy, ox = np.mgrid[-half:half + 1, -half:half + 1]
        inside = ox**2 + oy**2 <= (r_px + 1.25) ** 2  # disk footprint incl. sub-pixel shift
        ox, oy = ox[inside], oy[inside]
        q = _STAMP_Q
        sub = (np.arange(q) + 0.5) / q - 0.5  # sub-pixel offsets of the centre
        stamps = np.empty((q, q, len(ox)), np.int32)
        for iy, fy in enumerate(sub):
            for ix, fx in enumerate(sub):
                # Coverage by 4 x 4 supersampling of each pixel.
                cov = np.zeros(len(ox))
                for sy in (np.arange(4) + 0.5) / 4 - 0.5:
                    for sx in (np.arange(4) + 0.5) / 4 - 0.5:
                        cov += (ox + sx - fx) ** 2 + (oy + sy - fy) ** 2 <= r_px**2
                cov /= 16.0
                stamps[iy, ix] = np.rint(256.0 * (1.0 - self.config.marker_darkness * cov))
        # Drop footprint pixels that no sub-pixel position darkens (keep = 256 everywhere).
        used = (stamps.reshape(q * q, -1) < 256).any(axis=0)
        ox, oy, stamps = ox[used], oy[used], stamps[..., used]
        self._stamp_keep = np.repeat(stamps.reshape(q * q, -1), nch, axis=1)  # (q*q, k*nch)
        self._stamp_ox, self._stamp_oy, self._stamp_nch = ox, oy, nch
        self._stamp_off = self._stamp_offsets(self.W)
        self._stamp_half = half

    def _stamp_offsets(self, width: int) -> np.ndarray:
        nch = self._stamp_nch
        return ((self._stamp_oy * width + self._stamp_ox)[:, None] * nch
                + np.arange(nch)).ravel()

    def _clamped_centres(self, centres: np.ndarray) -> np.ndarray:
        h = self._stamp_half
        c = np.empty_like(centres)
        np.clip(centres[:, 0], h, self.W - 1 - h, out=c[:, 0])
        np.clip(centres[:, 1], h, self.H - 1 - h, out=c[:, 1])
        return c

    def _stamp_keys(self, centres: np.ndarray):
        """Integer pixel (N, 2) and sub-pixel bin (N, 2) that select each marker's stamp."""
        c = self._clamped_centres(centres)
        ic = np.rint(c)
        qi = np.clip(((c - ic + 0.5) * _STAMP_Q).astype(np.int64), 0, _STAMP_Q - 1)
        return ic.astype(np.int64), qi

    def _stamp_markers(self, img16: np.ndarray, centres: np.ndarray,
                       origin: tuple[int, int] = (0, 0)) -> None:
        """Darkens anti-aliased disks of radius marker_radius_mm at `centres` (N, 2) (col, row,
        full-image pixels) in place: I <- I (1 - darkness * coverage). `img16` may be a block
        of the image whose top-left pixel is `origin` (row, col); every footprint must lie in
        it. Centres are clamped into the image."""
        cfg = self.config
        if not cfg.draw_markers or cfg.marker_darkness <= 0 or len(centres) == 0:
            return
        ic, qi = self._stamp_keys(centres)
        q = _STAMP_Q
        width = img16.shape[1]
        off = self._stamp_off if width == self.W else self._stamp_offsets(width)
        base = ((ic[:, 1] - origin[0]) * width + (ic[:, 0] - origin[1])) * img16.shape[2]
        flat = (base[:, None] + off[None, :]).ravel()
        view = img16.reshape(-1)
        keep = np.take(self._stamp_keep, qi[:, 1] * q + qi[:, 0], axis=0).ravel()
        vals = np.multiply(np.take(view, flat), keep, dtype=np.int32)
        np.right_shift(vals, 8, out=vals)
        view[flat] = vals.astype(img16.dtype)  # same-dtype assignment: 2x faster than np.put

    def _noise_window(self, sample_index: int):
        if self._noise_bank is None:
            return None
        h = _splitmix64(_splitmix64(int(self.config.seed)) ^ (int(sample_index) & (2**63 - 1)))
        b = h % self.config.noise_bank_size
        oy = (h >> 16) % (self._noise_pad + 1)
        ox = (h >> 32) % (self._noise_pad + 1)
        return self._noise_bank[b, oy:oy + self.H, ox:ox + self.W]

    @staticmethod
    def _compose(img16: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        """Adds sensor noise and saturates to uint8."""
        if noise is None:
            return np.clip(img16, 0, 255).astype(np.uint8)
        # int16 sum (cannot saturate at these levels), then clip: 20 % faster than
        # cv2.add(..., dtype=cv2.CV_8U) and the same bytes.
        out = cv2.add(img16, noise)
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)

    # ----------------------------------------------------------------------------- render
    def _no_contact_fields(self, sample_index: int) -> SampleFields:
        img = functools.partial(self._compose, self._ref16, self._noise_window(sample_index))
        return SampleFields(pressure_coarse=self._zero_pressure, markers=self._zero_markers,
                            image_source=img)

    def no_contact_frame(self, sample_index: int = 0, t: float = float("nan"),
                         wrench: np.ndarray | None = None) -> GelSightFrame:
        w = np.zeros(6) if wrench is None else np.asarray(wrench, float).copy()
        w.setflags(write=False)
        return GelSightFrame(wrench=w, sample_index=int(sample_index), time=t,
                             pressure_scale=self.s,
                             fields_source=self._no_contact_fields(sample_index))

    def _contact_fields(self, contacts: list[PadContact]):
        """Rasterises all patches: returns per-contact pressure (n, Hc, Wc), geometric depth
        (Hc, Wc, max over patches; zeros unless indentation_source is 'geometric') and the
        vertex-level cross-check sums."""
        cfg = self.config
        n = len(contacts)
        press = np.zeros((n, self.Hc, self.Wc), np.float32)
        depth = np.zeros((self.Hc, self.Wc), np.float32)
        # The geometric depth map is only rasterised when it drives the indentation.
        geometric = cfg.indentation_source == "geometric"
        buf = np.zeros((2 if geometric else 1, self.Hc, self.Wc), np.float32)
        sum_dp = sum_dg = field_sum = solver_sum = 0.0
        for i, c in enumerate(contacts):
            if c.is_point:
                fn = -float(c.F_So_S[5])  # force on the pad pushes it along -z_S
                if fn <= 0:
                    continue
                sig = cfg.point_contact_radius_mm * 1e-3
                gx = np.exp(-0.5 * ((self.xc - c.p_SC[0]) / sig) ** 2)
                gy = np.exp(-0.5 * ((self.yc - c.p_SC[1]) / sig) ** 2)
                g = np.outer(gy, gx)
                tot = g.sum() * self.area_c
                if tot > 0:
                    press[i] = (g * (fn / tot)).astype(np.float32)
                continue
            V, P, T = c.vertices_S, np.maximum(c.pressures, 0.0), c.triangles
            if T is None or len(T) == 0:
                continue
            # Corners in internal-grid pixel coordinates (pixel (r, c) centre at (c, r)).
            xy = V[:, :2] * (1.0 / self.pc_m) + self._px_origin
            xy_t = np.take(xy, T, axis=0)  # (m, 3, 2)
            p_t = np.take(P, T)  # (m, 3)
            # Exact integral of the piecewise-linear field over the patch projected on the pad
            # plane (= its normal force), used to make the map consistent with the solver.
            a, b = xy_t[:, 1] - xy_t[:, 0], xy_t[:, 2] - xy_t[:, 0]
            area_xy = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) * (0.5 * self.area_c)
            f_field = float(area_xy @ p_t.sum(axis=1)) / 3.0
            f_solver = max(0.0, -float(c.F_So_S[5]))
            field_sum += f_field
            solver_sum += f_solver
            if cfg.pressure_normalization == "solver_force":
                scale = f_solver / f_field if f_field > 0 else 0.0
                P, p_t = P * scale, p_t * scale
            dg = np.maximum(-V[:, 2], 0.0)
            vals = (np.stack([p_t, np.take(dg, T)], axis=2) if geometric
                    else p_t[:, :, None])  # (m, 3, K)
            buf.fill(0.0)
            rasterize_linear(xy_t, vals, (self.Hc, self.Wc), out=buf)
            press[i] = buf[0]
            if geometric:
                np.maximum(depth, buf[1], out=depth)
            pressed = P > 1e-3 * max(P.max(), 1e-12)
            sum_dp += float(P[pressed].sum()) * cfg.gel_thickness_m / cfg.gel_modulus_pa
            sum_dg += float(dg[pressed].sum())
        ratio = field_sum / solver_sum if solver_sum > 0 else float("nan")
        return press, depth, sum_dp, sum_dg, ratio

    def _shear_field(self, contacts, press, p_tot):
        """Tangential traction (2, Hc, Wc) on the gel, Pa: each patch's net tangential force
        and torsion spread in proportion to its pressure, then limited by mu p."""
        tau = np.zeros((2, self.Hc, self.Wc), np.float32)
        for i, c in enumerate(contacts):
            p = press[i]
            # Pressure centroid and polar moment from the row / column marginals (exact).
            p_cols, p_rows = p.sum(axis=0, dtype=np.float64), p.sum(axis=1, dtype=np.float64)
            P = float(p_cols.sum()) * self.area_c
            if P <= 0:
                continue
            t_So, f = c.F_So_S[:3], c.F_So_S[3:]
            cx = float(p_cols @ self.xc) * self.area_c / P
            cy = float(p_rows @ self.yc) * self.area_c / P
            m_c = t_So[2] - (cx * f[1] - cy * f[0])  # torsion about the normal at the centroid
            rx, ry = self.xc - cx, self.yc - cy
            J = float(p_cols @ (rx * rx) + p_rows @ (ry * ry)) * self.area_c
            # A texel is a square, not a point: no pressure field on the grid has a polar
            # moment below one texel's, P A / 6. Without the floor a patch in a single texel
            # left J a rounding residue (~1e-38 m^4) and the torsion traction overflowed.
            J = max(J, P * self.area_c / 6.0)
            kt = m_c / J
            pk = p * np.float32(kt)
            tau[0] += p * np.float32(f[0] / P) - pk * ry.astype(np.float32)[:, None]
            tau[1] += p * np.float32(f[1] / P) + pk * rx.astype(np.float32)[None, :]
        mu = self.config.friction_coefficient
        mag = np.sqrt(tau[0] ** 2 + tau[1] ** 2)
        lim = mu * p_tot
        over = mag > lim
        if over.any():
            scale = np.where(over, lim / np.maximum(mag, 1e-30), 1.0).astype(np.float32)
            tau *= scale[None]
        return tau

    def _compose_contact(self, d16, markers, sample_index):
        """Upsamples the shading change, adds the background, draws the
        markers at their displaced positions and adds the noise (whole image: measured faster
        than recomputing only a region of interest at these sizes)."""
        if self.s == 1:
            img16 = cv2.add(self._bg16, d16)
        else:
            img16 = cv2.resize(d16, (self.W, self.H), interpolation=cv2.INTER_LINEAR)
            cv2.add(img16, self._bg16, dst=img16)
        self._stamp_markers(img16, self._marker_px(markers))
        return self._compose(img16, self._noise_window(sample_index))

    def render(self, contacts: list[PadContact], sample_index: int = 0,
               t: float = float("nan"), timings: dict | None = None) -> GelSightFrame:
        """One frame of `contacts`: the wrench now, everything else on first use (see
        GelSightFrame). With `timings` the contact fields and markers are computed now and
        their seconds accumulated under 'rasterise' (contact fields) and 'shading' (shear,
        spreading, markers); the image is then made on first use."""
        wrench = np.zeros(6)
        for c in contacts:
            wrench += c.F_So_S
        wrench.setflags(write=False)
        k = int(sample_index)
        if not contacts:
            fields = self._no_contact_fields(k)
        elif timings is not None:
            fields = self.sample_fields(contacts, k, timings)
        else:
            fields = functools.partial(self.sample_fields, list(contacts), k)
        return GelSightFrame(wrench=wrench, sample_index=k, time=t, pressure_scale=self.s,
                             fields_source=fields)

    def sample_fields(self, contacts: list[PadContact], sample_index: int,
                      timings: dict | None = None) -> SampleFields:
        """Pressure field, markers, diagnostics and the (deferred) image of one sample."""
        cfg = self.config
        t0 = time.perf_counter()
        press, depth_geo, sum_dp, sum_dg, field_ratio = self._contact_fields(contacts)
        p_tot = press.sum(axis=0)
        if cfg.indentation_source == "pressure":
            delta = p_tot * np.float32(cfg.gel_thickness_m / cfg.gel_modulus_pa)
        else:
            delta = depth_geo
        t1 = time.perf_counter()
        if float(p_tot.max(initial=0.0)) <= 0.0:
            if timings is not None:
                timings["rasterise"] = timings.get("rasterise", 0.0) + t1 - t0
            return self._no_contact_fields(sample_index)
        # Elastomer spreading of indentation and shear displacement (one 3-channel blur).
        np.minimum(delta, np.float32(cfg.gel_thickness_m), out=delta)  # gel bottoms out
        tau = self._shear_field(contacts, press, p_tot)
        k_shear = np.float32(cfg.gel_thickness_m / cfg.shear_modulus_pa)  # u = tau H / G
        fields = cv2.merge([tau[0] * k_shear, tau[1] * k_shear, delta])
        if self.blur_c > 0:
            fields = cv2.GaussianBlur(fields, (0, 0), self.blur_c,
                                      borderType=cv2.BORDER_CONSTANT)
        d_b = np.ascontiguousarray(fields[..., 2])
        # Marker displacement (mm): bilinear samples of [u_x, u_y, -delta] at rest positions.
        m = cv2.remap(fields, self._marker_map_x, self._marker_map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT)[0].astype(np.float64)
        m[:, 2] *= -1.0
        markers = (m * 1e3).reshape(cfg.marker_rows, cfg.marker_cols, 3)
        markers.setflags(write=False)
        p_tot.setflags(write=False)
        t2 = time.perf_counter()
        if timings is not None:
            timings["rasterise"] = timings.get("rasterise", 0.0) + t1 - t0
            timings["shading"] = timings.get("shading", 0.0) + t2 - t1
        return SampleFields(
            pressure_coarse=p_tot, markers=markers,
            image_source=functools.partial(self._shade, d_b, markers, int(sample_index)),
            num_contacts=len(contacts), pressure_force_n=float(p_tot.sum()) * self.area_c,
            max_indentation_mm=float(delta.max()) * 1e3,
            indentation_ratio=(sum_dp / sum_dg) if sum_dg > 0 else float("nan"),
            field_force_ratio=field_ratio)

    def _shade(self, d_b: np.ndarray, markers: np.ndarray, sample_index: int) -> np.ndarray:
        """The RGB image of a contact sample from its blurred indentation (internal grid) and
        marker displacements."""
        # Shading: normals of the indented surface z_S = -delta(x, y) from the height-map
        # gradient; Lambertian lights at grazing elevation on the camera side (see docs).
        inv2h = 1.0 / (2.0 * self.pc_m)
        gx = cv2.Sobel(d_b, cv2.CV_32F, 1, 0, ksize=1, scale=inv2h,
                       borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(d_b, cv2.CV_32F, 0, 1, ksize=1, scale=inv2h,
                       borderType=cv2.BORDER_REPLICATE)
        inv_norm = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
        G = cv2.merge([inv_norm, gx * inv_norm, gy * inv_norm])
        cos_inc = cv2.transform(G, self._light_mat_t)  # (Hc, Wc, J): m . l_j per pixel
        np.maximum(cos_inc, 0.0, out=cos_inc)
        cos_inc -= np.float32(self._sin_el)
        delta_rgb = cv2.transform(cos_inc, self._color_mat_t)  # (Hc, Wc, 3) image levels
        d16 = np.rint(delta_rgb).astype(np.int16)
        return self._compose_contact(d16, markers, sample_index)


# --------------------------------------------------------------------------------- helpers
def tactile_difference_image(frame: np.ndarray, first_frame: np.ndarray) -> np.ndarray:
    """Learning-pipeline preprocessing (paper / authors' code): frame minus the episode's
    first frame, + 0.5, clipped to [0, 1]. uint8 inputs are scaled by 1/255 first; float inputs
    are taken as already in [0, 1]. Returns float32 of the same shape."""
    def to_unit(a):
        a = np.asarray(a)
        if a.dtype == np.uint8:
            return a.astype(np.float32) / np.float32(255.0)
        return a.astype(np.float32)

    f, f0 = to_unit(frame), to_unit(first_frame)
    if f.shape != f0.shape:
        raise ValueError(f"frame shape {f.shape} != first_frame shape {f0.shape}")
    return np.clip(f - f0 + np.float32(0.5), 0.0, 1.0)


def pressure_heatmap(pressure_map: np.ndarray, max_pressure_pa: float | None = None,
                     colormap: int = cv2.COLORMAP_INFERNO) -> np.ndarray:
    """Renders a pressure map (H, W) or (H, W, 1) in Pa as an (H, W, 3) uint8 RGB heat map.
    `max_pressure_pa` fixes the colour scale (for videos); default: the map's maximum."""
    p = np.asarray(pressure_map, dtype=np.float32)
    if p.ndim == 3:
        p = p[..., 0]
    top = float(p.max(initial=0.0)) if max_pressure_pa is None else float(max_pressure_pa)
    scaled = np.zeros_like(p) if top <= 0 else np.clip(p / top, 0.0, 1.0)
    bgr = cv2.applyColorMap(np.rint(scaled * 255).astype(np.uint8), colormap)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_png(path, image: np.ndarray) -> None:
    """Writes an RGB(A) uint8 or float [0, 1] image (H, W[, C]) to a PNG file."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.rint(np.clip(a, 0.0, 1.0) * 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA)
    if not cv2.imwrite(str(path), a):
        raise OSError(f"could not write PNG {path}")


def config_replace(config: GelSightConfig, **changes) -> GelSightConfig:
    """dataclasses.replace with validation."""
    return dataclasses.replace(config, **changes)

