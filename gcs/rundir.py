"""The run directory of ``gcs run``: logs written as the mission goes, and the final summary.

=====================  ==========================================================================
``run.json``           the run's set-up: scenario, fleet (sysid, UWB node, origin), speed-up
``events.jsonl``       every command, ACK, state change and fault, one JSON object a line,
                       flushed as it happens: ``time`` (Unix s), ``t`` (mission s), ``source``
                       (``bridge``, ``engine`` or ``gcs``), ``event``, ``sysid``, details;
                       the last, ``run_end``, has ``lines_written``: the lines this process
                       wrote to each JSON-lines file before it (a check for lost lines)
``tlogs/``             one MAVLink telemetry log per link (pymavlink-readable)
``tags.jsonl``         live tag estimates (scenario frame, m), flushed as they come
``network.jsonl``      every network solve: ``engine_t``, and per station its sysid, solved
                       ``x``, ``y`` (m), ``cov`` (xx, xy, yy) m², ``std`` (√tr) m, ``fixed``
``trajectory.npz``     the fleet at every law tick: ``t`` (T,), ``position`` (T, N, 3)
                       scenario-frame m, ``phase`` (T, N) codes into ``phase_names``, ``sysid``;
                       per tick ``tick_latency_s`` (slot to answer) and ``engine_step_s``
``belief.npz``         the GCS's belief map once a mission second (``gcs.layers``): ``t`` (K,)
                       engine s, ``codes`` (K, ny, nx) into ``code_names``, ``cover`` (K,),
                       ``sites`` (K,) JSON [[x, y, status, uav], ...]
``base_stations.json`` registered base stations in landing order, with the network solve's
                       position, covariance and σ of each (``solved``, ``cov``, ``sigma_m``)
``checkpoint.json``    what ``gcs run --resume`` takes over (``gcs.mission.resume``), replaced
                       atomically every 2 s and when the stations change: vehicles in engine
                       order, first three, stations (landing order, position, σ) and those
                       told to land, retired, phases, clocks, counters; ``ended`` at a clean end
``checkpoint.npz``     with it: the trajectory and belief snapshots so far, and the engine's
                       learnt belief map (``belief_*``: ``BeliefMap.state``)
``summary.json``       the same keys as ``gcs simulate`` plus commands_sent, commands_failed,
                       late_ticks_fraction, what happened to each vehicle, and ``network``:
                       the final network solve (``gcs.network_service``)
=====================  ==========================================================================

A resumed run (``gcs run --resume``) appends to the JSON-lines files, so they hold every run's
events (a line a killed writer left unfinished is ended first, and readers skip it); the
``.npz`` files and ``summary.json`` it writes at its end hold both runs.

Evaluation (``summarise``) scores the recorded run against the scenario's ground truth, as
``gcs simulate`` does; the live loop itself never looks at it.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import shapely
from scipy.spatial import cKDTree

from sim_vehicle.world import World

from . import metrics

AIRBORNE_Z_M = 0.1  # measured height above which a vehicle counts as flying for the metrics


def _default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "value"):  # enums
        return value.value
    return str(value)


def dumps(record: dict[str, Any]) -> str:
    return json.dumps(record, default=_default, allow_nan=False, separators=(",", ":"))


def _clean(value: Any) -> Any:
    """NaN and inf become None, so every file is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def write_json(path: Path, data: Any) -> Path:
    """Strict JSON, atomically (a reader never sees half a file)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(_clean(data), indent=2, default=_default) + "\n")
    tmp.replace(path)
    return path


def default_run_dir(parent: Path) -> Path:
    """``parent/run-YYYYmmdd-HHMMSS`` (with a suffix if that exists already)."""
    stamp = time.strftime("run-%Y%m%d-%H%M%S")
    path = parent / stamp
    k = 1
    while path.exists():
        k += 1
        path = parent / f"{stamp}-{k}"
    return path


def _end_last_line(path: Path) -> None:
    """A line a killed writer left unfinished is ended, so the next run's first line is not
    glued to it (readers skip the broken one: ``load_jsonl``)."""
    try:
        with open(path, "rb+") as fh:
            if fh.seek(0, os.SEEK_END) == 0:
                return
            fh.seek(-1, os.SEEK_END)
            if fh.read(1) != b"\n":
                fh.write(b"\n")
    except FileNotFoundError:
        pass


class RunDir:
    """Writers for one run directory; JSON-lines files are flushed line by line."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.tlog_dir = self.path / "tlogs"
        for name in ("events.jsonl", "tags.jsonl", "network.jsonl"):
            _end_last_line(self.path / name)
        self._events: IO[str] = open(self.path / "events.jsonl", "a", buffering=1)  # noqa: SIM115
        self._tags: IO[str] = open(self.path / "tags.jsonl", "a", buffering=1)  # noqa: SIM115
        self._network: IO[str] = open(self.path / "network.jsonl", "a", buffering=1)  # noqa: SIM115
        # Lines written by this process, per file: ``run_end`` carries them, so a reader can
        # tell a log that lost lines from a complete one.
        self.events_written = 0
        self.tags_written = 0
        self.network_written = 0

    def lines_written(self) -> dict[str, int]:
        return {
            "events.jsonl": self.events_written,
            "tags.jsonl": self.tags_written,
            "network.jsonl": self.network_written,
        }

    def event(self, record: dict[str, Any]) -> None:
        if self._events.closed:  # a late callback after the run ended: nothing to keep
            return
        self._events.write(dumps(_clean(record)) + "\n")
        self.events_written += 1

    def tag(self, record: dict[str, Any]) -> None:
        if self._tags.closed:
            return
        self._tags.write(dumps(_clean(record)) + "\n")
        self.tags_written += 1

    def network(self, record: dict[str, Any]) -> None:
        if self._network.closed:
            return
        self._network.write(dumps(_clean(record)) + "\n")
        self.network_written += 1

    def write_json(self, name: str, data: Any) -> Path:
        return write_json(self.path / name, data)

    def write_trajectory(
        self,
        t: np.ndarray,
        position: np.ndarray,
        phase: np.ndarray,
        phase_names: list[str],
        sysids: list[int],
        tick_latency_s: np.ndarray,
        engine_step_s: np.ndarray,
    ) -> Path:
        path = self.path / "trajectory.npz"
        tmp = self.path / f".trajectory.tmp{os.getpid()}.npz"
        np.savez_compressed(
            tmp,
            t=np.asarray(t, dtype=float),
            position=np.asarray(position, dtype=np.float32),
            phase=np.asarray(phase, dtype=np.int8),
            phase_names=np.array(phase_names),
            sysid=np.asarray(sysids, dtype=int),
            tick_latency_s=np.asarray(tick_latency_s, dtype=float),
            engine_step_s=np.asarray(engine_step_s, dtype=float),
        )
        tmp.replace(path)
        return path

    def close(self) -> None:
        for fh in (self._events, self._tags, self._network):
            if not fh.closed:
                fh.close()


