"""Argument types shared by the ``oat-hil`` subcommands: bad values end in argparse's one-line error.

argparse turns an :class:`argparse.ArgumentTypeError` raised here into
``oat-hil CMD: error: argument --X: reason`` and exit code 2, before any work starts.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

__all__ = ["finite_float", "int_at_least", "nearest_existing", "output_dir", "positive_float"]


def nearest_existing(path: Path) -> Path | None:
    """``path`` itself or the nearest of its parents that exists (None: not even the root)."""
    return next((d for d in (path, *path.parents) if d.exists()), None)


def output_dir(text: str) -> Path:
    """An output directory that can be made: checked now, so a bad path fails before the run, not after.

    Not created here (the writers make it): a command refused for another option (``oat-hil paper
    --controllers``, checked after parsing) leaves no empty directory behind.
    """
    path = Path(text)
    d = nearest_existing(path)
    if d is not None:
        if not d.is_dir():
            why = "it is a file" if d == path else f"{d} is a file"
            raise argparse.ArgumentTypeError(f"cannot create directory {text!r}: {why}")
        if not os.access(d, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"cannot create directory {text!r}: {d} is not writable")
    return path


def finite_float(lo: float = -math.inf, hi: float = math.inf) -> Callable[[str], float]:
    """A float type accepting finite values in ``[lo, hi]`` only."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            if math.isinf(lo) and math.isinf(hi):
                where = ""
            elif math.isinf(hi):
                where = f" >= {lo:g}"
            elif math.isinf(lo):
                where = f" <= {hi:g}"
            else:
                where = f" in [{lo:g}, {hi:g}]"
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number{where}")
        return value

    return parse


def positive_float(text: str) -> float:
    """A finite float > 0 (durations, rates)."""
    value = finite_float()(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def int_at_least(lo: int) -> Callable[[str], int]:
    """An integer type accepting values >= ``lo`` only (e.g. numpy seeds must be >= 0)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value} must be >= {lo}")
        return value

    return parse


#: a delay in ms (the radio's latency and jitter): finite, >= 0
milliseconds = finite_float(0.0)
#: a probability (the radio's loss and bit error rate): finite, in [0, 1]
probability = finite_float(0.0, 1.0)
