"""Bad input to ``oat-hil`` subcommands: a one-line error and exit code 2, never a traceback."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.cli_types import output_dir
from protocol.errors import OatError


def _usage_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[object, str]:
    """(exit code, last stderr line) of an ``oat-hil`` call that argparse refuses; never a traceback."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    return (exc.value.code if "Traceback" not in err else "traceback"), err.strip().splitlines()[-1]


@pytest.fixture
def blocked(tmp_path: Path) -> Path:
    """A path whose parent is a regular file: no directory can be made there."""
    f = tmp_path / "file"
    f.write_text("x")
    return f / "out"


def test_plot_directory_that_cannot_be_made_fails_before_the_run(
    blocked: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, last = _usage_error(["regions", "--plot", str(blocked)], capsys)
    assert code == 2 and "argument --plot: cannot create directory" in last, last
    code, last = _usage_error(["sim", "--duration", "0.01", "--plot", str(blocked)], capsys)
    assert code == 2 and "argument --plot: cannot create" in last, last


@pytest.mark.parametrize("value", ["nan", "inf", "-5", "91", "abc"])
def test_aurora_tilt_must_be_finite_and_in_range(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, last = _usage_error(["regions", "--aurora-tilt-deg", value], capsys)
    assert code == 2 and "argument --aurora-tilt-deg" in last, last


def test_aurora_tilt_in_range_still_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["regions", "--aurora-tilt-deg", "30", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["aurora_like"]["tilt_deg"] == 30.0


def test_output_dir_is_checked_but_made_by_the_writer(tmp_path: Path) -> None:
    assert output_dir(str(tmp_path / "new" / "dir")) == tmp_path / "new" / "dir"
    assert not (tmp_path / "new").exists()  # made when something is written there, not at parsing
    (tmp_path / "f").write_text("x")
    with pytest.raises(argparse.ArgumentTypeError, match="it is a file"):
        output_dir(str(tmp_path / "f"))


def test_paper_refused_for_its_controllers_leaves_no_output_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--controllers", "lqr", "--no-progress"]) == 2
    assert "--controllers: unknown lqr" in capsys.readouterr().err
    assert not out.exists()


def test_sim_makes_its_plot_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "a" / "b"
    assert main(["sim", "--duration", "0.05", "--plot", str(out)]) == 0
    assert any(out.glob("*.png"))


def test_sim_current_must_be_finite(capsys: pytest.CaptureFixture[str]) -> None:
    code, last = _usage_error(["sim", "--duration", "0.01", "--current", "0", "nan", "0"], capsys)
    assert code == 2 and "argument --current" in last, last


def test_vlink_paths_file_that_cannot_be_written(blocked: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["vlink", "--paths-file", str(blocked / "paths.json")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("oat-hil vlink: error: cannot write --paths-file"), err


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--duration", "-1"),
        ("--duration", "0"),
        ("--duration", "nan"),
        ("--seed", "-5"),
        ("--model-error", "nan"),
        ("--model-error", "-100"),  # a zero, singular model: OSQP/LinAlgError before
    ],
)
def test_run_refuses_bad_values_before_the_run(
    option: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, last = _usage_error(["run", "sine", "--no-progress", option, value], capsys)
    assert code == 2 and f"argument {option}" in last, last


def test_run_refuses_an_output_directory_that_cannot_be_made(
    blocked: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, last = _usage_error(["run", "sine", "--no-progress", "--plot", str(blocked)], capsys)
    assert code == 2 and "argument --plot" in last, last


@pytest.mark.parametrize(("option", "value"), [("--duration", "-1"), ("--seed", "-1")])
def test_paper_refuses_bad_values_before_the_runs(
    tmp_path: Path, option: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["paper", "--out", str(tmp_path / "p"), "--controllers", "pid", "--no-progress", option, value]
    code, last = _usage_error(argv, capsys)
    assert code == 2 and f"argument {option}" in last, last


def test_paper_refuses_an_output_directory_that_cannot_be_made(
    blocked: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, last = _usage_error(["paper", "--out", str(blocked), "--controllers", "pid"], capsys)
    assert code == 2 and "argument --out" in last, last


def test_up_passes_gcs_args_through_to_oat_gcs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # an argument oat-gcs refuses: the launcher reports oat-gcs's own usage error (so it got there)
    code = main(["up", "--duration", "2", "--no-plot", "--log-dir", str(tmp_path / "run"),
                 "--gcs-arg=--no-such-option"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2, err
    assert "unrecognized arguments: --no-such-option" in err and "Traceback" not in err, err


def test_up_passes_plant_args_through_to_the_plant(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["up", "--lockstep", "--no-pacing", "--baud", "115200", "--duration", "1", "--no-plot",
                 "--json", "--plant-arg=--no-speculation", "--log-dir", str(tmp_path / "run")])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads(out)["plant"]["speculation"] == {"speculated": 0, "kept": 0, "undone": 0}


def test_up_cpu_pinning_flag_reaches_the_run_and_refuses_a_bad_mode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``oat-hil up --cpu-pinning off`` in lockstep: the summary says what was asked and that nothing
    was pinned; an unknown mode is argparse's usage error, before anything starts."""
    code = main(["up", "--lockstep", "--no-pacing", "--baud", "115200", "--duration", "1", "--no-plot",
                 "--json", "--cpu-pinning", "off", "--log-dir", str(tmp_path / "run")])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    summary = json.loads(out)
    assert summary["cpu_pinning_mode"] == "off" and summary["cpu_pinning"] is None
    # the plant computed steps ahead between control ticks (the summary carries its counts)
    spec = summary["plant"]["speculation"]
    assert spec["kept"] > 0 and spec["speculated"] == spec["kept"] + spec["undone"], spec
    code, last = _usage_error(["up", "--cpu-pinning", "on", "--log-dir", str(tmp_path / "other")], capsys)
    assert code == 2 and "argument --cpu-pinning: invalid choice: 'on'" in last, last
    assert not (tmp_path / "other").exists()


@pytest.mark.parametrize("used", ["summary.json", "truth.jsonl", "gcs/run.jsonl", "gcs/telemetry.tlog"])
def test_up_refuses_a_log_dir_that_holds_a_run(
    used: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Before, the plant and board overwrote their files, oat-gcs refused its used directory, and the
    # summary was read from the old run's files (and overwrote its summary): nothing may be touched.
    old = tmp_path / "run" / used
    old.parent.mkdir(parents=True)
    old.write_text("the old run\n")
    code = main(["up", "--duration", "2", "--no-plot", "--log-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"already holds a run ({used})" in err and "--log-dir" in err and "Traceback" not in err, err
    assert old.read_text() == "the old run\n"
    assert sorted(p.relative_to(tmp_path / "run").as_posix() for p in (tmp_path / "run").rglob("*")
                  if p.is_file()) == [used]  # fmt: skip


@pytest.mark.parametrize("mission", ["no-such-mission", "bad.toml"])
def test_up_refuses_a_bad_mission_before_starting_anything(
    mission: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = Path(__file__).parents[1] / "protocol" / "data" / "missions" / "depth-orientation.toml"
    six_zeros = "nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]"
    (tmp_path / "bad.toml").write_text(good.read_text().replace(six_zeros, "nu = [0.0]"))
    run_dir = tmp_path / "run"
    code = main(["up", "--mission", str(tmp_path / mission) if mission.endswith(".toml") else mission,
                 "--no-plot", "--log-dir", str(run_dir)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("oat-hil up: error: ") and mission in last, last
    assert "not a built-in mission" in last if mission == "no-such-mission" else "initial.nu" in last, last
    assert not run_dir.exists()  # nothing started, nothing written


@pytest.mark.parametrize("below", [False, True])
def test_up_refuses_a_log_dir_that_is_or_is_below_a_file(
    below: bool, blocked: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log_dir = blocked if below else blocked.parent  # (blocked: a path below a regular file)
    code = main(["up", "--duration", "2", "--no-plot", "--log-dir", str(log_dir)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.endswith("and is not a directory; choose another --log-dir"), err
    assert ("is below" in last) == below, last


@pytest.mark.parametrize("value", ["nan", "inf", "0", "-1"])
def test_plant_duration_must_be_finite_and_positive(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, last = _usage_error(["plant", "--can", "virtual:p", "--duration", value], capsys)
    assert code == 2 and "argument --duration" in last, last


def test_plant_truth_log_that_cannot_be_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for bad in (tmp_path, tmp_path / "missing" / "truth.jsonl"):
        assert main(["plant", "--can", f"virtual:p-{bad.name}", "--duration", "0.1", "--log", str(bad)]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err, err
        assert f"--log {bad}: cannot write the truth log" in err.strip().splitlines()[-1], err


@pytest.mark.parametrize("command", ["run", "paper"])
def test_a_run_shorter_than_one_control_period_is_refused(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paper = ["paper", "--out", str(tmp_path / "p"), "--controllers", "pid"]
    argv = ["run", "sine"] if command == "run" else paper
    assert main([*argv, "--no-progress", "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "shorter than one control period (0.05 s at 20 Hz)" in err, err


@pytest.mark.parametrize("command", ["vlink", "up"])
@pytest.mark.parametrize(
    ("option", "value", "reason"),
    [
        ("--latency-ms", "-5", ">= 0"),
        ("--jitter-ms", "inf", ">= 0"),
        ("--loss", "1.5", "in [0, 1]"),
        ("--ber", "nan", "in [0, 1]"),
    ],
)
def test_radio_impairments_out_of_range_name_the_option(
    command: str, option: str, value: str, reason: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, last = _usage_error([command, option, value], capsys)
    assert code == 2 and last.endswith(f"argument {option}: '{value}' must be a finite number {reason}"), last


def test_paper_refuses_a_controller_given_twice(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["paper", "--out", str(tmp_path / "p"), "--controllers", "pid,mpc,pid", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().endswith("--controllers: pid given twice")


def test_impairments_apply_the_way_asked_and_the_pacing_both_ways(tmp_path: Path) -> None:
    from hil.launcher import UpConfig
    from hil.vlink import Impairments

    kw = {"log_dir": tmp_path, "loss": 0.05, "loss_block_bytes": 64, "latency_s": 0.03, "ber": 1e-5}
    full = UpConfig(**kw).radio_impairments()
    paced = Impairments(baud=57600)
    assert UpConfig(**kw).radio_directions() == (full, full)
    assert UpConfig(**kw, impaired_direction="uplink").radio_directions() == (full, paced)
    assert UpConfig(**kw, impaired_direction="downlink").radio_directions() == (paced, full)
    with pytest.raises(OatError, match="--impair must be one of both, uplink, downlink"):
        UpConfig(**kw, impaired_direction="sideways")


def test_up_impair_choices_are_the_launcher_directions() -> None:
    import argparse

    from hil.cmd_up import add_arguments
    from hil.launcher import IMPAIRED_DIRECTIONS

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    action = next(a for a in parser._actions if a.dest == "impair")
    assert tuple(action.choices) == IMPAIRED_DIRECTIONS  # the CLI's literal list (a light import)
