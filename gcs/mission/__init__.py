"""The live mission (``gcs run``): :class:`Supervisor` flies the deployment law over MAVLink.

The mission order is in :mod:`gcs.mission.supervisor`. This package re-exports the names
that are imported from ``gcs.mission``.
"""

from ..scans import resample_scan  # imported from here by tests/run/test_units.py
from .law_loop import IDLE_GRACE_S, PHASE_CODE
from .lifecycle import LAND_ATTEMPTS, PREFLIGHT_REPORT_S
from .setpoints import ALTITUDE_GAIN, RESPONSE_EVERY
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
from .supervisor import FINAL_SOLVE_S, PHASE_NAMES, Supervisor
from .watch import HEALTH_PERIOD_S, LAND_MODES, MODE_GRACE_S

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
