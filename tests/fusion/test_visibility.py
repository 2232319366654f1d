"""fusion.visibility: free space seen by keyframes, who may judge a point, and depth edges."""

from __future__ import annotations

import pytest
import torch

from sonar_mast3r.fusion.visibility import depth_edges, seen_through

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


def test_votes_and_all_judges():
    # keyframes 0 and 1 near (0.5 m), 2 far (1.0 m); a point 5 cm above the floor
    R, c, depth, valid = _views([0.5, 0.5, 1.0])
    p = torch.tensor([[0.0, 0.0, 0.05]], dtype=torch.float64)
    args = (R, c, depth, valid, K, 0.03)
    assert seen_through(p, *args, votes=3)  # all three saw through it
    assert not seen_through(p, *args, votes=4)
    # from near keyframe 0: only keyframe 1 is as close; "all" lets the far one judge too
    src = torch.tensor([0])
    assert seen_through(p, *args, source=src, votes=1)
    assert not seen_through(p, *args, source=src, votes=2)
    assert seen_through(p, *args, source=src, nearer=False, votes=2)
    assert not seen_through(p, *args, source=src, nearer=False, votes=3)  # never its own
    with pytest.raises(ValueError, match="votes"):
        seen_through(p, *args, votes=0)


def test_depth_edges_flag_the_pixels_within_the_radius_of_a_step_only():
    # a box top at 0.5 m on a floor at 0.6 m (columns 20..) plus a gently tilted floor row
    z = torch.full((1, H, W), 0.6, dtype=torch.float64)
    z[0, :, 20:] = 0.5
    z[0] += 0.0005 * torch.arange(H, dtype=torch.float64)[:, None]  # 0.1 %/px: a slanted floor
    edge = depth_edges(z, 3, 0.05)[0]
    cols = edge.any(0).nonzero().squeeze(1).tolist()
    assert cols == [17, 18, 19, 20, 21, 22]  # 3 px either side of the step, nothing else
    assert edge[:, 17:23].all()
    # a looser threshold lets the 18 % step pass; a wider radius flags a wider band
    assert not depth_edges(z, 3, 0.2).any()
    assert depth_edges(z, 5, 0.05)[0].any(0).nonzero().squeeze(1).tolist() == list(range(15, 25))
    # a missing depth next to a pixel flags it; the missing pixel itself is not flagged
    z[0, 10, 5] = float("nan")
    e = depth_edges(z, 1, 0.05)[0]
    assert e[10, 4] and e[10, 6] and e[9, 5] and e[11, 5] and not e[10, 5]
    with pytest.raises(ValueError):
        depth_edges(z, 0, 0.05)
