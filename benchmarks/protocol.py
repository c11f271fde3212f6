"""Protocol speed: our codec layer against bare pymavlink, DroneCAN frame rates, the board tick.

``python -m benchmarks.protocol --json``. Every ratio is measured against a baseline
run in the same process and interleaved with it (A B A B ...), best thread-CPU time of
``--repeat`` short rounds each (the machine is shared; expect noise):

- MAVLink encode / decode / sign / verify: :class:`protocol.mavlink_codec.MavCodec`
  against the generated ``MAVLink`` class used bare (``send`` to a file object,
  ``parse_buffer``). Target: ours costs at most 20 % more (``cost_ratio <= 1.2``).
- DroneCAN: transfers and frames per second of :func:`protocol.canbus.encode_frames` /
  :func:`~protocol.canbus.decode_frames` (struct fast path for the 50-100 Hz types),
  against ``dronecan``'s own DSDL serialisation of the same message in the same run,
  and through :class:`~protocol.canbus.CanNode` on a python-can virtual bus.
- Firmware tick (hook :func:`firmware_tick`): median and p99 of
  ``firmware_sim.board.Board.tick`` at 100 Hz with sensor samples on the bus and
  20 Hz signed setpoints, when ``firmware_sim`` provides the board. Target <= 1 ms.
  Wall-clock figures include preemption by other processes; the ``cpu_*`` figures
  (thread CPU time) are the tick's own work.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import dronecan

from protocol.budget import link_budget
from protocol.canbus import (
    ActuatorCommand,
    CanMessage,
    CanNode,
    MagneticField,
    NodeStatus,
    RawImu,
    StaticPressure,
    StaticTemperature,
    decode_frames,
    encode_frames,
    open_bus,
)
from protocol.mavlink_codec import MavCodec, Message, VectorSetpoint, mavlink
from protocol.signing import SigningConfig, signing_timestamp
from protocol.vehicle import load_vehicle

KEY = bytes(range(32))
COST_TARGET = 1.2  # issue 4: our layer costs at most 20 % more than bare pymavlink
TICK_TARGET_US = 1000.0  # issue 4: firmware tick <= 1 ms at 100 Hz


class _NullFile:
    def write(self, data: bytes) -> None:
        pass


def _messages() -> list[Message]:
    return [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        VectorSetpoint(123_456_789, 7, (1.5, -2.0, 3.25, -4.0), (0.5, -0.25, 1.0, -1.5), 1, 1).to_message(),
        mavlink.MAVLink_scaled_imu_message(1234, 10, -20, -1000, 5, -6, 7, 200, 0, 450, 31),
        mavlink.MAVLink_servo_output_raw_message(1234, 0, 1500, 1600, 1400, 1700, 1500, 1200, 1800, 1500),
    ]


# Thread CPU time, best of many short rounds: on a shared 2-core machine the wall clock
# of a long round mostly measures who else was running.
_clock = time.thread_time


def _pair(a: Callable[[], None], b: Callable[[], None], repeat: int) -> tuple[float, float]:
    """Best time of ``a`` and of ``b``, run interleaved (A B A B ...)."""
    ta = tb = float("inf")
    for _ in range(repeat):
        t0 = _clock()
        a()
        ta = min(ta, _clock() - t0)
        t0 = _clock()
        b()
        tb = min(tb, _clock() - t0)
    return ta, tb


def _figure(n: int, t_bare: float, t_ours: float) -> dict[str, float]:
    return {
        "bare_msgs_per_s": round(n / t_bare),
        "ours_msgs_per_s": round(n / t_ours),
        "cost_ratio": round(t_ours / t_bare, 3),
    }


def bench_mavlink(n: int, repeat: int) -> dict[str, Any]:
    """Encode, decode, sign and verify: MavCodec against the bare generated class."""
    msgs = _messages()
    batch = [msgs[i % len(msgs)] for i in range(n)]
    out: dict[str, Any] = {}

    bare = mavlink.MAVLink(_NullFile(), 1, 1)
    ours = MavCodec(1, 1)

    def enc_bare() -> None:
        for m in batch:
            bare.send(m)

    def enc_ours() -> None:
        for m in batch:
            ours.encode(m)

    out["encode"] = _figure(n, *_pair(enc_bare, enc_ours, repeat))

    stream = b"".join(MavCodec(2, 1).encode(m) for m in batch)
    chunks = [stream[i : i + 256] for i in range(0, len(stream), 256)]  # serial-read sized

    def dec_bare() -> None:
        rx = mavlink.MAVLink(_NullFile(), 1, 1)
        for c in chunks:
            rx.parse_buffer(c)

    def dec_ours() -> None:
        rx = MavCodec(1, 1)
        for c in chunks:
            rx.decode(c)

    out["decode"] = _figure(n, *_pair(dec_bare, dec_ours, repeat))

    signed_bare = mavlink.MAVLink(_NullFile(), 1, 1)
    signed_bare.signing.secret_key = KEY
    signed_bare.signing.sign_outgoing = True
    signed_bare.signing.timestamp = signing_timestamp()
    signed_ours = MavCodec(1, 1, SigningConfig(KEY))

    def sign_bare() -> None:
        for m in batch:
            signed_bare.send(m)

    def sign_ours() -> None:
        for m in batch:
            signed_ours.encode(m)

    out["sign"] = _figure(n, *_pair(sign_bare, sign_ours, repeat))

    signed_stream = b"".join(MavCodec(2, 1, SigningConfig(KEY)).encode(m) for m in batch)
    signed_chunks = [signed_stream[i : i + 256] for i in range(0, len(signed_stream), 256)]

    def verify_bare() -> None:
        rx = mavlink.MAVLink(_NullFile(), 1, 1)
        rx.signing.secret_key = KEY
        rx.signing.timestamp = signing_timestamp()
        for c in signed_chunks:
            rx.parse_buffer(c)

    def verify_ours() -> None:
        rx = MavCodec(1, 1, SigningConfig(KEY))
        for c in signed_chunks:
            rx.decode(c)

    out["verify"] = _figure(n, *_pair(verify_bare, verify_ours, repeat))
    out["within_target"] = all(
        out[k]["cost_ratio"] <= COST_TARGET for k in ("encode", "decode", "sign", "verify")
    )
    out["messages"] = n
    return out


def _rate(fn: Callable[[], None], n: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = _clock()
        fn()
        best = min(best, _clock() - t0)
    return n / best


def bench_dronecan(n: int, repeat: int) -> dict[str, Any]:
    """Transfers and frames per second through dronecan DSDL, and CanNode over a virtual bus."""
    vehicle = load_vehicle()
    cases: dict[str, CanMessage] = {
        "ArrayCommand_8ch": ActuatorCommand.for_thrusters(vehicle, [1600.0] * 4, [1500.0] * 4),
        "RawIMU": RawImu(10_000, (0.01, -0.02, 0.03), (0.1, 0.2, 9.81), 0.01),
        "StaticPressure": StaticPressure(111_325.0),
        "NodeStatus": NodeStatus(3600),  # bit fields: a struct fast path too since issue 4's last stop
    }
    out: dict[str, Any] = {}
    for name, msg in cases.items():
        frames = encode_frames(msg, 10, 0)

        def enc(msg: Any = msg) -> None:
            for i in range(n):
                encode_frames(msg, 10, i)

        def dec(frames: Any = frames) -> None:
            for _ in range(n):
                decode_frames(frames)

        def enc_dsdl(msg: Any = msg) -> None:
            for i in range(n):
                dronecan.transport.Transfer(
                    transfer_id=i % 32,
                    source_node_id=10,
                    payload=msg.to_dsdl(),
                    transfer_priority=msg.PRIORITY,
                ).to_frames()

        dframes = [dronecan.transport.Frame(f.arbitration_id, f.data) for f in frames]

        def dec_dsdl(msg: Any = msg, dframes: Any = dframes) -> None:
            for _ in range(n):
                t = dronecan.transport.Transfer()
                t.from_frames(dframes)
                type(msg).from_dsdl(t.payload)

        enc_rate = _rate(enc, n, repeat)
        dec_rate = _rate(dec, n, repeat)
        enc_ref = _rate(enc_dsdl, n, max(1, repeat // 2))
        dec_ref = _rate(dec_dsdl, n, max(1, repeat // 2))
        out[name] = {
            "frames_per_transfer": len(frames),
            "encode_transfers_per_s": round(enc_rate),
            "encode_frames_per_s": round(enc_rate * len(frames)),
            "decode_transfers_per_s": round(dec_rate),
            "decode_frames_per_s": round(dec_rate * len(frames)),
            "dronecan_dsdl_encode_transfers_per_s": round(enc_ref),
            "dronecan_dsdl_decode_transfers_per_s": round(dec_ref),
            "speedup_vs_dronecan_dsdl": [round(enc_rate / enc_ref, 1), round(dec_rate / dec_ref, 1)],
        }

    channel = f"bench-{uuid.uuid4().hex[:8]}"
    tx_bus, rx_bus = open_bus(f"virtual:{channel}"), open_bus(f"virtual:{channel}")
    try:
        tx, rx = CanNode(tx_bus, 30), CanNode(rx_bus, 10)
        imu = cases["RawIMU"]
        m = max(1, n // 4)

        def node_round_trip() -> None:
            for _ in range(m):
                tx.send(imu)
                rx.recv(1.0)

        rt = _rate(node_round_trip, m, repeat)
        out["CanNode_RawIMU_send_recv_per_s"] = round(rt)
        out["CanNode_dropped"] = rx.stats.dropped
    finally:
        tx_bus.shutdown()
        rx_bus.shutdown()
    return out


def firmware_tick(n_ticks: int = 500, bus_kind: str = "virtual") -> dict[str, Any]:
    """Hook: ``firmware_sim.board.Board.tick`` time at 100 Hz, when firmware_sim provides it.

    The board runs in-process on a MemoryLink (GCS side: signed heartbeats at 1 Hz and
    setpoints at 20 Hz) and a CAN bus (IMU, pressure, temperature, magnetometer samples
    every tick); only ``tick`` is timed. ``bus_kind`` "virtual": python-can's virtual bus;
    "serial": python-can's serial interface over a pty pair relayed by :mod:`hil.vlink`
    (unpaced), what the split system uses; the tick starts once the samples have arrived.
    """
    try:
        from firmware_sim.board import LOOP_RATE_HZ, Board
        from firmware_sim.params import ParamTable, default_param_specs
    except ImportError as err:
        return {"available": False, "reason": f"firmware_sim not importable: {err}"}
    from protocol.links import MemoryLink

    vehicle = load_vehicle()
    channel = f"bench-fw-{uuid.uuid4().hex[:8]}"
    modem: Any = None
    if bus_kind == "serial":
        from hil.vlink import Impairments, VirtualNullModem

        modem = VirtualNullModem(Impairments(baud=0)).start()
        buses = [open_bus(f"serial:{modem.path_a}"), open_bus(f"serial:{modem.path_b}")]
    else:
        # Two bus instances: the board's and one for every peer (sensors and actuators), as on
        # one wire; python-can's virtual bus deep-copies each frame to every other instance.
        buses = [open_bus(f"virtual:{channel}") for _ in range(2)]
    board_end, gcs_end = MemoryLink.pair("bench-fw")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            key = SigningConfig(KEY)
            params = ParamTable(default_param_specs(vehicle))
            ids = vehicle.can_node_ids
            board = Board(
                vehicle, params, board_end, CanNode(buses[0], ids["board"]),
                signing=SigningConfig(KEY, state_path=Path(tmp) / "board.json"),
            )  # fmt: skip
            imu, baro, mag = (
                CanNode(buses[1], ids["imu"]),
                CanNode(buses[1], ids["baro"]),
                CanNode(buses[1], ids["mag"]),
            )
            actuator = CanNode(buses[1], ids["actuator"])
            gcs = MavCodec(255, mavlink.MAV_COMP_ID_MISSIONPLANNER, key)
            dt = 1.0 / LOOP_RATE_HZ
            hb = mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3
            )
            arm = mavlink.MAVLink_command_long_message(
                board.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
            times_us: list[float] = []
            cpu_us: list[float] = []  # thread CPU time: the tick's own work, without preemption
            warmup = 50
            seq = 0
            for k in range(n_ticks + warmup):
                t = k * dt
                imu.send(RawImu(int(t * 1e6), (0.01, -0.02, 0.03), (0.0, 0.0, -9.81), dt))
                baro.send(StaticPressure(111_325.0))
                baro.send(StaticTemperature(290.0))
                mag.send(MagneticField((0.2, 0.0, 0.45)))
                if k % 100 == 0:
                    gcs_end.send(gcs.encode(hb))
                if k == 30:
                    gcs_end.send(gcs.encode(arm))
                if k % 5 == 0 and k > 30:
                    seq += 1
                    sp = VectorSetpoint(
                        int(t * 1e6), seq, (1.0, -1.0, 0.5, -0.5), (0.2, -0.2, 0.4, -0.4), board.sysid, 1
                    )
                    gcs_end.send(gcs.encode(sp.to_message()))
                if modem is not None:  # every byte of this tick's samples readable at the board first
                    _wait_delivered(buses[1], buses[0])
                c0 = time.thread_time()
                t0 = time.perf_counter()
                board.tick(t)
                elapsed = time.perf_counter() - t0
                cpu = time.thread_time() - c0
                if k >= warmup:
                    times_us.append(elapsed * 1e6)
                    cpu_us.append(cpu * 1e6)
                while actuator.recv(0.0) is not None:
                    pass
                while data := gcs_end.recv(0.0):
                    gcs.decode(data)
            times_us.sort()
            cpu_us.sort()
            median = statistics.median(times_us)
            p99 = times_us[min(len(times_us) - 1, int(0.99 * len(times_us)))]
            return {
                "available": True,
                "bus": bus_kind,
                "rate_hz": LOOP_RATE_HZ,
                "ticks": len(times_us),
                "armed": bool(board.armed),
                "median_us": round(median, 1),
                "p90_us": round(times_us[int(0.90 * len(times_us))], 1),
                "p95_us": round(times_us[int(0.95 * len(times_us))], 1),
                "p99_us": round(p99, 1),
                "max_us": round(times_us[-1], 1),
                "cpu_median_us": round(statistics.median(cpu_us), 1),
                "cpu_p95_us": round(cpu_us[int(0.95 * len(cpu_us))], 1),
                "cpu_p99_us": round(cpu_us[min(len(cpu_us) - 1, int(0.99 * len(cpu_us)))], 1),
                "target_us": TICK_TARGET_US,
                "within_target": p99 <= TICK_TARGET_US,
            }
    except (TypeError, AttributeError, ValueError) as err:  # the board's API moved: say so, do not crash
        return {"available": False, "reason": f"firmware_sim.board API mismatch: {err!r}"}
    finally:
        board_end.close()
        gcs_end.close()
        for b in buses:
            b.shutdown()
        if modem is not None:
            modem.stop()


def _wait_delivered(sender: Any, receiver: Any, timeout_s: float = 1.0) -> None:
    """Wait until the receiver's tty holds every byte the sender wrote (serial buses).

    The relay's own idleness is not enough: a pty hands written bytes to its reader from a
    kernel work queue, so for a while after the relay's write a tick would find half of them.
    """
    deadline = time.monotonic() + timeout_s
    target = sender.bytes_written
    while receiver.bytes_received < target and time.monotonic() < deadline:
        time.sleep(0.0001)


def budget_example() -> dict[str, Any]:
    """The link budget of an example default stream set plus 20 Hz setpoints, signed, at 57600 baud."""
    streams = {
        "HEARTBEAT": 2.0,  # 1 Hz each way
        "SYS_STATUS": 1.0,
        "SCALED_IMU": 10.0,
        "SCALED_PRESSURE": 5.0,
        "SERVO_OUTPUT_RAW": 10.0,
        "STATUSTEXT": 0.5,
        "TIMESYNC": 1.0,
        "OAT_VECTOR_SETPOINT": 20.0,
    }
    b = link_budget(streams, 57600, signed=True)
    return {"streams_hz": streams, "bytes_per_s": b.bytes_per_s, "fraction_of_57600": round(b.fraction, 4)}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.protocol", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--json", action="store_true", help="print JSON on stdout")
    parser.add_argument("--quick", action="store_true", help="fewer messages and rounds (a smoke run)")
    parser.add_argument("--repeat", type=int, default=30, help="rounds per case; the best is kept")
    args = parser.parse_args(argv)
    n = 2000 if args.quick else 4000
    repeat = 3 if args.quick else args.repeat
    result = {
        "load_average_1_5_15_min": [round(x, 2) for x in os.getloadavg()],  # a shared machine: context
        "mavlink": bench_mavlink(n, repeat),
        "dronecan": bench_dronecan(200, max(3, repeat // 5)),
        "firmware_tick": firmware_tick(100 if args.quick else 1000),
        "firmware_tick_serial": firmware_tick(100 if args.quick else 1000, "serial"),
        "link_budget": budget_example(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for section, figures in result.items():
            print(f"{section}: {json.dumps(figures)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
