"""Shared fixtures: the standard vehicle."""

from __future__ import annotations

import os

# pymavlink must see this before mavutil is imported anywhere (DESIGN section 12).
os.environ.setdefault("MAVLINK20", "1")

import pytest

from protocol.vehicle import VehicleDescription, load_vehicle


@pytest.fixture(scope="session")
def vehicle() -> VehicleDescription:
    """The shipped OAT-AUV description."""
    return load_vehicle()
