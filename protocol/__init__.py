"""Contracts between the OAT-AUV processes: vehicle description, MAVLink, CAN, links."""

from protocol.errors import OatError, VehicleDescriptionError
from protocol.vehicle import VehicleDescription, load_vehicle

__all__ = ["OatError", "VehicleDescription", "VehicleDescriptionError", "load_vehicle"]
