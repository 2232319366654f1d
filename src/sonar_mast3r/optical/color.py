"""Colour correction of the output pointmap colours (paper, section "Color Correction").

The paper found MASt3R performs worse on colour-corrected inputs, so the correction is applied
only to the colours given to the reconstructed points, after the model has run.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

ColorMode = Literal["equalize", "clahe", "none"]


def correct_colors(
    image: np.ndarray, mode: ColorMode = "equalize", clip: float = 2.0
) -> np.ndarray:
    """Histogram-equalize the luma of a uint8 RGB image (H, W, 3), keeping its chroma.

    ``mode="equalize"``: global histogram equalization (the paper); ``"clahe"``: contrast-limited
    adaptive equalization with ``clip``; ``"none"``: a copy.
    """
    if mode not in ("equalize", "clahe", "none"):
        raise ValueError(f"colour mode must be equalize, clahe or none, got {mode!r}")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
        raise ValueError(
            f"expected a non-empty uint8 RGB image (H, W, 3), got {image.dtype} {image.shape}"
        )
    if mode == "none":
        return image.copy()
    ycc = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2YCrCb)
    if mode == "clahe":
        ycc[..., 0] = cv2.createCLAHE(clipLimit=clip, tileGridSize=(8, 8)).apply(ycc[..., 0])
    else:
        ycc[..., 0] = cv2.equalizeHist(ycc[..., 0])
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)
