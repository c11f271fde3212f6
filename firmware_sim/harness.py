"""In-process helpers to drive a :class:`~firmware_sim.board.Board` (tests, benchmarks).

:class:`SensorFeeder` plays the vehicle's sensor nodes on a python-can bus. It sends
real DroneCAN transfers, but encodes each distinct sample once per transfer id and
re-sends the frames: dronecan's pure-Python serialisation costs milliseconds per
message here, which would otherwise dominate any test or benchmark of the board.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import can

from protocol.canbus import (
    LOCKSTEP_TRANSFER_ID_MODULO,
    CanMessage,
    MagneticField,
    RawImu,
    StaticPressure,
    StaticTemperature,
    encode_frames,
)
from protocol.vehicle import VehicleDescription

__all__ = ["SensorFeeder"]


@dataclass
class SensorFeeder:
    """Publishes IMU, pressure, temperature and magnetometer samples from their node ids."""

    bus: can.BusABC
    vehicle: VehicleDescription
    gyro_rad_s: tuple[float, float, float] = (0.01, -0.02, 0.03)
    accel_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.81)
    pressure_pa: float = 111_325.0
    temperature_k: float = 290.0
    field_ga: tuple[float, float, float] = (0.2, 0.0, 0.45)
    enabled: bool = True
    _cache: dict[tuple[CanMessage, int, int], list[can.Message]] = field(default_factory=dict, repr=False)
    _tid: dict[type, int] = field(default_factory=dict, repr=False)

    def samples(self) -> list[tuple[CanMessage, int]]:
        """The messages of one publication and the node id each comes from."""
        ids = self.vehicle.can_node_ids
        return [
            # timestamp 0: the board stamps arrival itself; a changing stamp would defeat the cache
            (RawImu(0, self.gyro_rad_s, self.accel_m_s2), ids["imu"]),
            (StaticPressure(self.pressure_pa), ids["baro"]),
            (StaticTemperature(self.temperature_k), ids["baro"]),
            (MagneticField(self.field_ga), ids["mag"]),
        ]

    def send(self, message: CanMessage, node_id: int) -> None:
        """Send one message as a transfer from ``node_id`` (frames cached per transfer id)."""
        tid = self._tid.get(type(message), 0)
        self._tid[type(message)] = (tid + 1) % LOCKSTEP_TRANSFER_ID_MODULO
        key = (message, node_id, tid)
        frames = self._cache.get(key)
        if frames is None:
            frames = self._cache[key] = encode_frames(message, node_id, tid)
        for f in frames:
            self.bus.send(f)

    def publish(self, kinds: Sequence[type] | None = None) -> None:
        """Send one sample of every sensor (or of the ``kinds`` given), if enabled."""
        if not self.enabled:
            return
        for msg, node in self.samples():
            if kinds is None or type(msg) in kinds:
                self.send(msg, node)
