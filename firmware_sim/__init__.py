"""The simulated onboard controller (oat-firmware)."""
