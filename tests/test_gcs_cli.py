"""oat-gcs's command line: the options the issue and DESIGN name, and their older spellings."""

from __future__ import annotations

from pathlib import Path

from groundstation.cli import build_parser


def test_the_documented_spellings_parse() -> None:
    args = build_parser().parse_args(
        [
            "--connect",
            "/dev/ttyUSB0",
            "--vision",
            "udpin:127.0.0.1:14560",
            "--log-dir",
            "runs/x",
            "--no-signing",
        ]
    )
    assert args.connect == "/dev/ttyUSB0" and args.baud == 57600
    assert args.camera == "udpin:127.0.0.1:14560"
    assert args.run_dir == Path("runs/x")


def test_the_older_spellings_still_parse() -> None:
    args = build_parser().parse_args(
        ["--connect", "tcp:127.0.0.1:5760", "--camera", "udpin:1.2.3.4:1", "--run-dir", "d"]
    )
    assert args.camera == "udpin:1.2.3.4:1" and args.run_dir == Path("d")
