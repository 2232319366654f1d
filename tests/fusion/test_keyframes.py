"""Canonical pointmap fusion (spec-mast3r-slam §2.2)."""

from __future__ import annotations

import numpy as np
import torch

from sonar_mast3r.fusion.keyframes import FrameState
from sonar_mast3r.models.base import EncodedImage


def _state(X, C):
    return FrameState(
        0,
        0.0,
        np.eye(4),
        np.zeros((1, 2, 3), np.uint8),
        EncodedImage(torch.zeros(1, 3, 1, 2)),
        X,
        C,
    )


def test_weighted_pointmap_is_confidence_weighted_mean() -> None:
    s = _state(torch.tensor([[0.0, 0, 1], [0, 0, 2]]), torch.tensor([1.0, 3.0]))
    s.update(
        torch.tensor([[0.0, 0, 3], [0, 0, float("nan")]]),
        torch.tensor([3.0, 5.0]),
        "weighted_pointmap",
    )
    assert torch.allclose(s.X[:, 2], torch.tensor([2.5, 2.0]))  # NaN observation ignored
    assert torch.allclose(s.C, torch.tensor([4.0, 3.0])) and s.N == 2
    assert torch.allclose(s.C_mean, torch.tensor([2.0, 1.5]))


def test_recent_and_first_modes() -> None:
    s = _state(torch.zeros(2, 3), torch.ones(2))
    s.update(torch.ones(2, 3), torch.full((2,), 2.0), "first")
    s.update(torch.full((2, 3), 5.0), torch.full((2,), 9.0), "first")
    assert torch.all(s.X == 1) and s.N_updates == 3
    s.update(torch.full((2, 3), 7.0), torch.full((2,), 4.0), "recent")
    assert torch.all(s.X == 7) and torch.all(s.C == 4) and s.N == 1
