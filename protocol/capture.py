"""The layout of a ground-station capture directory (``oat-gcs --run-dir DIR``).

A contract between processes: ``oat-gcs`` writes these files; ``oat-telemetry`` and the
split-system launcher (``oat-hil up``) read them, the launcher without importing the
ground station (DESIGN section 2).
"""

from __future__ import annotations

__all__ = ["RUNLOG_NAME", "SUMMARY_NAME", "TLOG_NAME"]

#: Every MAVLink packet both ways, each after an 8-byte big-endian microsecond time (mavlogdump's .tlog).
TLOG_NAME = "telemetry.tlog"
#: JSON lines, one record per line, flushed per record: what no packet carries.
RUNLOG_NAME = "run.jsonl"
#: The run's summary, written once at the end.
SUMMARY_NAME = "summary.json"
