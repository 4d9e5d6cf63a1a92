"""The bundled model files, installed as the package data ``fingerik_torch.models``.

The paper's four fingers and their hand as URDF (written from the Table 1 specs by
``scripts/make_urdf.py``), the weights of ``AmortizedIK``, and the test hands of this project.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["MODELS_DIR", "model_names", "model_path"]

MODELS_DIR = Path(str(files(__name__)))
"""The folder holding the bundled files (inside the installed package)."""


def model_path(name: str) -> Path:
    """The bundled file ``name`` (e.g. ``"index.urdf"``); it may not exist, which callers report."""
    return MODELS_DIR / name


def model_names(suffix: str = ".urdf") -> list[str]:
    """The stems of the bundled files ending in ``suffix``, sorted (e.g. the URDF presets)."""
    return sorted(path.stem for path in MODELS_DIR.glob(f"*{suffix}"))
