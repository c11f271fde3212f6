"""What every command of the project (oat-hil, oat-firmware, oat-gcs, oat-telemetry) does the same way.

``-v/--verbose`` (repeatable) and the log format on stderr; stdout stays for results
(JSON, tables) so a script can parse it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

__all__ = ["LOG_FORMAT", "MAX_BAUD", "add_verbose_argument", "baud_rate", "int_in", "setup_logging"]

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def add_verbose_argument(parser: argparse.ArgumentParser) -> None:
    """``-v`` for INFO, ``-vv`` for DEBUG (the default shows warnings and errors)."""
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")


def setup_logging(verbose: int) -> None:
    """Log to stderr at WARNING, INFO (-v) or DEBUG (-vv)."""
    logging.basicConfig(level=logging.WARNING - 10 * min(verbose, 2), format=LOG_FORMAT, stream=sys.stderr)


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type: an integer in ``lo..hi`` (argparse turns the refusal into a usage error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is not in {lo}..{hi}")
        return value

    return parse


#: the fastest line speed taken (pyserial accepts any positive integer on Linux; USB serial
#: adapters reach 3-12 Mbaud, a SiK radio's serial side 115200)
MAX_BAUD = 12_000_000
#: an argparse type: a serial line speed in baud, 1..MAX_BAUD (0 would hang the line up)
baud_rate = int_in(1, MAX_BAUD)
