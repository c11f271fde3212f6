"""The board's parameter table: ranges, types, order, atomic persistence."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from firmware_sim.errors import ParamError, ParamFileError
from firmware_sim.params import PARAM_ID_MAX_LEN, ParamTable, default_param_specs
from protocol.vehicle import VehicleDescription


@pytest.fixture
def table(vehicle: VehicleDescription, tmp_path: Path) -> ParamTable:
    return ParamTable.open(default_param_specs(vehicle), tmp_path / "board.parm")


def test_defaults_come_from_the_vehicle_description(vehicle: VehicleDescription, table: ParamTable) -> None:
    assert table.get("MOT_PWM_MIN") == vehicle.esc.pwm_min_us
    assert table.get("MOT_PWM_MAX") == vehicle.esc.pwm_max_us
    for i, t in enumerate(vehicle.thrusters):
        p = f"SERVO{t.servo_channel + 1}_"
        assert table.get(p + "MIN") == vehicle.servo.pwm_min_us
        assert table.get(p + "MAX") == vehicle.servo.pwm_max_us
        assert table.get(p + "REVERSED") == float(vehicle.servo.reversed[i])
    assert table.get("FS_GCS_TIMEOUT") == 1.0  # DESIGN section 11


def test_names_fit_mavlink_and_indices_are_consistent(table: ParamTable) -> None:
    assert table.count == len(table.names) == len(set(table.names))
    for i, name in enumerate(table.names):
        assert len(name) <= PARAM_ID_MAX_LEN
        assert table.index(name) == i
        assert table.name_at(i) == name
    with pytest.raises(ParamError):
        table.name_at(table.count)


def test_out_of_range_and_bad_values_are_refused_and_keep_the_old_value(table: ParamTable) -> None:
    old = table.get("FS_GCS_TIMEOUT")
    for bad in (1000.0, -1.0, math.nan, math.inf):
        with pytest.raises(ParamError):
            table.set("FS_GCS_TIMEOUT", bad)
        assert table.get("FS_GCS_TIMEOUT") == old
    with pytest.raises(ParamError, match="not an integer"):
        table.set("SYSID_MYGCS", 3.5)
    with pytest.raises(ParamError, match="unknown"):
        table.set("NO_SUCH_PARAM", 1.0)


def test_cross_checks_keep_min_below_max(table: ParamTable) -> None:
    with pytest.raises(ParamError, match="TRIM"):
        table.set("SERVO5_MIN", 1600)  # above the 1500 trim
    assert table.get("SERVO5_MIN") == 500
    table.set("SERVO5_MIN", 1000)
    assert table.get("SERVO5_MIN") == 1000


def test_set_persists_atomically_and_reloads(vehicle: VehicleDescription, table: ParamTable) -> None:
    assert table.path is not None
    table.set("FS_GCS_TIMEOUT", 2.5)
    table.set("SR0_RC_CHAN", 10)
    leftovers = [p for p in table.path.parent.iterdir() if p.name.endswith(".tmp")]
    assert leftovers == []
    again = ParamTable.open(default_param_specs(vehicle), table.path)
    assert again.get("FS_GCS_TIMEOUT") == 2.5
    assert again.get("SR0_RC_CHAN") == 10
    assert again.load_warnings == []


def test_a_consistent_file_reloads_whatever_the_order_of_its_lines(
    vehicle: VehicleDescription, table: ParamTable
) -> None:
    """TRIM raised, then MIN raised above the old TRIM: valid, so it must survive a restart."""
    assert table.path is not None
    p = f"SERVO{vehicle.thrusters[0].servo_channel + 1}_"
    table.set(p + "TRIM", 2000)
    table.set(p + "MIN", 1800)  # MIN comes before TRIM in the file
    again = ParamTable.open(default_param_specs(vehicle), table.path)
    assert (again.get(p + "MIN"), again.get(p + "TRIM")) == (1800.0, 2000.0)
    assert again.load_warnings == []


def test_an_inconsistent_file_keeps_the_whole_group_and_warns(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    p = f"SERVO{vehicle.thrusters[0].servo_channel + 1}_"
    path = tmp_path / "p.parm"
    path.write_text(f"{p}MIN 1800\n{p}TRIM 1700\nFS_GCS_TIMEOUT 2\n")  # TRIM below MIN
    t = ParamTable.open(default_param_specs(vehicle), path)
    assert t.get(p + "MIN") == vehicle.servo.pwm_min_us
    mid_us = 0.5 * (vehicle.servo.pwm_min_us + vehicle.servo.pwm_max_us)
    assert t.get(p + "TRIM") == mid_us + vehicle.servo.trim_us[0]
    assert t.get("FS_GCS_TIMEOUT") == 2.0  # other groups load
    assert len(t.load_warnings) >= 1 and all(p in w for w in t.load_warnings)


def test_file_with_unknown_or_bad_entries_warns_and_a_broken_line_raises(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    path = tmp_path / "p.parm"
    path.write_text("# comment\nFS_GCS_TIMEOUT 3\nBOGUS 1\nMOT_PWM_MAX 99999\n")
    t = ParamTable.open(default_param_specs(vehicle), path)
    assert t.get("FS_GCS_TIMEOUT") == 3.0
    assert t.get("MOT_PWM_MAX") == vehicle.esc.pwm_max_us
    assert len(t.load_warnings) == 2
    path.write_text("FS_GCS_TIMEOUT three\n")
    with pytest.raises(ParamFileError, match=r"p.parm:1"):
        ParamTable.open(default_param_specs(vehicle), path)


def test_docs_list_every_parameter_in_index_order(vehicle: VehicleDescription) -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "firmware.md").read_text(encoding="utf-8")
    rows = [ln for ln in doc.splitlines() if ln.startswith("| ") and "| `" in ln and ln[2].isdigit()]
    documented = [row.split("`")[1] for row in rows]
    assert documented == [s.name for s in default_param_specs(vehicle)]