def load_jsonl(path: Path) -> list[dict[str, Any]]:
    """A run's JSON-lines file (events, tags) as a list; a line cut short by a crash is skipped."""
    out = []
    with open(path) as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def flight_metrics(
    world: World, position: np.ndarray, body_radius_m: float
) -> dict[str, float | int | None]:
    """UAV–UAV contacts, boundary exits, separations and clearances of a recorded run.

    ``position`` (T, N, 3) in the scenario frame; a vehicle flies where z > AIRBORNE_Z_M.
    UAV–UAV contacts count each pair once (closer than two body radii), as ``gcs simulate``
    does; boundary exits count each flying vehicle's departures from the floor outline.
    """
    min_sep = math.inf
    min_clear = math.inf
    contacts: set[tuple[int, int]] = set()
    exits = 0
    n = position.shape[1] if position.ndim == 3 else 0
    outside = np.zeros(n, dtype=bool)
    for frame in position:
        flying = np.isfinite(frame[:, 0]) & (frame[:, 2] > AIRBORNE_Z_M)
        idx = np.flatnonzero(flying)
        xy = frame[idx, :2].astype(float)
        now_out = np.zeros(n, dtype=bool)
        if len(idx):
            now_out[idx] = ~shapely.contains_xy(world.area, xy[:, 0], xy[:, 1])
            min_clear = min(min_clear, float(world.clearance(xy).min()))
        exits += int((now_out & ~outside).sum())
        outside = now_out
        if len(idx) > 1:
            tree = cKDTree(xy)
            d, _ = tree.query(xy, k=2)
            min_sep = min(min_sep, float(d[:, 1].min()))
            for a, b in tree.query_pairs(2 * body_radius_m):
                contacts.add((int(idx[a]), int(idx[b])))
    return {
        "uav_contacts": len(contacts),
        "boundary_exits": exits,
        "min_uav_separation_m": round(min_sep, 3) if math.isfinite(min_sep) else None,
        "min_obstacle_clearance_m": round(min_clear, 3) if math.isfinite(min_clear) else None,
    }


