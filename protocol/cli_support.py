"""What every command of the project (oat-hil, oat-firmware, oat-gcs, oat-telemetry) does the same way.

``-v/--verbose`` (repeatable) and the log format on stderr; stdout stays for results
(JSON, tables) so a script can parse it.
"""

from __future__ import annotations

import argparse
import logging
import sys

__all__ = ["LOG_FORMAT", "add_verbose_argument", "baud_rate", "setup_logging"]

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def add_verbose_argument(parser: argparse.ArgumentParser) -> None:
    """``-v`` for INFO, ``-vv`` for DEBUG (the default shows warnings and errors)."""
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")


def setup_logging(verbose: int) -> None:
    """Log to stderr at WARNING, INFO (-v) or DEBUG (-vv)."""
    logging.basicConfig(level=logging.WARNING - 10 * min(verbose, 2), format=LOG_FORMAT, stream=sys.stderr)


#: the fastest line speed taken (pyserial accepts any positive integer on Linux; USB serial
#: adapters reach 3-12 Mbaud, a SiK radio's serial side 115200)
MAX_BAUD = 12_000_000


def baud_rate(text: str) -> int:
    """An argparse type: a serial line speed, an integer in 1..MAX_BAUD (0 would hang the line up)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of baud") from None
    if not 1 <= value <= MAX_BAUD:
        raise argparse.ArgumentTypeError(f"{text!r} must be in 1..{MAX_BAUD} baud")
    return value
