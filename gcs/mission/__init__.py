"""The live mission (``gcs run``): :class:`Supervisor` flies the deployment law over MAVLink.

The mission order is in :mod:`gcs.mission.supervisor`. This package re-exports the names
that are imported from ``gcs.mission``.
"""

from ..scans import resample_scan  # imported from here by tests/run/test_units.py
from .supervisor import (
    AIRBORNE_STATES,
    ALTITUDE_GAIN,
    CONTROL_MODES,
    FINAL_SOLVE_S,
    HEALTH_PERIOD_S,
    IDLE_GRACE_S,
    LAND_ATTEMPTS,
    LAND_MODES,
    MAX_LEAD_S,
    MODE_GRACE_S,
    PHASE_CODE,
    PHASE_NAMES,
    PREFLIGHT_REPORT_S,
    RESPONSE_EVERY,
    STEERED,
    MissionClock,
    MissionError,
    RunResult,
    Slot,
    SlotState,
    Supervisor,
)

__all__ = [
    "AIRBORNE_STATES",
    "ALTITUDE_GAIN",
    "CONTROL_MODES",
    "FINAL_SOLVE_S",
    "HEALTH_PERIOD_S",
    "IDLE_GRACE_S",
    "LAND_ATTEMPTS",
    "LAND_MODES",
    "MAX_LEAD_S",
    "MODE_GRACE_S",
    "PHASE_CODE",
    "PHASE_NAMES",
    "PREFLIGHT_REPORT_S",
    "RESPONSE_EVERY",
    "STEERED",
    "MissionClock",
    "MissionError",
    "RunResult",
    "Slot",
    "SlotState",
    "Supervisor",
    "resample_scan",
]
