"""Fusion tests run torch single-threaded: the tensors are small, and on a shared 2-core box
intra-op threads mostly wait on each other."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
