"""Where the package's Drake models live, and how to make `package://` URIs resolve."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

MODELS_PACKAGE = "mulsa_drake_models"
SOURCE_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
"""A source checkout's top-level `models/` (where `python -m mulsa_drake.modelgen` writes)."""


def _source_checkout_models() -> Path | None:
    """The checkout's top-level `models/` when this package was imported from a source tree
    (the folder holding `mulsa_drake/` and `models/`), else None."""
    xml = SOURCE_MODELS_DIR / "package.xml"
    if xml.is_file() and f"<name>{MODELS_PACKAGE}</name>" in xml.read_text():
        return SOURCE_MODELS_DIR
    return None


def models_dir() -> Path:
    """The `models/` folder that belongs to the imported `mulsa_drake`: the source checkout's
    own when the package was imported from one (an editable install, or another checkout on
    PYTHONPATH, whose models the import system would otherwise take from the checkout the
    editable install points at), else the installed package data."""
    return _source_checkout_models() or Path(str(resources.files("mulsa_drake.models")))


def add_model_packages(package_map) -> None:
    """Registers `package://mulsa_drake_models/...` with a Drake PackageMap (no network)."""
    if not package_map.Contains(MODELS_PACKAGE):
        package_map.Add(MODELS_PACKAGE, str(models_dir()))


def model_url(relative: str) -> str:
    return f"package://{MODELS_PACKAGE}/{relative}"
