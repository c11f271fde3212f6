"""Errors raised on purpose by the ground station (one module for the package).

Every class derives from :class:`GroundstationError`, itself an
:class:`protocol.errors.OatError`, mixed with the matching built-in so callers can
catch either (the python-can ``CanError`` pattern).
"""

from __future__ import annotations

from protocol.errors import KeyedValueError, OatError, ScenarioError

__all__ = [
    "AllocationError",
    "BoardDisarmedError",
    "ControllerConfigError",
    "ControllerError",
    "EstimationError",
    "GcsError",
    "GroundstationError",
    "LinkLostError",
    "MissionError",
    "TelemetryError",
]


class GroundstationError(OatError):
    """Root of the ground station's errors."""


class AllocationError(GroundstationError, ValueError):
    """A thrust allocation was asked for with bad arguments (shape, NaN, unknown DOF)."""


class EstimationError(GroundstationError, ValueError):
    """A sensor sample or estimator setting that cannot be used."""


class TelemetryError(GroundstationError, ValueError):
    """A telemetry file or record that cannot be written or read."""


class GcsError(GroundstationError, RuntimeError):
    """The ground station cannot start or continue a run (with the reason a person needs)."""


class LinkLostError(GcsError):
    """The board stopped answering during a run."""


class BoardDisarmedError(GcsError):
    """The board disarmed itself during a run (failsafe, restart): the run ends, no re-arm."""


class ControllerConfigError(GroundstationError, KeyedValueError):
    """A controller configuration key is missing or holds a bad value."""


class ControllerError(GroundstationError, ValueError):
    """A controller was built or stepped with bad arguments (unknown name, DOF, NaN state)."""


class MissionError(GroundstationError, ScenarioError):
    """A mission file or mapping is missing a field or holds a bad value."""

    @property
    def field(self) -> str:
        """The dotted field (the mission files' word for :attr:`key`)."""
        return self.key

    @property
    def source(self) -> str | None:
        """The file or ``<memory>`` the mission came from (:attr:`path`)."""
        return self.path
