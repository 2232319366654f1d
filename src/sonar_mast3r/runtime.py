"""Compute-device selection shared by every stage (one code path for CPU and CUDA)."""

from __future__ import annotations

import torch

from sonar_mast3r.errors import DeviceError


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """Turn ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"auto"`` or ``None`` into a torch device.

    ``None`` and ``"auto"`` pick CUDA when available, else CPU. Asking for CUDA on a machine
    without it raises :class:`DeviceError` instead of failing later inside a kernel.
    """
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(
            f"device {device!r} requested but CUDA is not available on this machine "
            "(torch was built without CUDA or no GPU is visible); use --device cpu"
        )
    return dev
