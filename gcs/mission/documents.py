"""The run's documents: run.json, base_stations.json and summary.json (its network part too).

Builders only: they read the mission's state and return what the supervisor writes.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import rundir
from ..deployment import Phase
from ..engine_process import TickOutput
from ..fleet import FleetFile
from ..network_service import NetworkService
from ..positioning.live_network import LiveNetwork
from ..response import ResponseIdentifier
from ..scenario import Mission
from .slots import Slot, SlotState

if TYPE_CHECKING:
    from .supervisor import Supervisor


def percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    ms = np.asarray(values) * 1000.0
    return {f"p{q}": round(float(np.percentile(ms, q)), 2) for q in (50, 90, 99)} | {
        "max": round(float(ms.max()), 2)
    }


def run_info(fleet: FleetFile, mission: Mission, altitude: float) -> dict[str, Any]:
    """run.json: what this run was started with."""
    return {
        "scenario": fleet.scenario,
        "scenario_name": mission.name,
        "speedup": fleet.speedup,
        "setpoint_rate_hz": fleet.setpoint_rate_hz,
        "takeoff_altitude_m": altitude,
        "vehicles": [v.model_dump() for v in fleet.vehicles],
        "uwb": fleet.uwb.model_dump() if fleet.uwb is not None else None,
        "started": time.time(),
    }


def stations_doc(out: TickOutput, uavs: list[Slot], network: LiveNetwork) -> list[dict[str, Any]]:
    """Each station's registered position and, once a solve includes it, its solved
    position, covariance (xx, xy, yy) m² and σ = √tr m."""
    docs = []
    for k, (uav, position) in enumerate(out.stations):
        node = uavs[uav].entry.uwb_node
        doc = {
            "order": k,
            "sysid": uavs[uav].sysid,
            "uwb_node": node,
            "position": [round(position[0], 3), round(position[1], 3)],
        }
        solved = network.station(node)
        if solved is not None:
            doc |= {
                "solved": [round(float(c), 3) for c in solved["position"]],
                "cov": [round(c, 6) for c in solved["cov"]],
                "sigma_m": round(solved["sigma_m"], 4),
                "fixed": solved["fixed"],
                "anchor_moved": solved["used"],
            }
        docs.append(doc)
    return docs


def network_doc(solver: NetworkService, out: TickOutput | None, uavs: list[Slot]) -> dict[str, Any]:
    """summary.json's ``network``: the final solve, per station registered vs solved."""
    net = solver.network
    final = net.solution
    return {
        "solves": net.solves,
        "failures": solver.failures,
        "solve_ms": percentiles(solver.solve_times_s),
        "prior_sigma_m": net.prior_sigma_m,
        "frames": net.ranges.frames,
        "samples": net.ranges.samples,
        "final": final.event() if final is not None else None,
        "stations": stations_doc(out, uavs, net) if out is not None else [],
    }


def response_doc(response: ResponseIdentifier | None, slot: Slot) -> dict[str, float] | None:
    """A vehicle's identified velocity response, once there is one."""
    fit = None if response is None or slot.uav is None else response.fit(slot.uav)
    if fit is None:
        return None
    return {
        "lag_s": round(fit.lag_s, 2),
        "delay_s": round(fit.delay_s, 2),
        "time_constant_s": round(fit.time_constant_s, 2),
        "rms_m_s": round(fit.rms_m_s, 3),
    }


