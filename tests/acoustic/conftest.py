"""Fixtures of the acoustic tests: the real tank recording, loaded once per session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

#: Sonar files of the tank recording used by the fast reference-mode regression.
REFERENCE_FILES = 240


def _require(path: Path) -> Path:
    if not (path / "son_poses.pkl").is_file():
        pytest.skip(f"OASIS tank recording not found at {path}")
    return path


@pytest.fixture(scope="session")
def tank_head(oasis_tank: Path):
    """The first REFERENCE_FILES sonar frames of the tank recording (no camera)."""
    from sonar_mast3r.io.oasis import read_oasis

    return read_oasis(_require(oasis_tank), max_frames=REFERENCE_FILES, load_camera=False)


@pytest.fixture(scope="session")
def tank_exact_frames(oasis_tank: Path):
    """The tank recording with every other sonar frame of those exact mode's default gate
    keeps (404 frames: enough views for the wall and floor, half the loading time)."""
    from sonar_mast3r.acoustic.carve import CarveConfig
    from sonar_mast3r.io.oasis import read_oasis
    from sonar_mast3r.io.safe_pickle import load_plain_pickle

    root = _require(oasis_tank)
    poses = np.asarray(load_plain_pickle(root / "son_poses.pkl"), dtype=np.float64)
    used = CarveConfig().setup().select(poses)[::2]
    return read_oasis(root, frames=[int(i) for i in used], load_camera=False)
