"""Where the shipped models and recordings live.

An editable install (or a source checkout) reads ``models/`` and ``data/`` at
the repository root; a wheel carries them under ``dvlbridge/_share/``.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
_CANDIDATES = (_PACKAGE / "_share", _PACKAGE.parent)


def share_path(*parts: str) -> Path:
    """Path of a shipped file or folder, e.g. ``share_path("models", "manifest.json")``.

    Returns the first candidate that exists, else the repository-root one, so
    that an error message names a sensible path.
    """
    for root in _CANDIDATES:
        path = root.joinpath(*parts)
        if path.exists():
            return path
    return _CANDIDATES[-1].joinpath(*parts)


def models_dir() -> Path:
    return share_path("models")


def data_dir() -> Path:
    return share_path("data")
