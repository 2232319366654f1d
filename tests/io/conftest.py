"""Fixtures shared by the importer tests."""

from __future__ import annotations

import pytest

from tests.io.test_ros_helpers import BagSpec, write_bag


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """``bag(**spec)``: a recording (by default 10 sonar and 4 camera frames) written once
    per module and shared by its tests."""
    cache = {}

    def get(**kw):
        spec = BagSpec(**kw)
        if repr(spec) not in cache:
            cache[repr(spec)] = write_bag(tmp_path_factory.mktemp("bag"), spec)
        return cache[repr(spec)]

    return get
