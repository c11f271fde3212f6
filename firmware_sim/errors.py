"""Errors raised on purpose by the simulated onboard controller (``firmware_sim``)."""

from __future__ import annotations

from protocol.errors import OatError

__all__ = [
    "FirmwareError",
    "LockstepTimeoutError",
    "ParamError",
    "ParamFileError",
    "SchedulerError",
]


class FirmwareError(OatError):
    """Root of the ``firmware_sim`` errors."""


class ParamError(FirmwareError, ValueError):
    """A parameter name or value is not acceptable (unknown name, out of range, wrong type)."""

    def __init__(self, name: str, reason: str) -> None:
        self.name = name
        self.reason = reason
        super().__init__(f"{name}: {reason}")


class ParamFileError(FirmwareError, ValueError):
    """A parameter file cannot be read or parsed; names the file, the line and the reason."""

    def __init__(self, path: str, line: int, reason: str) -> None:
        self.path = path
        self.line = line
        self.reason = reason
        where = f"{path}:{line}" if line > 0 else path
        super().__init__(f"{where}: {reason}")


class SchedulerError(FirmwareError, ValueError):
    """A scheduler task is declared with a bad name or rate."""


class LockstepTimeoutError(FirmwareError, TimeoutError):
    """In lockstep mode a peer stayed silent past the wall-clock timeout."""

    def __init__(self, peer: str, waited_s: float, what: str) -> None:
        self.peer = peer
        self.waited_s = waited_s
        super().__init__(
            f"lockstep: no {what} from the {peer} for {waited_s:.2f} s (wall clock); is it running?"
        )
