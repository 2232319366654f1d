"""Device selection: what is asked for is given, or a DeviceError says why not."""

from __future__ import annotations

import pytest
import torch

from sonar_mast3r.errors import DeviceError
from sonar_mast3r.runtime import resolve_device


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None).type in ("cpu", "cuda")
    assert resolve_device("auto") == resolve_device(None)
    for bad in ("foo", "mps", "cuda:x", ""):
        with pytest.raises(DeviceError, match="unknown device"):
            resolve_device(bad)
    n = torch.cuda.device_count()
    with pytest.raises(DeviceError, match="CUDA is not available" if n == 0 else "GPU"):
        resolve_device(f"cuda:{n}")
