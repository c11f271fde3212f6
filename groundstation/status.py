"""The live status line of a run: one line on stderr, rewritten in place, only on a terminal.

Library code may use it (it writes to a stream it was given, not through ``print``);
when the stream is not a tty (a pipe, CI, a log file) it writes nothing, so
machine-readable output and logs stay clean.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TextIO

import numpy as np

from groundstation.control_types import DOF_NAMES, VehicleState

__all__ = ["StatusLine", "format_status"]

_CLEAR_TO_EOL = "\x1b[K"  # ANSI/ECMA-48 "erase in line"


class StatusLine:
    """A throttled single-line status display (carriage return + erase to end of line)."""

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        min_interval_s: float = 0.2,
        enabled: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self._stream, "isatty", None)
            enabled = bool(isatty()) if callable(isatty) else False
        self.enabled = enabled
        self._min_interval_s = min_interval_s
        self._clock = clock
        self._last_s = -math.inf
        self._shown = False

    def due(self) -> bool:
        """Whether :meth:`update` would show a line now (for callers whose text costs to build)."""
        return self.enabled and self._clock() - self._last_s >= self._min_interval_s

    def update(self, text: str, *, force: bool = False) -> bool:
        """Show ``text`` (cut to the terminal width); False when throttled or disabled."""
        if not self.enabled:
            return False
        now = self._clock()
        if not force and now - self._last_s < self._min_interval_s:
            return False
        self._last_s = now
        width = shutil.get_terminal_size((100, 24)).columns - 1
        line = text.replace("\n", " ")[: max(width, 10)]
        self._stream.write("\r" + line + _CLEAR_TO_EOL)
        self._stream.flush()
        self._shown = True
        return True

    def close(self) -> None:
        """End the line so that what follows starts on a fresh one."""
        if self.enabled and self._shown:
            self._stream.write("\n")
            self._stream.flush()
            self._shown = False

    def __enter__(self) -> StatusLine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_status(
    t_s: float,
    state: VehicleState | None = None,
    reference_eta: Sequence[float] | np.ndarray | None = None,
    *,
    dofs: Sequence[int] = (0, 1, 2, 3, 4, 5),
    link: Mapping[str, float | int] | None = None,
    extra: Mapping[str, float | int | str] | None = None,
) -> str:
    """One status line: run time, tracking errors on ``dofs`` (cm, deg), link counters, extras."""
    parts = [f"t={t_s:7.2f}s"]
    if state is not None and reference_eta is not None:
        err = np.asarray(state.eta, dtype=np.float64) - np.asarray(reference_eta, dtype=np.float64)
        for j in dofs:
            if j >= 3:
                e = (err[j] + math.pi) % (2 * math.pi) - math.pi
                parts.append(f"e{DOF_NAMES[j]}={math.degrees(e):+6.2f}deg")
            else:
                parts.append(f"e{DOF_NAMES[j]}={100 * err[j]:+6.1f}cm")
    elif state is not None:
        parts.append(f"z={state.eta[2]:.2f}m yaw={math.degrees(state.eta[5]):+.0f}deg")
    for key, value in (link or {}).items():
        parts.append(f"{key}={value}")
    for key, item in (extra or {}).items():
        parts.append(f"{key}={item:.3g}" if isinstance(item, float) else f"{key}={item}")
    return " ".join(parts)
