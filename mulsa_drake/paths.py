"""Where the package's Drake models live, and how to make `package://` URIs resolve."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

MODELS_PACKAGE = "mulsa_drake_models"


def models_dir() -> Path:
    """The installed `models/` folder (works for editable and regular installs)."""
    return Path(str(resources.files("mulsa_drake.models")))


def add_model_packages(package_map) -> None:
    """Registers `package://mulsa_drake_models/...` with a Drake PackageMap (no network)."""
    if not package_map.Contains(MODELS_PACKAGE):
        package_map.Add(MODELS_PACKAGE, str(models_dir()))


def model_url(relative: str) -> str:
    return f"package://{MODELS_PACKAGE}/{relative}"