def run_summary(
    sup: Supervisor, exit_code: int, reason: str, land_results: dict[int, str]
) -> dict[str, Any]:
    """summary.json, from the supervisor's state at the end of the run (read, never changed)."""
    wall = time.monotonic() - sup.wall_start
    out = sup.output
    stations = np.array([p for _, p in out.stations]).reshape(-1, 2) if out else np.zeros((0, 2))
    cover = rundir.cover_metrics(sup.world, stations, sup.mission.law.relay_distance_m)
    deployed_at = (
        None
        if out is None or out.cover_time is None or sup.deploy_start is None
        else sup.deploy_start + out.cover_time
    )
    flight: dict[str, Any] = {
        "uav_contacts": 0,
        "boundary_exits": 0,
        "min_uav_separation_m": None,
        "min_obstacle_clearance_m": None,
    }
    if sup._traj_pos:
        flight = rundir.flight_metrics(
            sup.world, np.stack(sup._traj_pos), sup.mission.vehicle.body_radius_m
        )
    cover_time = out.cover_time if out else None
    reached = cover["los3_fraction"] == 1.0 and cover["localizable"]
    t_end = sup._engine_time()
    phases = list(out.phase) if out else []
    vehicles = []
    for slot in sup.slots:
        v = slot.vehicle
        tel = v.telemetry if v is not None else None
        vehicles.append(
            {
                "sysid": slot.sysid,
                "uav": slot.uav,
                "state": slot.state.value,
                "phase": phases[slot.uav].value if slot.uav is not None and phases else None,
                "flavor": v.flavor if v else None,
                "armed": tel.armed if tel else None,
                "mode": tel.mode if tel else None,
                "landed_state": tel.landed_state_name if tel else None,
                "position": [round(float(c), 3) for c in slot.position],
                "land_all": land_results.get(slot.sysid),
                "velocity_response": response_doc(sup.response, slot),
            }
        )
    late = 1.0 - sup.slots_on_time / sup.slots_scheduled if sup.slots_scheduled else 0.0
    summary = {
        "scenario": sup.mission.name,
        "seed": None,  # a live run has none; gcs simulate's key, for the same schema
        "sensing": "+".join(sorted(sup.scan_sources)) or None,
        "scans_by_source": dict(sorted(sup.scan_sources.items())),
        "los3_fraction": cover["los3_fraction"],
        "localizable": cover["localizable"],
        "completion_time_s": round(cover_time, 2) if cover_time is not None and reached else None,
        "gcs_cover_time_s": round(cover_time, 2) if cover_time is not None else None,
        "settled_time_s": round(sup.settled_at, 2) if sup.settled_at is not None else None,
        "base_stations": len(stations),
        "uavs": len(sup.uavs),
        "spares_parked": int(sum(p is Phase.PARKED for p in phases)),
        "short_of_vehicles": bool(out.short_of_vehicles) if out else False,
        "reserve_released": sup.reserve_released,
        "collisions": sup.statustext_collisions + int(flight["uav_contacts"]),
        "wall_collisions_reported": sup.statustext_collisions,
        "uav_contacts": flight["uav_contacts"],
        "boundary_exits": flight["boundary_exits"],
        "min_uav_separation_m": flight["min_uav_separation_m"],
        "min_obstacle_clearance_m": flight["min_obstacle_clearance_m"],
        "uncovered_cells": cover["uncovered_cells"],
        "belief_cover_fraction": round(out.belief_cover, 4) if out else None,
        "relay_edges": cover["relay_edges"],
        # gcs simulate's truth-side keys: a live GCS cannot know them (gcs demo scores
        # the registered stations against the simulator afterwards: summary "truth").
        "nav_drift": None,
        "registered_station_rmse_m": None,
        "registered_station_max_error_m": None,
        "simulated_time_s": round(t_end, 2),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(sup.clock.now() / wall, 2) if wall > 0 else None,
        "commands_sent": sup.counters["commands_sent"],
        "commands_failed": sup.counters["commands_failed"],
        "command_attempts": sup.counters["command_attempts"],
        "late_ticks_fraction": round(late, 4),
        "assumed_lag_s": sup.fleet.response_lag_s,
        "law_ticks": sup.ticks,
        "max_engine_step_s": round(sup.max_step_s, 4),
        "engine_step_ms": percentiles(sup.step_times),
        "tick_latency_ms": percentiles(sup.tick_times),
        "tick_period_ms": round(1000 * sup.clock.wall(1.0 / sup.fleet.setpoint_rate_hz), 2),
        "exit_code": exit_code,
        "exit_reason": reason,
        "vehicles_lost": sum(s.state is SlotState.LOST for s in sup.slots),
        "vehicles_failed": sum(s.state is SlotState.FAILED for s in sup.slots),
        "vehicles_absent": sum(s.state is SlotState.ABSENT for s in sup.slots),
        # Stations retired (UWB silence) and landed vehicles flown again for the repair.
        "stations_retired": sorted(sup.uavs[u].sysid for u in sup.stations_retired),
        "relaunched": sup.relaunches,
        "vehicles": vehicles,
        "tags": rundir.tag_errors(sup.world, sup.run_dir.path / "tags.jsonl", deployed_at),
        "positioning": {
            "frames": sup.positioning.frames,
            "ranges_applied": sup.positioning.ranges_used,
            "tracker_restarts": sup.positioning.restarts,
        },
        "network": network_doc(sup.network_solver, sup.output, sup.uavs),
        "aiding": sup.aiding.summary() if sup.aiding is not None else None,
        "uwb": sup.uwb.stats if sup.uwb is not None else None,
        "links": sup.net.stats() if sup.net is not None else None,
    }
    return summary
