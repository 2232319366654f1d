"""fusion.visibility.seen_through: free space seen by keyframes, and who may judge a point."""

from __future__ import annotations

import torch

from sonar_mast3r.fusion.visibility import seen_through

H, W, F = 48, 64, 40.0
K = torch.tensor([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
# Camera looking straight down (OpenCV: z forward = world -z, x = world x, y = world -y).
DOWN = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=torch.float64)


def _views(heights):
    """Keyframes above the floor z = 0 at the given heights, each seeing the floor exactly."""
    B = len(heights)
    R = DOWN.expand(B, 3, 3).clone()
    c = torch.tensor([[0.0, 0.0, h] for h in heights], dtype=torch.float64)
    depth = torch.tensor(heights, dtype=torch.float64).view(B, 1, 1).expand(B, H, W).clone()
    return R, c, depth, torch.ones(B, H, W, dtype=torch.bool)


def test_points_in_front_of_a_seen_surface_are_free_space():
    R, c, depth, valid = _views([0.5])
    pts = torch.tensor(
        [[0.0, 0.0, 0.05], [0.02, 0.01, 0.0], [0.0, 0.0, -0.05], [0.0, 0.0, 0.02]],
        dtype=torch.float64,
    )  # 5 cm above the floor, on it, below it, 2 cm above it
    got = seen_through(pts, R, c, depth, valid, K, 0.03)
    assert got.tolist() == [True, False, False, False]
    # a pixel that does not count (not confident) reports nothing
    valid[:] = False
    assert not seen_through(pts, R, c, depth, valid, K, 0.03).any()
    # outside every image: nothing either
    far = torch.tensor([[5.0, 0.0, 0.05]], dtype=torch.float64)
    assert not seen_through(far, R, c, depth, torch.ones_like(valid), K, 0.03).any()


def test_only_other_keyframes_at_least_as_close_judge_the_maps_own_points():
    R, c, depth, valid = _views([0.5, 1.0])  # keyframe 0 near, keyframe 1 far
    above = torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 0.05]], dtype=torch.float64)
    # without sources (e.g. the acoustic fill) every keyframe judges: both points are free space
    assert seen_through(above, R, c, depth, valid, K, 0.03).tolist() == [True, True]
    # from the far keyframe (a skirt): the near one saw through it. From the near keyframe (a
    # detail the far one blurred): only a keyframe as close may remove it, and none is.
    src = torch.tensor([1, 0])
    assert seen_through(above, R, c, depth, valid, K, 0.03, source=src).tolist() == [True, False]
    # a keyframe never judges its own points
    solo = _views([0.5])
    one = above[:1]
    assert not seen_through(one, *solo[:2], solo[2], solo[3], K, 0.03, source=torch.tensor([0]))
    assert seen_through(
        torch.zeros(0, 3, dtype=torch.float64), R, c, depth, valid, K, 0.03
    ).shape == (0,)
