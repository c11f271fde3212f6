"""``oat-hil paper``: the paper's simulation tables and figures, beside its numbers."""

from __future__ import annotations

import argparse
import json
import sys

from hil.cli_types import int_at_least, output_dir, positive_float

HELP = "run the paper's experiments offline and write DIR/report.md with tables, figures and its numbers"


def _out(text: str) -> None:
    # A CLI module's output: sys.stdout directly (ruff's T20 exemption covers only cli.py).
    sys.stdout.write(text + "\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``oat-hil paper``."""
    parser.add_argument("--out", type=output_dir, required=True, metavar="DIR", help="output directory")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the disturbance phases")
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="override every scenario's duration (for a quick look; the paper's are 40 s)",
    )
    parser.add_argument(
        "--controllers",
        default="ffampc,mpc,pid",
        help="comma-separated subset of ffampc,mpc,pid (default: all three)",
    )
    parser.add_argument(
        "--no-sweep", action="store_true", help="skip the disturbance sweep (3 periods x 3 sizes x 3 seeds)"
    )
    parser.add_argument(
        "--no-calibration",
        action="store_true",
        help="skip the disturbance calibrated on the paper's MPC x4.8 (about half of the run's time)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary (results.json) on stdout")
    parser.add_argument("--no-progress", action="store_true", help="no progress line even on a terminal")


def run(args: argparse.Namespace) -> int:
    """Run every scenario, write the report."""
    from hil.paper import run_paper, summarize, write_report
    from hil.runner import CONTROLLERS

    ctrls = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    bad = [c for c in ctrls if c not in CONTROLLERS]
    if bad or not ctrls:
        sys.stderr.write(f"oat-hil paper: error: --controllers: unknown {', '.join(bad) or '(none)'}\n")
        return 2
    twice = sorted({c for c in ctrls if ctrls.count(c) > 1})
    if twice:  # (one column and one legend entry per controller in the report)
        sys.stderr.write(f"oat-hil paper: error: --controllers: {', '.join(twice)} given twice\n")
        return 2
    progress = None
    if not args.no_progress and sys.stderr.isatty():

        last = [("", -1)]  # the (label, 5 % step) drawn last

        def progress(label: str, fraction: float) -> None:
            # a line per label, redrawn at every 5 % (a stage with few steps, the sweep's nine
            # cells, shows each); the last one ends the line
            step = int(fraction * 20)
            if last[0] == (label, step) and fraction < 1.0:
                return
            last[0] = (label, step)
            sys.stderr.write(f"\r{label:<32} {100 * fraction:5.1f} %")
            if fraction >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()

    runs = run_paper(seed=args.seed, duration_s=args.duration, controllers=ctrls, progress=progress,
                     sweep=not args.no_sweep, calibrate=not args.no_calibration)  # fmt: skip
    report = write_report(runs, args.out)
    if args.json:
        _out(json.dumps(json.loads((args.out / "results.json").read_text(encoding="utf-8")), indent=2))
    else:
        s = summarize(runs)
        for ch in s["checks"]:
            _out(f"{'PASS' if ch['pass'] else 'FALLS SHORT'}: {ch['claim']}")
        _out(f"report: {report}")
    return 0
