"""The live mission (``gcs run``): :class:`Supervisor` flies the deployment law over MAVLink.

The mission order is in :mod:`gcs.mission.supervisor`. This package re-exports the names
that are imported from ``gcs.mission``.
"""

from ..scans import resample_scan  # imported from here by tests/run/test_units.py
from .slots import (
    AIRBORNE_STATES,
    CONTROL_MODES,
    MAX_LEAD_S,
    STEERED,
    MissionClock,
    MissionError,
    RunResult,
    Slot,
    SlotState,
)
from .supervisor import (
    ALTITUDE_GAIN,
    FINAL_SOLVE_S,
    HEALTH_PERIOD_S,
    IDLE_GRACE_S,
    LAND_ATTEMPTS,
    LAND_MODES,
    MODE_GRACE_S,
    PHASE_CODE,
    PHASE_NAMES,
    PREFLIGHT_REPORT_S,
    RESPONSE_EVERY,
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
