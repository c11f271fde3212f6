"""Errors raised on purpose by the ground station (one module for the package).

Every class derives from :class:`GroundstationError`, itself an
:class:`protocol.errors.OatError`, mixed with the matching built-in so callers can
catch either (the python-can ``CanError`` pattern).
"""

from __future__ import annotations

from protocol.errors import OatError

__all__ = ["AllocationError", "GroundstationError"]


class GroundstationError(OatError):
    """Root of the ground station's errors."""


class AllocationError(GroundstationError, ValueError):
    """A thrust allocation was asked for with bad arguments (shape, NaN, unknown DOF)."""
