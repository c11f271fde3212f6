"""oat-gcs's command line: the options the issue and DESIGN name, and their older spellings."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.cli import build_parser
from groundstation.errors import GcsError
from groundstation.loop import GcsOptions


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


def test_command_retries_and_timeout_reach_the_options_and_nonsense_is_refused(tmp_path: Path) -> None:
    args = build_parser().parse_args(["--connect", "/dev/ttyUSB0", "--command-retries", "8",
                                      "--command-timeout", "0.5"])  # fmt: skip
    assert args.command_retries == 8 and args.command_timeout == 0.5
    defaults = build_parser().parse_args(["--connect", "/dev/ttyUSB0"])
    assert defaults.command_retries == GcsOptions(connect="x", run_dir=tmp_path).command_retries == 5
    with pytest.raises(GcsError, match=r"--command-retries must be in 1\.\.100, got 0"):
        GcsOptions(connect="x", run_dir=tmp_path, command_retries=0)


@pytest.mark.parametrize("baud", ["0", "-1", "7x", "99999999"])
def test_a_baud_rate_out_of_range_is_a_usage_error_in_both_serial_commands(
    baud: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from firmware_sim.cli import build_parser as firmware_parser

    for parser, argv in ((build_parser(), ["--connect", "/dev/ttyUSB0"]),
                         (firmware_parser(), ["--link", "/dev/ttyUSB0", "--can", "virtual:x"])):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([*argv, "--baud", baud])
        assert exc.value.code == 2
        assert "argument --baud" in capsys.readouterr().err
