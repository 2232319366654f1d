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


def test_confidence_floor_leaves_no_information_pixels_out_of_the_average() -> None:
    # Pixel 0: a confident start, then a floor-level observation (the stereo backend's C = 1
    # with a filled-in depth) that must not move it. Pixel 1: floor-level start, then two
    # confident observations averaged by C - 1. Pixel 2: never above the floor.
    s = _state(torch.tensor([[0.0, 0, 1], [0, 0, 5], [0, 0, 7]]), torch.tensor([4.0, 1.0, 1.0]))
    s.update(
        torch.tensor([[0.0, 0, 9], [0, 0, 2], [0, 0, 8]]), torch.ones(3), "weighted_pointmap", 1.0
    )
    assert torch.allclose(s.X[:, 2], torch.tensor([1.0, 5.0, 7.0]))
    s.update(
        torch.tensor([[0.0, 0, 1], [0, 0, 2], [0, 0, 9]]),
        torch.tensor([4.0, 3.0, 1.0]),
        "weighted_pointmap",
        1.0,
    )
    s.update(
        torch.tensor([[0.0, 0, 1], [0, 0, 4], [0, 0, 9]]),
        torch.tensor([4.0, 5.0, 1.0]),
        "weighted_pointmap",
        1.0,
    )
    assert torch.allclose(s.X[:, 2], torch.tensor([1.0, (2 * 2 + 4 * 4) / 6, 7.0]))
    assert torch.allclose(s.W, torch.tensor([9.0, 6.0, 0.0]))
    # C and N count every observation as without the floor, so C_mean is unchanged.
    assert torch.allclose(s.C, torch.tensor([13.0, 10.0, 4.0])) and s.N == 4
    # Without a floor the C = 1 observation pulls the point (the spec's filter).
    t = _state(torch.tensor([[0.0, 0, 1]]), torch.tensor([4.0]))
    t.update(torch.tensor([[0.0, 0, 9]]), torch.ones(1), "weighted_pointmap")
    assert torch.allclose(t.X[:, 2], torch.tensor([(4 * 1 + 9) / 5]))
