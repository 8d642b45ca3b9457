"""The phases a UAV goes through in a deployment (see :mod:`gcs.deployment`), and tables by
phase code for vectorised tests."""

from __future__ import annotations

from enum import Enum

import numpy as np


class Phase(Enum):
    EXPLORE = "explore"
    TRANSIT = "transit"
    WAIT = "wait"
    LANDING = "landing"
    STATION = "station"
    RETURN = "return"
    HOME_LANDING = "home_landing"
    PARKED = "parked"
    LOST = "lost"
    RETIRED = "retired"  # a base station that stopped serving, and its vehicle


CODE = {phase: code for code, phase in enumerate(Phase)}


def in_phases(*phases: Phase) -> np.ndarray:
    """A table by phase code: ``in_phases(...)[engine.code]`` tests every UAV at once."""
    table = np.zeros(len(Phase), dtype=bool)
    table[[CODE[p] for p in phases]] = True
    return table


FLYING = (Phase.EXPLORE, Phase.TRANSIT, Phase.WAIT, Phase.RETURN)
AIRBORNE = (*FLYING, Phase.LANDING, Phase.HOME_LANDING)
GOAL_SEEKING = (Phase.TRANSIT, Phase.WAIT, Phase.RETURN)
