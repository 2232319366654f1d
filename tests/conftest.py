"""Shared test fixtures: where ``shared/`` (data, fixtures, docs) lives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _find_shared() -> Path:
    env = os.environ.get("SONAR_MAST3R_SHARED")
    if env:
        return Path(env)
    for cand in (REPO.parent / "shared", REPO / "shared"):
        if cand.is_dir():
            return cand
    return REPO.parent / "shared"


SHARED = _find_shared()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ``shared/`` folder beside the clone (CI has a copy there)."""
    if not SHARED.is_dir():
        pytest.skip(f"shared/ not found at {SHARED} (set SONAR_MAST3R_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def oasis_tank(shared_dir: Path) -> Path:
    """The real OASIS tank recording."""
    return shared_dir / "data" / "oasis_tank"
