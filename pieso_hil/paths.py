"""Files a config names by a relative path: read from the working directory, else from the
project's checkout, so the shipped configs (which name ``configs/...``) work from any directory."""

from __future__ import annotations

from pathlib import Path

__all__ = ["PROJECT_ROOT", "RELATIVE_PATHS", "project_path"]

#: the checkout this package runs from (``pieso_hil/`` is at its top)
PROJECT_ROOT = Path(__file__).resolve().parents[1]
#: how a relative path a config names is found, for messages
RELATIVE_PATHS = "relative paths are read from the working directory, then the project root"


def project_path(path: str | Path) -> Path:
    """``path`` as given if absolute or present, else under :data:`PROJECT_ROOT` if there;
    otherwise as given (the caller's error names it)."""
    candidate = Path(path)
    if candidate.is_absolute() or candidate.exists():
        return candidate
    fallback = PROJECT_ROOT / candidate
    return fallback if fallback.exists() else candidate
