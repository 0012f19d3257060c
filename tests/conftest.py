"""Shared fixtures: the real labeled frames in ../shared/data (evaluation only)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RICE_SHARED", REPO.parent / "shared"))
YCBV = SHARED / "data" / "ycbv"


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    if not YCBV.is_dir():
        pytest.skip(f"real YCB-Video frames not found at {YCBV} (set RICE_SHARED)")
    return YCBV
