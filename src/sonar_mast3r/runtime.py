"""Compute-device selection shared by every stage (one code path for CPU and CUDA)."""

from __future__ import annotations

import torch

from sonar_mast3r.errors import DeviceError


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """Turn ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"auto"`` or ``None`` into a torch device.

    ``None`` and ``"auto"`` pick CUDA when available, else CPU. Asking for CUDA on a machine
    without it (or for a GPU it lacks, or for any other device type) raises
    :class:`DeviceError` instead of failing later inside a kernel.
    """
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise DeviceError(f"unknown device {device!r}: use cpu, cuda, cuda:N or auto")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(
            f"device {device!r} requested but CUDA is not available on this machine "
            "(torch was built without CUDA or no GPU is visible); use --device cpu"
        )
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise DeviceError(
            f"device {device!r} requested but this machine has {torch.cuda.device_count()} GPU(s)"
        )
    return dev
