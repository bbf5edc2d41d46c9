"""Acoustic material table for the contact microphone (modal sound synthesis).

Each material is a small bank of damped modes. A unit impulse (1 N s) striking a material
produces, at the microphone,

    y(t) = sum_k a_k * S(f_k * tau) * exp(-pi * eta_k * f_k * t) * sin(2 pi f_k t)

with modal frequency ``f_k`` [Hz], loss factor ``eta_k`` (= 2 * damping ratio; the mode's decay
rate is d_k = pi * eta_k * f_k [1/s]), modal gain ``a_k`` [output units per N s] and
``S(x) = 1 / (1 + (2 x)^2)``, the envelope of the spectrum of a half-sine force pulse lasting
``tau = contact_time_s``: a soft contact (long pulse) cannot excite modes above ~1 / (2 tau),
which is why a strike on sponge is a dull thud and a strike on PLA a click. Scraping noise is
filtered by the same modes but is not low-passed by ``S`` (micro-contacts of asperities are
short whatever the bulk stiffness); its amplitude is ``roughness_s_per_m * F_n * v_slip``.

Loss factors follow published values (see docs/microphone.md and FACTS.md): steel and glass
~0.006, aluminium ~0.014, ceramic ~0.04, wood ~0.1, printed PLA damping ratio 0.5-2 %
(eta 0.01-0.04), foam/sponge and fabric eta 0.3-1.5 (heavily damped), rubber ~1.

The gains are relative (the microphone's ``output_gain`` sets the overall level) and chosen,
not measured: the relative levels of the modes shape each material's timbre; soft materials
come out 20-30 dB quieter than PLA for the same motion, as real foam and fabric do.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "AcousticMaterial",
    "MATERIALS",
    "get_material",
    "material_names",
    "impulse_spectrum_envelope",
    "MaterialLookup",
    "MATERIAL_PROPERTY",
]


def impulse_spectrum_envelope(frequency_hz: float, contact_time_s: float) -> float:
    """S(f tau) = 1 / (1 + (2 f tau)^2): half-sine force-pulse spectrum envelope, S(0) = 1."""
    x = 2.0 * frequency_hz * contact_time_s
    return 1.0 / (1.0 + x * x)


@dataclass(frozen=True)
class AcousticMaterial:
    """Modal description of one material (all per-mode tuples have the same length).

    Attributes:
        name: material key (lower case, e.g. ``"pla"``).
        frequencies_hz: modal frequencies f_k [Hz], > 0.
        loss_factors: loss factors eta_k = 2 zeta_k, in (0, 2) (under-damped modes only).
        gains: modal amplitudes a_k [output units per N s of impulse], >= 0.
        contact_time_s: duration tau of an impact on this material [s], > 0; longer = softer.
            It low-passes impacts and force steps (``impulse_spectrum_envelope``; a step dF
            rings mode k like an impulse dF / (2 pi f_k)) and decides which material of a
            contact pair "sounds" (the longer contact time dominates).
        roughness_s_per_m: scraping coefficient rho [s/m], >= 0: sliding with normal force F_n
            and slip speed v excites the modes with white force noise of std rho * F_n * v [N].
        description: free text.
    """

    name: str
    frequencies_hz: tuple[float, ...]
    loss_factors: tuple[float, ...]
    gains: tuple[float, ...]
    contact_time_s: float
    roughness_s_per_m: float
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        n = len(self.frequencies_hz)
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"material name must be a non-empty string, got {self.name!r}")
        if n == 0:
            raise ValueError(f"material {self.name!r}: frequencies_hz is empty; need >= 1 mode")
        if len(self.loss_factors) != n or len(self.gains) != n:
            raise ValueError(
                f"material {self.name!r}: frequencies_hz ({n}), loss_factors "
                f"({len(self.loss_factors)}) and gains ({len(self.gains)}) must have equal length"
            )
        for f in self.frequencies_hz:
            if not f > 0.0:
                raise ValueError(f"material {self.name!r}: frequency {f!r} Hz must be > 0")
        for eta in self.loss_factors:
            if not 0.0 < eta < 2.0:
                raise ValueError(
                    f"material {self.name!r}: loss factor {eta!r} must be in (0, 2) "
                    "(eta = 2 * damping ratio, under-damped modes only)"
                )
        for a in self.gains:
            if not a >= 0.0:
                raise ValueError(f"material {self.name!r}: gain {a!r} must be >= 0")
        if not self.contact_time_s > 0.0:
            raise ValueError(
                f"material {self.name!r}: contact_time_s {self.contact_time_s!r} must be > 0"
            )
        if not self.roughness_s_per_m >= 0.0:
            raise ValueError(
                f"material {self.name!r}: roughness_s_per_m {self.roughness_s_per_m!r} "
                "must be >= 0"
            )

    @property
    def num_modes(self) -> int:
        return len(self.frequencies_hz)

    @property
    def mean_loss_factor(self) -> float:
        return sum(self.loss_factors) / len(self.loss_factors)


def _m(name, freqs, etas, gains, tau, rough, desc) -> AcousticMaterial:
    return AcousticMaterial(
        name=name,
        frequencies_hz=tuple(float(f) for f in freqs),
        loss_factors=tuple(float(e) for e in etas),
        gains=tuple(float(g) for g in gains),
        contact_time_s=float(tau),
        roughness_s_per_m=float(rough),
        description=desc,
    )


#: The default table. Keys are the names accepted everywhere a material is named.
MATERIALS: dict[str, AcousticMaterial] = {
    m.name: m
    for m in (
        _m(
            "pla",
            (520, 1240, 2110, 3050, 4180, 5470, 6900, 8600),
            (0.020, 0.022, 0.025, 0.028, 0.031, 0.034, 0.037, 0.040),
            (10, 16, 18, 16, 14, 12, 9, 7),
            1.2e-4,
            25.0,
            "hard 3-D printed PLA part (packing base, hard bump, peg); damping ratio 1-2 %",
        ),
        _m(
            "sponge",
            (85, 160, 270, 420, 650),
            (0.6, 0.7, 0.8, 0.9, 1.0),
            (10, 8, 5, 3, 2),
            1.5e-2,
            2.0,
            "open-cell foam pad (soft bump); eta 0.6-1: dull low thud",
        ),
        _m(
            "glass",
            (1180, 2650, 4400, 6350, 8450, 10700, 13100),
            (0.005, 0.0055, 0.006, 0.0065, 0.007, 0.0075, 0.008),
            (13, 11, 9, 7, 5, 4, 3),
            5.0e-5,
            6.0,
            "drinking glass; eta ~0.006: long bright ring",
        ),
        _m(
            "metal_sheet",
            (160, 370, 640, 980, 1390, 1870, 2420, 3050, 3760, 4550, 5900, 7500),
            (0.014, 0.014, 0.015, 0.015, 0.016, 0.016, 0.017, 0.017, 0.018, 0.018, 0.019, 0.02),
            (12, 11, 11, 10, 9, 9, 8, 7, 7, 6, 5, 4),
            8.0e-5,
            15.0,
            "thin aluminium board; eta ~0.014: dense clangy modes",
        ),
        _m(
            "plastic_plate",
            (310, 760, 1380, 2150, 3080, 4200, 5500),
            (0.05, 0.055, 0.06, 0.065, 0.07, 0.075, 0.08),
            (13, 12, 11, 9, 7, 6, 5),
            1.5e-4,
            12.0,
            "polypropylene/melamine plate; lossy polymer eta 0.05-0.08: short knock",
        ),
        _m(
            "fabric",
            (70, 180, 420, 1100, 2600),
            (1.2, 1.2, 1.3, 1.4, 1.5),
            (2, 1.3, 1, 0.8, 0.7),
            2.5e-2,
            25.0,
            "towel; eta >1: no ring, faint soft rustle when rubbed",
        ),
        _m(
            "stuffed_toy",
            (55, 120, 240, 480),
            (1.0, 1.1, 1.2, 1.3),
            (2.7, 1.7, 1, 0.7),
            3.0e-2,
            8.0,
            "plush toy with fibre filling; eta ~1: muffled thump",
        ),
        _m(
            "wood",
            (290, 680, 1150, 1740, 2450, 3300, 4300),
            (0.08, 0.085, 0.09, 0.1, 0.11, 0.115, 0.12),
            (15, 13, 12, 10, 8, 7, 5),
            1.0e-4,
            18.0,
            "hardwood board; eta ~0.1: warm knock",
        ),
        _m(
            "steel",
            (760, 1850, 3200, 4800, 6600, 8700, 11000, 13600),
            (0.005, 0.0055, 0.006, 0.0065, 0.007, 0.0075, 0.008, 0.0085),
            (15, 13, 11, 9, 8, 6, 5, 3),
            4.0e-5,
            10.0,
            "solid steel part; eta ~0.006: long metallic ring",
        ),
        _m(
            "ceramic",
            (900, 2100, 3600, 5400, 7500),
            (0.035, 0.038, 0.04, 0.042, 0.045),
            (13, 11, 9, 7, 5),
            6.0e-5,
            10.0,
            "ceramic mug or plate; eta ~0.04",
        ),
        _m(
            "rubber",
            (120, 300, 700),
            (0.9, 1.0, 1.1),
            (3, 2, 1),
            8.0e-3,
            30.0,
            "rubber pad; eta ~1: dead thud, squeaky when rubbed",
        ),
    )
}


def material_names(table: dict[str, AcousticMaterial] | None = None) -> list[str]:
    """Sorted names of the materials in ``table`` (default: ``MATERIALS``)."""
    return sorted(MATERIALS if table is None else table)


def get_material(
    name: str, table: dict[str, AcousticMaterial] | None = None
) -> AcousticMaterial:
    """Material ``name`` from ``table`` (default ``MATERIALS``); ValueError listing the allowed."""
    table = MATERIALS if table is None else table
    try:
        return table[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown material {name!r}; allowed materials: {', '.join(sorted(table))}"
        ) from None


# ------------------------------------------------------------------------- geometry lookup

#: ProximityProperties group/property a model may use to name a geometry's material.
MATERIAL_PROPERTY = ("mulsa_audio", "material")


class MaterialLookup:
    """GeometryId -> acoustic material name, for every proximity geometry of a plant.

    Resolution order for a geometry ``G`` on body ``B`` of model instance ``M``:

    1. ``mapping["M::G"]`` (scoped geometry name, as ``SceneGraphInspector.GetName`` prints it)
    2. ``mapping["G"]`` (bare geometry name, any model instance)
    3. ``mapping["M::B"]`` (scoped body name) 4. ``mapping["B"]`` (bare body name)
    5. the proximity property ``("mulsa_audio", "material")`` if the model sets one
    6. ``default``.

    Args:
        plant: a finalized MultibodyPlant registered with a SceneGraph.
        inspector: that SceneGraph, or its ``model_inspector()``.
        mapping: {"<model_instance>::<geometry or body name>" or bare name: material name}.
        default: material for geometries no rule names (``None``: such geometries raise).
        materials: the material table (default ``MATERIALS``); names must be keys of it.
        strict: raise if a ``mapping`` key matches no geometry or body (catches typos).

    Raises:
        ValueError: unknown material names (listing the allowed ones), unmatched keys.
    """

    def __init__(self, plant, inspector, mapping=None, default: str | None = "pla",
                 materials: dict[str, AcousticMaterial] | None = None, strict: bool = True):
        from pydrake.geometry import Role  # noqa: PLC0415

        if hasattr(inspector, "model_inspector"):
            inspector = inspector.model_inspector()
        if not plant.is_finalized():
            raise ValueError("MaterialLookup needs a finalized MultibodyPlant")
        self.table: dict[str, AcousticMaterial] = dict(MATERIALS if materials is None
                                                       else materials)
        for key, mat in self.table.items():
            if not isinstance(mat, AcousticMaterial):
                raise ValueError(f"materials[{key!r}] must be an AcousticMaterial, got "
                                 f"{type(mat).__name__}")
        mapping = dict(mapping or {})
        for key, value in mapping.items():
            if value not in self.table:
                raise ValueError(f"mapping[{key!r}] = {value!r} is not a known material; "
                                 f"allowed materials: {', '.join(sorted(self.table))}")
        if default is not None and default not in self.table:
            raise ValueError(f"unknown default material {default!r}; allowed materials: "
                             f"{', '.join(sorted(self.table))}")
        self.default = default
        self._by_id: dict[int, str] = {}
        self._scoped_names: dict[int, str] = {}
        known_keys: set[str] = set()
        for gid in inspector.GetAllGeometryIds(Role.kProximity):
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
            if body is None:
                continue
            model = plant.GetModelInstanceName(body.model_instance())
            scoped = inspector.GetName(gid)
            bare = scoped[len(model) + 2:] if scoped.startswith(model + "::") else scoped
            keys = (scoped, bare, f"{model}::{body.name()}", body.name())
            known_keys.update(keys)
            name = None
            for k in keys:
                if k in mapping:
                    name = mapping[k]
                    break
            if name is None:
                props = inspector.GetProximityProperties(gid)
                if props is not None and props.HasProperty(*MATERIAL_PROPERTY):
                    name = str(props.GetProperty(*MATERIAL_PROPERTY))
                    if name not in self.table:
                        raise ValueError(
                            f"geometry {scoped!r} names material {name!r} in its proximity "
                            f"properties; allowed materials: {', '.join(sorted(self.table))}")
            if name is None:
                if default is None:
                    raise ValueError(f"no material for geometry {scoped!r} (body "
                                     f"{model}::{body.name()}) and no default material")
                name = default
            self._by_id[gid.get_value()] = name
            self._scoped_names[gid.get_value()] = scoped
        unmatched = [k for k in mapping if k not in known_keys]
        if strict and unmatched:
            raise ValueError(
                f"material mapping keys {unmatched} match no proximity geometry or body; "
                f"known names include: {', '.join(sorted(known_keys)[:40])}")

    def material_name(self, geometry_id) -> str:
        """Material name of a proximity geometry (GeometryId or its integer value)."""
        key = geometry_id if isinstance(geometry_id, int) else geometry_id.get_value()
        try:
            return self._by_id[key]
        except KeyError:
            raise ValueError(f"geometry {geometry_id!r} is not a proximity geometry of the "
                             "plant this lookup was built for") from None

    def material(self, geometry_id) -> AcousticMaterial:
        return self.table[self.material_name(geometry_id)]

    def as_dict(self) -> dict[str, str]:
        """{scoped geometry name: material name} for every proximity geometry."""
        return {self._scoped_names[k]: v for k, v in self._by_id.items()}

    def geometry_values(self) -> list[int]:
        """Integer values of the GeometryIds covered, sorted."""
        return sorted(self._by_id)
