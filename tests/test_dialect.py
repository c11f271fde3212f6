"""The project dialect: the XML is the single source and the generated module agrees with it."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pymavlink
import pytest
from pymavlink.generator import mavgen

import protocol
from protocol.generated import oat

DIALECT_DIR = Path(protocol.__file__).parent / "dialect"
GENERATED = Path(protocol.__file__).parent / "generated" / "oat.py"
PYMAVLINK_V20 = Path(pymavlink.__file__).parent / "dialects" / "v20"


def _message_ids(xml_path: Path) -> dict[int, str]:
    root = ET.parse(xml_path).getroot()
    return {int(m.get("id", "-1")): m.get("name", "") for m in root.iter("message")}


def test_generated_module_matches_xml(tmp_path: Path) -> None:
    """Regenerating from protocol/dialect/oat.xml reproduces the committed module byte for byte."""
    out = tmp_path / "oat.py"
    opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3")
    assert mavgen.mavgen(opts, [str(DIALECT_DIR / "oat.xml")])
    assert out.read_text() == GENERATED.read_text(), (
        "protocol/generated/oat.py is stale: regenerate it (docs/protocol.md)"
    )


def test_included_definitions_are_the_installed_pymavlink_copies() -> None:
    for name in ("common.xml", "standard.xml", "minimal.xml"):
        ours = (DIALECT_DIR / name).read_bytes()
        theirs = (PYMAVLINK_V20 / name).read_bytes()
        assert ours == theirs, f"protocol/dialect/{name} differs from pymavlink's; recopy and regenerate"


def test_setpoint_definition() -> None:
    root = ET.parse(DIALECT_DIR / "oat.xml").getroot()
    assert [i.text for i in root.iter("include")] == ["common.xml"]
    (msg,) = [m for m in root.iter("message") if m.get("name") == "OAT_VECTOR_SETPOINT"]
    fields = {f.get("name"): f.get("type") for f in msg.iter("field")}
    assert fields == {
        "target_system": "uint8_t",
        "target_component": "uint8_t",
        "time_usec": "uint64_t",
        "seq": "uint32_t",
        "force_n": "float[4]",
        "angle_rad": "float[4]",
        "flags": "uint8_t",
    }
    assert oat.MAVLINK_MSG_ID_OAT_VECTOR_SETPOINT == int(msg.get("id", "-1"))
    cls = oat.mavlink_map[oat.MAVLINK_MSG_ID_OAT_VECTOR_SETPOINT]
    assert cls.unpacker.size == 8 + 4 + 16 + 16 + 3


def test_dialect_ids_clash_with_no_pymavlink_dialect() -> None:
    ours = {i: n for i, n in _message_ids(DIALECT_DIR / "oat.xml").items()}
    assert ours, "the dialect defines no message"
    for i in ours:
        assert i > 255, "ids 0..255 are the MAVLink 1 space"
        assert not 300 <= i <= 10000, "common.xml range"
        assert not 11000 <= i <= 11999, "ardupilotmega range"
    xmls = sorted(PYMAVLINK_V20.glob("*.xml"))
    assert len(xmls) > 10
    for path in xmls:
        clash = set(ours) & set(_message_ids(path))
        assert not clash, f"message ids {clash} also used by {path.name}"


@pytest.mark.parametrize("name", ["HEARTBEAT", "COMMAND_LONG", "SERVO_OUTPUT_RAW", "TIMESYNC", "PARAM_SET"])
def test_generated_module_includes_common(name: str) -> None:
    assert name in {cls.msgname for cls in oat.mavlink_map.values()}
    assert oat.WIRE_PROTOCOL_VERSION == "2.0"
