"""The exception root of the OAT-AUV packages.

Every package (``protocol``, ``firmware_sim``, ``groundstation``, ``hil``)
raises subclasses of :class:`OatError`, mixed with the matching built-in so
callers can catch either (the python-can ``CanError`` pattern).
"""

from __future__ import annotations

__all__ = [
    "CanMessageError",
    "CanSpecError",
    "KeyedValueError",
    "LinkClosedError",
    "LinkError",
    "OatError",
    "ScenarioError",
    "SigningError",
    "VehicleDescriptionError",
]


class OatError(Exception):
    """Root of every error raised on purpose by the OAT-AUV packages."""


class KeyedValueError(OatError, ValueError):
    """A file or mapping is missing a key or holds a bad value: ``path: key: reason``.

    The common shape of every data-file error (vehicle description, controller
    configuration, mission); ``key`` is the dotted key, ``path`` the file (or None).
    """

    def __init__(self, key: str, reason: str, path: str | None = None) -> None:
        self.key = key
        self.reason = reason
        self.path = path
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{key}: {reason}")


class VehicleDescriptionError(KeyedValueError):
    """A vehicle description file is missing a key or holds a bad value."""


class ScenarioError(KeyedValueError):
    """A mission file's shared parts (name, DOF, duration, start, disturbance) are missing or bad."""


class LinkError(OatError, OSError):
    """A link could not be opened or failed while in use."""


class LinkClosedError(LinkError):
    """The link was closed, locally or by its peer."""


class SigningError(OatError, ValueError):
    """A signing key or signing state file is unusable (length, permissions, format)."""


class CanSpecError(OatError, ValueError):
    """A bad ``IFACE:CHANNEL`` string, or a bus that cannot be opened."""


class CanMessageError(OatError, ValueError):
    """A CAN message with values outside its contract (e.g. a non-finite pulse width)."""
