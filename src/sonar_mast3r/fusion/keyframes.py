"""Frames and keyframes with canonical metric pointmaps (spec-mast3r-slam §2).

A :class:`FrameState` keeps what the pipeline needs of a processed frame: the backend's cached
encoding, the measured camera-to-world arm pose ``T_WC`` (float64 4x4), the rectified image, and
its canonical pointmap ``X`` (n, 3) in its own camera frame, already metric (``s_m s_p``-scaled),
with the confidence accumulator ``C`` (n,) and observation count ``N`` (mean confidence
``C̄ = C / N``). Pixels are flattened row-major (``m = u + W v``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from sonar_mast3r.models.base import EncodedImage

FilteringMode = Literal["weighted_pointmap", "recent", "first"]


@dataclass(eq=False)
class FrameState:
    """A processed frame (a keyframe when ``keyframe_id`` is set)."""

    frame_index: int
    timestamp: float
    T_WC: np.ndarray
    """Measured (arm) camera-to-world pose, float64 (4, 4)."""
    image: np.ndarray
    """Rectified uint8 RGB (H, W, 3) (uncorrected: the model's input)."""
    enc: EncodedImage
    X: torch.Tensor
    """(n, 3) float32 canonical pointmap, own camera frame, metres."""
    C: torch.Tensor
    """(n,) float32 confidence accumulator."""
    N: int = 1
    N_updates: int = 1
    s_m: float = float("nan")
    s_p: float = 1.0
    keyframe_id: int | None = None
    D_A: torch.Tensor | None = None
    """Acoustic depth (H, W) rendered at ``T_WC`` (kept for keyframes: edge scale estimates)."""
    scale_verified: bool = True
    """False when neither the sonar (``s_m``) nor a keyframe (``s_p``) checked the scale of
    ``X`` (a non-metric backend reusing another pair's ``s_m``): such a frame is only a
    recovery reference, never a keyframe, and no other frame's ``s_p`` is fitted against it."""
    W: torch.Tensor | None = None
    """(n,) weight of ``X`` in the running average when a confidence floor is set (the sum of
    the observations' ``C - floor``); ``None`` until the first such update."""

    @property
    def C_mean(self) -> torch.Tensor:
        """Mean canonical confidence ``C / N`` (n,)."""
        return self.C / self.N

    @property
    def mean_confidence(self) -> float:
        return float(self.C_mean.mean())

    def update(
        self,
        X_new: torch.Tensor,
        C_new: torch.Tensor,
        mode: FilteringMode,
        floor: float | None = None,
    ) -> None:
        """Fuse a new observation of this frame's pixels (spec §2.2), in its own camera frame.

        ``X_new`` (n, 3), ``C_new`` (n,). With ``floor`` set, ``weighted_pointmap`` weighs each
        observation by ``max(C - floor, 0)`` instead of ``C``: a pixel the backend reports at
        the floor (the stereo backend's ``C = 1``: no depth, a filled-in value) then leaves
        ``X`` as it is. ``C`` and ``N``, and so ``C_mean``, count every observation either way.
        """
        ok = torch.isfinite(X_new).all(-1) & torch.isfinite(C_new)
        C_new = torch.where(ok, C_new, torch.zeros_like(C_new))
        X_new = torch.where(ok.unsqueeze(-1), X_new, self.X)
        if mode == "weighted_pointmap":
            if floor is None:
                w_old, w_new = self.C, C_new
            else:
                if self.W is None:
                    self.W = (self.C - floor * self.N).clamp_min(0)
                w_old, w_new = self.W, (C_new - floor).clamp_min(0)
            w_sum = w_old + w_new
            X = (w_old.unsqueeze(-1) * self.X + w_new.unsqueeze(-1) * X_new) / w_sum.clamp_min(
                1e-12
            ).unsqueeze(-1)
            # No weight yet on either side: keep the first value (not a zero point).
            self.X = torch.where((w_sum > 0).unsqueeze(-1), X, self.X)
            if floor is not None:
                self.W = w_sum
            self.C = self.C + C_new
            self.N += 1
        elif mode == "recent" or (mode == "first" and self.N_updates == 1):
            self.X, self.C, self.N = X_new, C_new, 1
            self.W = None
        self.N_updates += 1


@dataclass
class KeyframeMap:
    """All keyframes, their optimised Sim(3) poses, components and alignments."""

    keyframes: list[FrameState] = field(default_factory=list)
    poses: dict[int, torch.Tensor] = field(default_factory=dict)
    """keyframe id -> (8,) float64 optimised camera-to-world Sim(3) (before X)."""
    alignment: dict[int, torch.Tensor] = field(default_factory=dict)
    """component root keyframe id -> (8,) Sim(3) X of that component."""
    component_of: dict[int, int] = field(default_factory=dict)
    """keyframe id -> component root keyframe id."""

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def last(self) -> FrameState | None:
        return self.keyframes[-1] if self.keyframes else None
