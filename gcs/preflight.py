"""Preflight: what each vehicle must show before the GCS arms it, and how it is reported.

A vehicle passes when it is heard (recent heartbeat), of an autopilot the GCS flies,
disarmed and on the ground, with a fresh LOCAL_POSITION_NED and (where its estimator
reports) a valid horizontal position, at least one obstacle source (OBSTACLE_DISTANCE or
proximity DISTANCE_SENSOR, from the autopilot or a companion), healthy sensors and enough
battery (when SYS_STATUS reports them), and a start point inside the floor outline. The
Supervisor (``gcs.mission``) polls :func:`vehicle_problems` until every vehicle passes or
``preflight_s`` runs out, printing :func:`progress_line` meanwhile.
"""

from __future__ import annotations

import time

import numpy as np
import shapely
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vehicle_bridge import Vehicle

NOT_NEEDED_SENSORS = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER  # preflight ignores their health


def stream_rates(autopilot, scan_rate_hz: float) -> dict[str, float]:
    """Message rates (Hz) the GCS asks every vehicle for before preflight."""
    return {
        "LOCAL_POSITION_NED": 10.0,
        # The heading body-frame scans (a companion's, ArduPilot's sectors) turn by.
        "ATTITUDE": max(5.0, scan_rate_hz),
        # The autopilot's own obstacle message: ArduPilot reports DISTANCE_SENSOR sectors
        # (and refuses an OBSTACLE_DISTANCE interval); a companion's lidar sends at its own.
        autopilot.obstacle_message: scan_rate_hz,
        "EXTENDED_SYS_STATE": 2.0,
        "SYS_STATUS": 1.0,
        # GPS-denied: unused, and decoding them for a whole fleet costs the links' time.
        "GLOBAL_POSITION_INT": 0.0,
        "GPS_RAW_INT": 0.0,
        **autopilot.preflight_rates,
    }


def vehicle_problems(
    vehicle: Vehicle,
    status,
    start_xy: np.ndarray | None,
    area: np.ndarray,
    *,
    heartbeat_lost_s: float,
    position_stale_s: float,
    min_battery_percent: float,
    flown_flavors: set[str],
) -> list[str]:
    """Why ``vehicle`` may not take off yet (empty: it may).

    ``status`` is its latest SYS_STATUS (or None), ``start_xy`` its position in the scenario
    frame (None before its first LOCAL_POSITION_NED), ``area`` the floor outline; times are
    wall seconds.
    """
    t = vehicle.telemetry
    problems = []
    now = time.monotonic()
    if t.last_heartbeat is None or now - t.last_heartbeat > heartbeat_lost_s:
        problems.append("no recent heartbeat")
    if vehicle.flavor not in flown_flavors:
        problems.append(f"autopilot flavor {vehicle.flavor!r} is not flown by the GCS")
    if t.armed:
        problems.append("already armed")
    if t.landed_state_name not in ("on_ground", "undefined"):
        problems.append(f"not on the ground ({t.landed_state_name})")
    if t.position_ned is None:
        problems.append("no LOCAL_POSITION_NED yet")
    elif t.position_time is not None and now - t.position_time > position_stale_s:
        problems.append("LOCAL_POSITION_NED is stale")
    if t.estimator_flags is not None and not t.position_valid:
        problems.append("estimator reports no valid horizontal position")
    elif t.estimator_flags is None and vehicle.flavor == "ardupilot":
        problems.append("no EKF_STATUS_REPORT yet")
    if not t.obstacle_sources:  # no eyes: it would fly blind and the map would stay empty
        problems.append(f"no obstacle ranges heard: {vehicle.autopilot.obstacle_setup_hint}")
    if status is not None:
        enabled = status.onboard_control_sensors_enabled
        # A swarm flies without RC: PX4 reports its receiver enabled and unhealthy then.
        unhealthy = enabled & ~status.onboard_control_sensors_health & ~NOT_NEEDED_SENSORS
        if unhealthy:
            problems.append(f"sensors unhealthy (SYS_STATUS bits {unhealthy:#x})")
        if 0 <= status.battery_remaining < min_battery_percent:
            problems.append(f"battery {status.battery_remaining} % below {min_battery_percent:g} %")
    if start_xy is not None:
        x, y = start_xy
        if not shapely.contains_xy(shapely.Polygon(area), x, y):
            problems.append(f"start point ({x:.2f}, {y:.2f}) is outside the floor outline")
    return problems


def id_ranges(ids: list[int]) -> str:
    """``[1, 2, 3, 5]`` → ``"1–3, 5"``."""
    parts: list[str] = []
    for k, i in enumerate(ids):
        if k and i == ids[k - 1] + 1:
            continue
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(i) if j == k else f"{i}–{ids[j]}")
    return ", ".join(parts)


def progress_line(failing: dict[int, list[str]], waited: float, left: float) -> str:
    """One line: which vehicles still wait, grouped by what they wait for."""
    waiting: dict[str, list[int]] = {}
    for sysid, problems in sorted(failing.items()):
        for problem in problems:
            waiting.setdefault(problem, []).append(sysid)
    parts = [f"{problem} (sysid {id_ranges(ids)})" for problem, ids in waiting.items()]
    return (
        f"gcs run: preflight {waited:.0f} s, {len(failing)} vehicle(s) waiting "
        f"({left:.0f} s left): " + "; ".join(parts)
    )
