"""MASt3R as a :class:`~sonar_mast3r.models.base.PointmapModel` (paper eq. 2).

``encode`` runs the encoder once and caches its tokens in :attr:`EncodedImage.features`;
``predict_encoded(i, j)`` runs one decoder pass with i as view 1, so every output is in
camera i's frame: X_ii, C_i, D_i, Q_i from head 1 and X_ji, C_j, D_j, Q_j from head 2.
Encoder and decoders may run under bf16/fp16 autocast; the heads always run in float32.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from sonar_mast3r.errors import ConfigError, DeviceError
from sonar_mast3r.models.base import EncodedImage, PairPrediction, PointmapModel
from sonar_mast3r.models.mast3r.model import EncoderOutput, Mast3rNet, load_model
from sonar_mast3r.runtime import resolve_device

_DTYPES = {
    "fp32": torch.float32,
    "float32": torch.float32,
    "bf16": torch.bfloat16,
    "bfloat16": torch.bfloat16,
    "fp16": torch.float16,
    "float16": torch.float16,
}


def parse_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """ "fp32" / "bf16" / "fp16" (or a torch dtype) -> torch dtype."""
    if isinstance(dtype, torch.dtype):
        if dtype not in _DTYPES.values():
            raise ConfigError(f"unsupported compute dtype {dtype}")
        return dtype
    try:
        return _DTYPES[str(dtype).lower()]
    except KeyError:
        raise ConfigError(f"unknown dtype {dtype!r} (fp32, bf16, fp16)") from None


def compute_dtype(dtype: str | torch.dtype, device: torch.device) -> torch.dtype:
    """:func:`parse_dtype`, and a DeviceError for fp16 off CUDA (CPU autocast lacks it)."""
    dt = parse_dtype(dtype)
    if dt == torch.float16 and device.type != "cuda":
        raise DeviceError("fp16 autocast needs CUDA; use bf16 or fp32 on the CPU")
    return dt


class Mast3rBackend(PointmapModel):
    """Pointmap backend running our MASt3R network.

    Args:
        model: a loaded :class:`Mast3rNet` (see :func:`load_model`).
        device: where to run; the model is moved there.
        dtype: compute dtype of encoder and decoders (``"fp32"``, ``"bf16"``, ``"fp16"``
            (CUDA only)); heads and outputs are always float32.
        channels_last: DPT convolutions in channels-last layout; ``None`` = on for CPU
            (about 20% faster DPT with oneDNN there), off elsewhere (not measured yet).
    """

    name = "mast3r"
    needs_pose = False

    def __init__(
        self,
        model: Mast3rNet,
        device: torch.device | str | None = None,
        dtype: str | torch.dtype = "fp32",
        channels_last: bool | None = None,
    ) -> None:
        dev = resolve_device(device) if device is not None else next(model.parameters()).device
        super().__init__(dev)
        self.dtype = compute_dtype(dtype, dev)
        self.model = model.to(dev).eval().requires_grad_(False)
        self.model.use_channels_last(dev.type == "cpu" if channels_last is None else channels_last)
        self.desc_dim = model.config.desc_dim
        self.size_multiple = model.config.patch_size

    @classmethod
    def from_checkpoint(
        cls,
        weights_path: str | Path,
        config: Mapping[str, Any] | None = None,
        device: torch.device | str | None = "auto",
        dtype: str | torch.dtype = "fp32",
    ) -> Mast3rBackend:
        """Load weights (see :func:`load_model`) and wrap them."""
        dev = resolve_device(device)
        compute_dtype(dtype, dev)  # before reading gigabytes of weights
        return cls(load_model(weights_path, config=config, device=dev), dev, dtype)

    @contextlib.contextmanager
    def _compute(self) -> Iterator[None]:
        with torch.inference_mode():
            if self.dtype == torch.float32:
                yield
            else:
                with torch.autocast(self.device.type, dtype=self.dtype):
                    yield

    def _check(self, img: torch.Tensor) -> torch.Tensor:
        if not isinstance(img, torch.Tensor) or img.ndim != 4 or img.shape[1] != 3:
            shape = tuple(img.shape) if isinstance(img, torch.Tensor) else type(img).__name__
            raise ValueError(f"expected images (B, 3, H, W) in [-1, 1], got {shape}")
        if not img.is_floating_point():
            raise ValueError(
                f"expected float images in [-1, 1], got {img.dtype} (bytes 0..255? use "
                "prepare_image, or (x / 255 - 0.5) / 0.5)"
            )
        return img.to(self.device, torch.float32)

    def encode(self, img: torch.Tensor) -> EncodedImage:
        """Encode (B, 3, H, W) images in [-1, 1]; the tokens are cached in ``features``."""
        img = self._check(img)
        with self._compute():
            enc = self.model.encode(img)
        return EncodedImage(image=img, features=enc)

    def predict_encoded(
        self,
        enc_i: EncodedImage,
        enc_j: EncodedImage,
        T_ij: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> PairPrediction:
        """One decoder pass with i as view 1; a batch-1 side broadcasts to the other's batch.

        ``T_ij`` and ``K`` are ignored (MASt3R needs no pose).
        """
        fi, fj = _features(enc_i), _features(enc_j)
        with self._compute():
            oi, oj = self.model.decode_pair(fi, fj)
        return PairPrediction(
            X_ii=oi.pts3d,
            X_ji=oj.pts3d,
            C_i=oi.conf,
            C_j=oj.conf,
            D_i=oi.desc,
            D_j=oj.desc,
            Q_i=oi.desc_conf,
            Q_j=oj.desc_conf,
        )

    def predict(
        self,
        img_i: torch.Tensor,
        img_j: torch.Tensor,
        T_ij: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> PairPrediction:
        """Predict from images; same-shaped images share one batched encoder pass."""
        img_i, img_j = self._check(img_i), self._check(img_j)
        with self._compute():
            fi, fj = self.model.encode_many(img_i, img_j)
        return self.predict_encoded(EncodedImage(img_i, fi), EncodedImage(img_j, fj), T_ij, K)


def _features(enc: EncodedImage) -> EncoderOutput:
    if not isinstance(enc.features, EncoderOutput):
        raise TypeError("EncodedImage was not produced by Mast3rBackend.encode")
    return enc.features
