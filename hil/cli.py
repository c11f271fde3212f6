"""``oat-hil``: the harness's command line, one module per subcommand.

Each subcommand module exposes ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``; it imports its heavy dependencies inside ``run`` so that
``oat-hil --help`` stays fast. Add a subcommand by adding one line to
``_SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from protocol.cli_support import add_verbose_argument, setup_logging
from protocol.errors import OatError

_SUBCOMMANDS: dict[str, str] = {
    # name: module
    "vlink": "hil.cmd_vlink",
    "regions": "hil.cmd_regions",
    "plant": "hil.cmd_plant",
    "sim": "hil.cmd_sim",
    "run": "hil.cmd_run",
    "paper": "hil.cmd_paper",
    "up": "hil.cmd_up",
}


def build_parser() -> argparse.ArgumentParser:
    """The ``oat-hil`` parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="oat-hil", description=__doc__.splitlines()[0])
    add_verbose_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in _SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oat-hil``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args._run(args))
    except OatError as err:
        print(f"oat-hil {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"oat-hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
