"""The exception root of the OAT-AUV packages.

Every package (``protocol``, ``firmware_sim``, ``groundstation``, ``hil``)
raises subclasses of :class:`OatError`, mixed with the matching built-in so
callers can catch either (the python-can ``CanError`` pattern).
"""

from __future__ import annotations

__all__ = ["OatError", "VehicleDescriptionError"]


class OatError(Exception):
    """Root of every error raised on purpose by the OAT-AUV packages."""


class VehicleDescriptionError(OatError, ValueError):
    """A vehicle description file is missing a key or holds a bad value."""

    def __init__(self, key: str, reason: str, path: str | None = None) -> None:
        self.key = key
        self.reason = reason
        self.path = path
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{key}: {reason}")
