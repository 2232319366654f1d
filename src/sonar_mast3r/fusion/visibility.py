"""Free space seen by the keyframes: which points lie where a camera saw through.

A confident keyframe pixel says two things: there is a surface at its depth, and the space in
front of it along its ray is empty. A point that projects into such a pixel more than a
margin *in front of* the pixel's depth therefore sits in space that keyframe saw through. The
fusion uses this twice (docs/fusion.md): to keep the acoustic fill out of what the camera
saw, and to drop the optical map's own points that other keyframes saw through (the skirts a
coarse, distant view leaves next to an object's edges). :func:`depth_edges` finds a
keyframe's own pixels that straddle a depth edge.

Conventions: world points in metres; each keyframe has a rigid camera-to-world pose (rotation
and camera centre, OpenCV camera frame) and a metric depth map ``z`` (along the optical axis,
not the ray length) on the rectified pinhole image ``K``; pixels are looked up at the nearest
pixel centre.
"""

from __future__ import annotations

import torch


def seen_through(
    points: torch.Tensor,
    R: torch.Tensor,
    c: torch.Tensor,
    depth: torch.Tensor,
    valid: torch.Tensor,
    K: torch.Tensor,
    margin: float,
    *,
    source: torch.Tensor | None = None,
    nearer: bool = True,
    votes: int = 1,
) -> torch.Tensor:
    """Mask (N,) of the points at least ``votes`` keyframes saw through (module docstring).

    Args:
        points: (N, 3) world points.
        R: (B, 3, 3) camera-to-world rotations of the B keyframes.
        c: (B, 3) their camera centres (world).
        depth: (B, H, W) metric z of each keyframe pixel.
        valid: (B, H, W) bool, the pixels whose depth counts (confident, finite).
        K: (3, 3) pinhole intrinsics shared by the keyframes.
        margin: metres the pixel's depth must exceed the point's depth by.
        source: optional (N,) long, the keyframe each point comes from. Then a keyframe does
            not judge its own points, and with ``nearer`` only keyframes that see the point
            from no farther away (z no larger than in its own keyframe) do, so a coarser view
            cannot remove a finer view's detail.
        nearer: with ``source``, the "no farther away" rule above (ignored without it).
        votes: how many keyframes must have seen through a point (more than one: a single
            keyframe with a wrong depth cannot remove correct points).

    Returns:
        (N,) bool on ``points``' device.
    """
    if votes < 1:
        raise ValueError(f"seen_through: votes must be >= 1, got {votes}")
    N = points.shape[0]
    B, H, W = depth.shape
    if N == 0 or B == 0:
        return torch.zeros(N, dtype=torch.bool, device=points.device)
    count = torch.zeros(N, dtype=torch.int32, device=points.device)
    dt = points.dtype
    R, c, K = R.to(points.device, dt), c.to(points.device, dt), K.to(points.device, dt)
    depth = depth.to(points.device, dt)
    valid = valid.to(points.device)
    own_z = None
    if source is not None:
        source = source.to(points.device)
        # z of each point in its own keyframe: (p - c_src) . (R_src's optical axis)
        own_z = ((points - c[source]) * R[source, :, 2]).sum(-1)
    for b in range(B):
        q = (points - c[b]) @ R[b]  # camera coordinates (R^T (p - c) for every row)
        z = q[:, 2]
        front = z > 1e-6
        zs = torch.where(front, z, torch.ones_like(z))
        u = torch.round(K[0, 0] * q[:, 0] / zs + K[0, 2])
        v = torch.round(K[1, 1] * q[:, 1] / zs + K[1, 2])
        ok = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        if source is not None:
            ok &= source != b
            if nearer:
                ok &= z <= own_z  # type: ignore[operator]
        sel = torch.nonzero(ok).squeeze(1)
        idx = (v[sel] * W + u[sel]).long()
        zb = depth[b].reshape(-1)[idx]
        hit = valid[b].reshape(-1)[idx] & (zb - z[sel] > margin)
        count[sel[hit]] += 1
    return count >= votes


def depth_edges(z: torch.Tensor, radius: int, rel: float) -> torch.Tensor:
    """Mask (B, H, W) of the pixels of depth maps ``z`` (B, H, W) that straddle a depth edge.

    A pixel is on an edge when the pixel ``radius`` away to its left, right, top or bottom
    (the border pixel repeated outside the image) has a depth differing from its own by more
    than ``rel`` times its own, or no finite depth. Flow-based depth is smoothed over a patch
    of pixels, so beside an object's far edge such pixels get depths between the object and
    the floor behind it: points in the air that make the object measure too large
    (docs/fusion.md, "Depth edges"). Non-finite pixels themselves are not flagged.
    """
    if radius < 1 or rel <= 0:
        raise ValueError(f"depth_edges: need radius >= 1 and rel > 0, got {radius}, {rel}")
    H, W = z.shape[-2:]
    r = radius
    zp = torch.nn.functional.pad(z[:, None], (r, r, r, r), mode="replicate")[:, 0]
    edge = torch.zeros_like(z, dtype=torch.bool)
    for dy, dx in ((0, r), (0, -r), (r, 0), (-r, 0)):
        n = zp[:, r + dy : r + dy + H, r + dx : r + dx + W]
        edge |= ~((n - z).abs() <= rel * z)  # a NaN neighbour counts as an edge
    return edge & torch.isfinite(z)
