"""Errors of the harness (``hil``): one root, :class:`HilError`, under :class:`OatError`.

Each class mixes in the matching built-in, so callers may catch either.
"""

from __future__ import annotations

from protocol.errors import OatError


class HilError(OatError):
    """Root of every error raised on purpose by the harness."""


class PlantError(HilError):
    """Root of the errors raised by the plant (dynamics, actuators, disturbances)."""


class PlantConfigError(PlantError, ValueError):
    """A plant, current or wave configuration holds a bad value."""


class VlinkError(HilError, OSError):
    """The virtual null-modem could not be set up or operated."""


class VlinkConfigError(HilError, ValueError):
    """An impairment or option of the virtual null-modem is out of range."""


class PlantNodeError(PlantError, RuntimeError):
    """The plant node cannot run (bad configuration, a bus that fails)."""


class PlantNodeConfigError(PlantError, ValueError):
    """A plant node option is out of range."""


class LockstepTimeoutError(PlantError, TimeoutError):
    """In lockstep a peer stayed silent past the wall-clock timeout."""

    def __init__(self, peer: str, waited_s: float, what: str, hint: str = "is it running?") -> None:
        self.peer = peer
        self.waited_s = waited_s
        super().__init__(f"lockstep: no {what} from the {peer} for {waited_s:.2f} s (wall clock); {hint}")


class LauncherError(HilError, RuntimeError):
    """The split system could not be started, or a run could not go on (``oat-hil up``)."""


class RunnerError(HilError, ValueError):
    """An offline run (``oat-hil run``, ``oat-hil paper``) cannot be set up: an option out of range."""
