"""The schema mirror ``motion_sources/exbody_msgs.py``, imported as ``M``."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_SOURCES = str(REPO / "motion_sources")
if _SOURCES not in sys.path:
    sys.path.insert(0, _SOURCES)

import exbody_msgs as M  # noqa: E402

__all__ = ["M", "REPO"]
