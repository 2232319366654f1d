"""Fusion tests run torch single-threaded: the tensors are small, and on a shared 2-core box
intra-op threads mostly wait on each other."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _single_thread(one_thread):
    yield
