"""Shared pieces of the MASt3R tests: the fixture tolerance and its error measure."""

from __future__ import annotations

import torch

#: Required agreement with the reference outputs (issue 4): relative to the tensor's max.
TOL = 2e-5


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|, in float64."""
    assert a.shape == b.shape, (a.shape, b.shape)
    return ((a.double() - b.double()).abs().max() / b.double().abs().max()).item()
