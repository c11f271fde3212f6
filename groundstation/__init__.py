"""The ground station: estimation, FF-AMPC, allocation, missions, telemetry (oat-gcs)."""
