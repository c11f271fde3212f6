"""Physical constants and unit conversions more than one process relies on (one place each).

Plant (``hil``), board (``firmware_sim``) and ground station (``groundstation``) must agree
on these: the board scales accelerations to MAVLink's milli-g with the same ``g`` the GCS
divides by, and the GCS turns pressure into depth with the density the plant used.
"""

from __future__ import annotations

__all__ = ["FRESH_WATER_DENSITY_KG_M3", "STANDARD_ATMOSPHERE_PA", "STANDARD_GRAVITY_M_S2"]

#: Standard gravity, m/s^2 (3rd CGPM, 1901): the "g" of MAVLink's mG unit (SCALED_IMU xacc..zacc).
STANDARD_GRAVITY_M_S2 = 9.80665

#: Fresh water at 25 degC, kg/m^3 (CRC Handbook of Chemistry and Physics, density of water table:
#: 997.05); the pool the paper's experiments ran in. Sea water is about 1025.
FRESH_WATER_DENSITY_KG_M3 = 997.05

#: Standard atmosphere at sea level, Pa (ISO 2533 / ICAO).
STANDARD_ATMOSPHERE_PA = 101325.0