def cover_metrics(
    world: World, stations: np.ndarray, relay_distance_m: float
) -> dict[str, float | int | bool | None]:
    cover = metrics.cover_summary(world, stations)
    return {
        "los3_fraction": cover["los3_fraction"],
        "localizable": cover["localizable"],
        "uncovered_cells": cover["uncovered_cells"],
        "relay_edges": len(metrics.relay_edges(world, stations, relay_distance_m)),
    }


def tag_errors(
    world: World, tags_path: Path, deployed_at: float | None = None
) -> dict[str, dict[str, Any]]:
    """Tracker error against the scenario's walking tags, by module time (simulated console).

    Every estimate counts; ``deployed`` repeats the figures for those from ``deployed_at``
    (mission time of the cover objective) on, when the floor has all its stations: before,
    three stations in the start box range a tag across the floor through walls.
    """
    from sim_vehicle.uwb_console import TagWalk

    walks = {t.node_id: TagWalk(t.path, t.speed_m_s, t.loop) for t in world.spec.tags}
    errors: dict[int, list[tuple[float, float]]] = {}
    if not tags_path.exists():
        return {}
    for rec in load_jsonl(tags_path):
        walk = walks.get(rec.get("tag"))
        if walk is None or rec.get("x") is None:
            continue
        tx, ty = walk.position(rec["module_time_s"])
        error = math.hypot(rec["x"] - tx, rec["y"] - ty)
        errors.setdefault(rec["tag"], []).append((rec["t"], error))

    def figures(e: np.ndarray) -> dict[str, float | int] | None:
        if not len(e):
            return None
        return {
            "estimates": len(e),
            "median_error_m": round(float(np.median(e)), 3),
            "p95_error_m": round(float(np.percentile(e, 95)), 3),
        }

    out: dict[str, dict[str, Any]] = {}
    for tag, pairs in errors.items():
        t, e = np.array(pairs).T
        after = e[t >= deployed_at] if deployed_at is not None else e[:0]
        out[str(tag)] = {**figures(e), "deployed": figures(after)}
    return out


def network_errors(
    network: dict[str, Any], truth: dict[int, tuple[float, float]]
) -> dict[str, Any] | None:
    """The final network solve (summary.json's ``network``) against the stations' true
    positions by sysid (the simulator's stats: evaluation only, never the live GCS).

    Over the free stations with a solve: RMSE of the solved and of the registered positions,
    and the mean NEES e^T C^-1 e of the solved ones (2 when the covariance is consistent).
    """
    rows = []
    for st in network.get("stations", []):
        where = truth.get(st["sysid"])
        if where is None or st.get("solved") is None or st.get("fixed") or not st["sigma_m"]:
            continue
        true = np.asarray(where[:2], dtype=float)
        e_solved = np.asarray(st["solved"]) - true
        e_registered = np.asarray(st["position"]) - true
        xx, xy, yy = st["cov"]
        cov = np.array([[xx, xy], [xy, yy]])
        nees = (
            float(e_solved @ np.linalg.solve(cov, e_solved)) if np.linalg.det(cov) > 0 else math.nan
        )
        rows.append(
            {
                "sysid": st["sysid"],
                "solved_error_m": round(float(np.hypot(*e_solved)), 4),
                "registered_error_m": round(float(np.hypot(*e_registered)), 4),
                "sigma_m": st["sigma_m"],
                "nees": round(nees, 3) if math.isfinite(nees) else None,
            }
        )
    if not rows:
        return None
    solved = np.array([r["solved_error_m"] for r in rows])
    registered = np.array([r["registered_error_m"] for r in rows])
    nees = np.array([r["nees"] for r in rows if r["nees"] is not None])
    return {
        "stations": len(rows),
        "solved_rmse_m": round(float(np.sqrt(np.mean(solved**2))), 4),
        "registered_rmse_m": round(float(np.sqrt(np.mean(registered**2))), 4),
        "predicted_rmse_m": round(float(np.sqrt(np.mean([r["sigma_m"] ** 2 for r in rows]))), 4),
        "mean_nees": round(float(nees.mean()), 3) if nees.size else None,
        "per_station": rows,
    }
