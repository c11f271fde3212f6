"""Link budget: default streams + 20 Hz setpoints, signed, stay under 70 % of 57600 baud.

Computed with protocol.budget (largest frame sizes) from the board's own default
rates, and measured on the wire of an in-process signed board over 10 simulated s.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import can

from firmware_sim.board import Board
from firmware_sim.harness import SensorFeeder
from firmware_sim.params import ParamTable, default_param_specs
from firmware_sim.telemetry import stream_rates_from_params
from groundstation.loop import GCS_BEATS_PER_TIMEOUT
from protocol.budget import link_budget
from protocol.canbus import CanNode
from protocol.links import MemoryLink
from protocol.mavlink_codec import MavCodec, mavlink
from protocol.signing import SigningConfig
from protocol.vehicle import VehicleDescription

BAUD = 57600  # DESIGN section 5: SiK-style radio default
LIMIT = 0.70  # DESIGN section 5
SETPOINT_RATE_HZ = 20.0  # the GCS control loop (DESIGN section 4 / issue text)
# oat-gcs heartbeats GCS_BEATS_PER_TIMEOUT times per FS_GCS_TIMEOUT: 8 Hz at the 1 s default.
GCS_HEARTBEAT_HZ = GCS_BEATS_PER_TIMEOUT / 1.0
KEY = bytes(range(32))
_n = itertools.count()


def budget_streams(params: ParamTable) -> dict[str, float]:
    """Both directions: the board's default streams, the GCS's heartbeat and setpoints.

    STATUSTEXT at 1 Hz is an allowance for sporadic traffic (acks, texts), not a stream.
    """
    rates = stream_rates_from_params(params.as_dict())
    rates["HEARTBEAT"] += GCS_HEARTBEAT_HZ  # the GCS's own heartbeat
    rates["OAT_VECTOR_SETPOINT"] = SETPOINT_RATE_HZ
    rates["STATUSTEXT"] = 1.0
    return rates


def test_computed_budget_is_under_70_percent(vehicle: VehicleDescription) -> None:
    params = ParamTable(default_param_specs(vehicle))
    b = link_budget(budget_streams(params), BAUD, signed=True)
    print(f"link budget: {b.bytes_per_s:.0f} B/s = {100 * b.fraction:.1f} % of {BAUD} baud (signed)")
    assert b.fraction < LIMIT
    unsigned = link_budget(budget_streams(params), BAUD, signed=False)
    assert unsigned.fraction < b.fraction  # the signature is counted


def test_measured_wire_use_matches_the_budget(vehicle: VehicleDescription, tmp_path: Path) -> None:
    board_end, gcs_end = MemoryLink.pair(f"budget-{next(_n)}")
    channel = f"budget-{next(_n)}"
    board_bus, plant_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        params = ParamTable(default_param_specs(vehicle))
        board = Board(vehicle, params, board_end, CanNode(board_bus, vehicle.can_node_ids["board"]),
                      signing=SigningConfig(KEY))
        gcs = MavCodec(255, 190, SigningConfig(KEY))
        sensors = SensorFeeder(plant_bus, vehicle)
        up = down = 0
        duration_s = 10.0
        for k in range(int(duration_s * 100)):
            t = k * 0.01
            sensors.publish()
            if k % round(100 / GCS_HEARTBEAT_HZ) == 0:
                data = gcs.encode(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
                gcs_end.send(data)
                up += len(data)
            if k % round(100 / SETPOINT_RATE_HZ) == 0:
                data = gcs.encode(mavlink.MAVLink_oat_vector_setpoint_message(
                    board.sysid, 1, k, k, [1.0, -2.0, 3.0, -4.0], [0.1, 0.2, -0.3, 1.4], 0))
                gcs_end.send(data)
                up += len(data)
            board.tick(t)
            while chunk := gcs_end.recv(0.0):
                down += len(chunk)
                gcs.decode(chunk)
        assert board.stats.setpoints_accepted == duration_s * SETPOINT_RATE_HZ
        measured = (up + down) / duration_s / (BAUD / 10)
        computed = link_budget(budget_streams(params), BAUD).fraction
        print(f"measured {100 * measured:.1f} % of {BAUD} baud, computed bound {100 * computed:.1f} %")
        assert measured < LIMIT
        assert measured <= computed  # the budget uses the largest frames; MAVLink 2 truncates zeros
        assert measured > 0.7 * computed  # ... but not by much: the budget is not padded
    finally:
        board_bus.shutdown()
        plant_bus.shutdown()
        board_end.close()
        gcs_end.close()
