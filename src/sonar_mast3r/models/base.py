"""The pointmap-backend interface the fusion pipeline calls (paper eq. 2).

A backend takes two preprocessed images i and j (rectified pinhole, same size, float
(B, 3, H, W) in [-1, 1]) and returns, in image i's camera frame (OpenCV axes):

* ``X_ii`` (B, H, W, 3): the 3-D point seen by each pixel of image i,
* ``X_ji`` (B, H, W, 3): the 3-D point seen by each pixel of image j, expressed in frame i,
* ``C_i``, ``C_j`` (B, H, W): pointmap confidences (>= 1 for MASt3R; larger is better),
* ``D_i``, ``D_j`` (B, H, W, d): unit-norm dense descriptors for matching,
* ``Q_i``, ``Q_j`` (B, H, W): descriptor confidences.

The scale of the pointmaps is arbitrary (MASt3R) or metric (a classical backend using the
known relative pose); the fusion pipeline rescales either way.

Relative pose convention: ``T_ij`` (B, 4, 4) is the pose of camera j in camera i's frame,
``p_i = T_ij p_j`` (i.e. ``T_Wi^-1 T_Wj``). ``K`` (B, 3, 3) holds the intrinsics of the
preprocessed images. MASt3R ignores both; a classical backend needs them.

Tracking encodes a keyframe once and decodes it against many frames: :meth:`encode` returns
an opaque, cacheable :class:`EncodedImage`; :meth:`predict_encoded` pairs two of them.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, fields
from typing import Any

import torch


@dataclass
class PairPrediction:
    """Outputs of a pointmap backend for the pair (i, j); all tensors batched, frame i."""

    X_ii: torch.Tensor
    X_ji: torch.Tensor
    C_i: torch.Tensor
    C_j: torch.Tensor
    D_i: torch.Tensor
    D_j: torch.Tensor
    Q_i: torch.Tensor
    Q_j: torch.Tensor

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> PairPrediction:
        """Move (and optionally cast) every tensor."""
        return PairPrediction(
            **{f.name: getattr(self, f.name).to(device=device, dtype=dtype) for f in fields(self)}
        )

    def __getitem__(self, b: int | slice) -> PairPrediction:
        """Select batch element(s), keeping the batch dimension for a slice."""
        return PairPrediction(**{f.name: getattr(self, f.name)[b] for f in fields(self)})


@dataclass
class EncodedImage:
    """A backend's cached per-image state (encoder features, image pyramid, ...)."""

    image: torch.Tensor
    """The preprocessed image (B, 3, H, W) in [-1, 1]."""
    features: Any = None
    """Backend-specific content; opaque to callers."""


class PointmapModel(abc.ABC):
    """Base class of pointmap backends (MASt3R, classical stereo, test doubles)."""

    #: Short identifier recorded in run metadata (``"mast3r"``, ``"stereo"``, ...).
    name: str = "base"
    #: Descriptor dimension d.
    desc_dim: int = 24
    #: True when the backend needs ``T_ij`` and ``K`` (a classical backend).
    needs_pose: bool = False
    #: True when the pointmaps are metric by construction (triangulated over the known
    #: baseline): a pair without an acoustic scale may then reuse the last one. MASt3R's
    #: scale differs per pair, so the fusion must verify it against the keyframe instead.
    metric: bool = False
    #: Image width and height must be multiples of this (a ViT's patch size).
    size_multiple: int = 1

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)

    @abc.abstractmethod
    def encode(self, img: torch.Tensor) -> EncodedImage:
        """Encode images (B, 3, H, W) in [-1, 1] once, for reuse across many pairs."""

    @abc.abstractmethod
    def predict_encoded(
        self,
        enc_i: EncodedImage,
        enc_j: EncodedImage,
        T_ij: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> PairPrediction:
        """Predict the pair (i, j) from two encodings; see the module docstring for outputs."""

    def predict(
        self,
        img_i: torch.Tensor,
        img_j: torch.Tensor,
        T_ij: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> PairPrediction:
        """Predict the pair (i, j) from images (B, 3, H, W) in [-1, 1]."""
        return self.predict_encoded(self.encode(img_i), self.encode(img_j), T_ij, K)
