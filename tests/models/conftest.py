"""Fixtures of the model tests: the tiny random-weight MASt3R (one_thread: tests/conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sonar_mast3r.models.mast3r import load_model


@pytest.fixture(scope="module")
def tiny(shared_dir: Path):
    """(fixture folder, model) of ``shared/fixtures/mast3r_tiny``."""
    root = shared_dir / "fixtures" / "mast3r_tiny"
    if not root.is_dir():
        pytest.skip("mast3r_tiny fixture not available")
    cfg = json.loads((root / "config.json").read_text())
    return root, load_model(root / "model.safetensors", config=cfg, device="cpu")
