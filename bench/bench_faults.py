"""Fault campaign (issue 14): the headless engine and the small MAVLink fleet under faults.

``python -m bench faults [--runs N] [--mavlink-runs N] [--seed S] [--quick] [--out DIR]``

A campaign is a list of runs, each (kind, scenario, seed, fault mix with its parameters),
drawn from one seeded generator (``--seed``), so the same command draws the same campaign:

* **headless** (``gcs simulate``'s engine, ``gcs.simulate.simulate``; ``--runs``, default
  140 on ``paper``, run seeds 201 on, none tuned on), spread over a process pool: each run
  one of the mixes of :data:`HEADLESS_MIXES`, in equal shares, shuffled:

  - ``station_loss``: K of 1-5 random base stations retired once the cover is met;
  - ``vehicle_loss``: 10 % of the fleet lost mid-flight (uniform over the scenario's
    :data:`MID_MISSION_S` window; each lands where it is, never heard again);
  - ``hazard``: a rectangle of about 10 % of the free floor (:func:`draw_hazard`: at least
    90 % of it free floor, 2 m or more from the start box) declared no-go at a time in the
    same window;
  - and their combinations.

* **mavlink** (``--mavlink-runs``, default 5): ``python -m sim_vehicle`` (PX4 flavour, the
  ``small`` floor, speed-up 3 as the e2e tests use, the UWB console) and ``gcs run`` as child
  processes over UDP, with 20 % packet loss both ways (``--loss 0.2``), link flaps (``--flap
  PERIOD:DOWN``, each drawn: a period of 12-20 s, outages of 0.2-0.5 s, under PX4's 1 s
  offboard-loss timeout with room for a few setpoints lost to the 20 % beside it) and a
  flown station's UWB module switched off after the first ``deployed`` (``--uwb-silence
  station@usr1``); the ground station retires it and repairs the cover, is stopped with
  SIGINT once deployed again (or when a wait runs out: the caps below), and the simulator is
  stopped then. 10 vehicles by default (``--mavlink-vehicles``), as
  tests/e2e/test_station_loss.py: with 8 on ``small`` the plan usually makes every vehicle a
  station and no spare is left to fly a repair.

* **gcs_restart** (``--restart-runs``, default 2): the same fleet and 20 % loss, the
  vehicles' offboard-loss hold raised over MAVLink first (PX4 ``COM_FAIL_ACT_T`` 300 s, so
  they wait in the air for the ground station, as tests/e2e/test_resume.py), ``gcs run``
  killed with SIGKILL once RESTART_AFTER_STATIONS stations have registered and a checkpoint
  has been written after them, then ``gcs run --resume`` on the same run directory with
  ``--exit-when-deployed`` (:func:`run_gcs_restart`). Restored: deployed (3-LOS 1.0 and
  localisable in truth); the restore time is from the kill to the resumed run's
  ``deployed`` (wall s × speed-up); the log check counts both processes' lines.

What each run is scored on:

* **recoverable**: headless, the cover came back, or the engine's end-of-run shortfall
  (``DeploymentEngine.cover_shortfall``: the localisable stations still needed, the vehicles
  left, the free cells no localisable site covers) says the vehicles left could complete it:
  not (stations needed > vehicles left) and no cell out of reach. MAVLink, a spare was parked
  when the station was retired, or the cover came back anyway. Unrecoverable runs are counted
  apart, each with its reason.
* **cover restored**: 3-LOS 1.0 and localisable in ground truth at the end (on the floor
  outside the hazards); the time to restore is the simulated time from the last fault to the
  cover complete again (headless: ``time_to_restore_s`` or ``hazard_cover_after_s``; MAVLink:
  the GCS's ``station_retired`` to the next ``cover_complete``).
* **airborne at exit** (MAVLink): vehicles armed or above 2 cm in the simulator's own final
  state (``--stats-json``) once ``gcs run`` has exited. A headless run has no exit (no one
  lands what still flies when ``simulate`` stops): there the table counts apart the vehicles
  the engine still had flying when the run stopped (**flying at end**, a run that reached the
  scenario's time limit unsettled; the live ground station lands them at its time limit).
* **collisions**: wall contacts and UAV-UAV contacts, ground truth (``collisions``), and the
  headless hazard incursions beside them.
* **log lines lost** (MAVLink): every line of events.jsonl, tags.jsonl and network.jsonl must
  parse as JSON and each file end in a newline; events.jsonl must end with ``run_end``, whose
  ``lines_written`` must equal the lines in each file; summary.json must parse. A line that does
  not parse, or is missing against the count, is a line lost; a missing run_end or summary is
  a problem listed with the run.

``--out DIR`` writes ``campaign.json`` (settings, the table, every run) and ``campaign.csv``
(one row per run). Exit status 0 when the acceptance holds (0 airborne, 0 collisions, 0 lines
lost, cover restored in >= 95 % of recoverable runs, every run accounted for), 1 otherwise.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import csv
import json
import math
import multiprocessing
import os
import random
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
HEADLESS_RUNS = 140  # default, 20 of each mix: the acceptance asks >= 100
MAVLINK_RUNS = 5
RESTART_RUNS = 2
FIRST_SEED = 201  # run seeds from here: the law was tuned on seeds 1-120
HEADLESS_MIXES: tuple[tuple[str, ...], ...] = (
    ("station_loss",),
    ("vehicle_loss",),
    ("hazard",),
    ("station_loss", "vehicle_loss"),
    ("station_loss", "hazard"),
    ("vehicle_loss", "hazard"),
    ("station_loss", "vehicle_loss", "hazard"),
)
MAVLINK_MIX = ("packet_loss", "link_flap", "station_silence")
# Simulated seconds in which "mid-mission" faults strike: from take-off to about the time the
# fault-free cover completes (paper 84-96 s, small about 30 s).
MID_MISSION_S = {"paper": (10.0, 60.0), "small": (5.0, 25.0), "highrise": (10.0, 60.0)}
MAX_STATIONS_RETIRED = 5
LOSE_FRACTION = 0.1
HAZARD_FLOOR_FRACTION = 0.10  # of the free floor
HAZARD_MIN_FREE = 0.9  # share of the rectangle that must be free floor
HAZARD_START_BOX_GAP_M = 2.0  # a hazard over the start box is a known limit (docs/deployment.md)
RESTORED_TARGET = 0.95  # of the recoverable runs
ACCEPTANCE_RUNS = 100  # headless runs the acceptance asks for
# MAVLink runs.
SPEEDUP = 3.0  # as tests/e2e
PACKET_LOSS = 0.2
FLAP_PERIOD_S = (12.0, 20.0)
FLAP_DOWN_S = (0.2, 0.5)  # s: 20 % loss may cut the 0.5-0.8 s left of PX4's 1 s
MAVLINK_TIME_LIMIT_S = 240.0  # mission s
STATION_SILENT_S = 5.0  # the fleet file's default
WAIT_S = 300.0  # wall s without progress before a run is given up as hung
# Wall-time caps on each wait, progress or not: after deployment the ground station goes on
# positioning tags (its time limit is the deployment's), and 20 % loss keeps logging
# vehicle_silent / vehicle_heard_again, which is no progress of the mission.
DEPLOY_CAP_S = 600.0
RETIRE_CAP_S = 60.0  # the module off to the GCS's station_retired: STATION_SILENT_S / 3 + ticks
REPAIR_CAP_S = 240.0
NOT_PROGRESS = {"loop_health", "network_solve", "vehicle_silent", "vehicle_heard_again"}


@dataclass
class Run:
    """One run of the campaign: what to run and the faults drawn for it."""

    index: int
    kind: str  # "headless" or "mavlink"
    scenario: str
    seed: int
    mix: tuple[str, ...]
    params: dict[str, Any] = field(default_factory=dict)
    uavs: int | None = None

    @property
    def label(self) -> str:
        return f"{self.kind}:{'+'.join(self.mix)}"


# ----- drawing the campaign ----------------------------------------------------------------
def draw_hazard(world, rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A rectangle (x0, y0, x1, y1) of about HAZARD_FLOOR_FRACTION of the free floor, at least
    HAZARD_MIN_FREE of it free floor, clear of the start box; shrunk if none fits."""
    import shapely

    free = world.free_space
    x0, y0, x1, y1 = world.bounds
    target = HAZARD_FLOOR_FRACTION * free.area
    for _ in range(20):
        for _ in range(500):
            aspect = math.exp(rng.uniform(math.log(1 / 3), math.log(3)))
            w = math.sqrt(target * aspect)
            h = target / w
            if w >= x1 - x0 or h >= y1 - y0:
                continue
            cx = rng.uniform(x0 + w / 2, x1 - w / 2)
            cy = rng.uniform(y0 + h / 2, y1 - h / 2)
            rect = shapely.box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if (
                free.intersection(rect).area >= HAZARD_MIN_FREE * rect.area
                and rect.distance(world.start_box) >= HAZARD_START_BOX_GAP_M
            ):
                return tuple(round(v, 2) for v in rect.bounds)  # type: ignore[return-value]
        target *= 0.8
    raise ValueError(f"no hazard rectangle fits {world.spec.name}")


def draw_campaign(
    runs: int,
    mavlink_runs: int,
    seed: int,
    scenario: str = "paper",
    uavs: int | None = None,
    mavlink_vehicles: int = 10,
    restart_runs: int = 0,
) -> list[Run]:
    """Every run of the campaign, drawn from ``seed``."""
    from sim_vehicle.world import load_world

    rng = np.random.default_rng(seed)
    world = load_world(scenario)
    after, within = MID_MISSION_S.get(
        scenario, (0.05 * world.spec.time_limit_s, 0.25 * world.spec.time_limit_s)
    )
    mixes = [HEADLESS_MIXES[i % len(HEADLESS_MIXES)] for i in range(runs)]
    order = rng.permutation(runs)
    campaign: list[Run] = []
    for i in range(runs):
        mix = mixes[order[i]]
        params: dict[str, Any] = {}
        if "station_loss" in mix:
            params["retire_stations"] = int(rng.integers(1, MAX_STATIONS_RETIRED + 1))
        if "vehicle_loss" in mix:
            params |= {"lose_fraction": LOSE_FRACTION, "lose_after_s": after}
            params["lose_within_s"] = within
        if "hazard" in mix:
            params["hazard_rect"] = draw_hazard(world, rng)
            params["hazard_at_s"] = round(float(rng.uniform(after, within)), 1)
        campaign.append(Run(i, "headless", scenario, FIRST_SEED + i, mix, params, uavs))
    for k in range(mavlink_runs):
        params = {
            "vehicles": mavlink_vehicles,
            "loss": PACKET_LOSS,
            "flap": f"{rng.uniform(*FLAP_PERIOD_S):.1f}:{rng.uniform(*FLAP_DOWN_S):.2f}",
        }
        campaign.append(Run(runs + k, "mavlink", "small", FIRST_SEED + k, MAVLINK_MIX, params))
    for k in range(restart_runs):
        index = runs + mavlink_runs + k
        params = {"vehicles": mavlink_vehicles, "loss": PACKET_LOSS}
        campaign.append(
            Run(index, "mavlink", "small", FIRST_SEED + mavlink_runs + k, RESTART_MIX, params)
        )
    return campaign


# ----- headless runs -----------------------------------------------------------------------
def run_headless(run: Run) -> dict[str, Any]:
    """One headless run's row; runs in a worker process. Never raises: a failure is a row."""
    try:
        return _run_headless(run)
    except Exception as exc:  # one run's failure is that run's row, not the campaign's
        return _row(run, status="failed", error=f"{type(exc).__name__}: {exc}")


def _run_headless(run: Run) -> dict[str, Any]:
    from gcs.deployment import Phase, in_phases
    from gcs.simulate import Faults, simulate
    from sim_vehicle.world import HazardSpec, World, load_world

    world = load_world(run.scenario)
    p = run.params
    if "hazard_rect" in p:
        hazard = HazardSpec(at_s=p["hazard_at_s"], rect=tuple(p["hazard_rect"]), name="campaign")
        spec = world.spec
        world = World(spec.model_copy(update={"hazards": [*spec.hazards, hazard]}), world.label)
    faults = Faults(
        retire_stations=p.get("retire_stations", 0),
        retire_at_s=None,  # once the cover is complete
        lose_fraction=p.get("lose_fraction", 0.0),
        lose_within_s=p.get("lose_within_s", 60.0),
        lose_after_s=p.get("lose_after_s", 0.0),
    )
    result = simulate(world, seed=run.seed, uavs=run.uavs, faults=faults)
    s = result.summary
    engine = result.engine
    assert engine is not None
    restored = s["los3_fraction"] == 1.0 and bool(s["localizable"])
    done = in_phases(Phase.STATION, Phase.PARKED, Phase.LOST, Phase.RETIRED)  # on the floor
    # From the last fault to the cover complete again: each key counts from its own faults,
    # clamped at 0, so the smaller is the one from the last.
    times = [s.get(k) for k in ("time_to_restore_s", "hazard_cover_after_s")]
    times = [t for t in times if t is not None]
    restore_s = min(times) if restored and times else None
    reason = s.get("not_restored_reason") or s.get("hazard_not_covered_reason")
    recoverable = True
    shortfall: dict[str, int] = {}
    if not restored:
        shortfall = engine.cover_shortfall()
        recoverable = not (
            shortfall["stations_needed"] > shortfall["vehicles_left"]
            or shortfall["cells_unreachable"] > 0
        )
    return _row(
        run,
        status="ok",
        recoverable=recoverable,
        restored=restored,
        restore_s=restore_s,
        airborne_at_exit=None,  # no exit: see flying_at_end
        flying_at_end=int(np.count_nonzero(~done[engine.code])),
        collisions=int(s["collisions"]),
        hazard_incursions=int(s.get("hazard_incursions", 0)),
        log_lines_lost=None,
        reason=reason,
        shortfall=shortfall or None,
        los3_fraction=s["los3_fraction"],
        stations=s["base_stations"],
        stations_retired=s.get("stations_retired", 0),
        vehicles_lost=s.get("vehicles_lost", 0),
        hazard_floor_fraction=s.get("hazard_floor_fraction"),
        simulated_time_s=s["simulated_time_s"],
        wall_time_s=s["wall_time_s"],
    )


def _row(run: Run, **fields: Any) -> dict[str, Any]:
    return {
        "index": run.index,
        "kind": run.kind,
        "mix": "+".join(run.mix),
        "scenario": run.scenario,
        "seed": run.seed,
        "params": run.params,
        "status": "ok",
        "error": None,
        **fields,
    }


def run_headless_pool(
    runs: list[Run], workers: int, on_done: Callable[[dict[str, Any]], None]
) -> list[dict[str, Any]]:
    """Every headless run on a pool of ``workers`` processes (0: in this process)."""
    if workers == 0:
        rows = []
        for run in runs:
            rows.append(run_headless(run))
            on_done(rows[-1])
        return rows
    rows_by_index: dict[int, dict[str, Any]] = {}
    # spawn: a fresh interpreter per worker, nothing inherited from this one's state.
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_headless, run): run for run in runs}
        for future in cf.as_completed(futures):
            run = futures[future]
            try:
                row = future.result()
            except Exception as exc:  # the worker died (BrokenProcessPool): still a row
                row = _row(run, status="failed", error=f"{type(exc).__name__}: {exc}")
            rows_by_index[run.index] = row
            on_done(row)
    return [rows_by_index[r.index] for r in runs]


# ----- MAVLink runs ------------------------------------------------------------------------
def gcs_resume_available() -> bool:
    """Whether this checkout's ``gcs run`` has ``--resume`` (the GCS restart fault needs it)."""
    done = subprocess.run(
        [sys.executable, "-m", "gcs", "run", "--help"], cwd=REPO_ROOT, env=_env(),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    return "--resume" in done.stdout


def run_gcs_restart(run: Run, folder: Path) -> dict[str, Any]:
    """One GCS-restart run's row (see the module docstring). Never raises."""
    return _guarded(_run_gcs_restart, run, folder)


def set_fleet_param(
    port: int, sysids: list[int], name: str, value: float, timeout: float = 30.0
) -> None:
    """PARAM_SET ``name`` on every vehicle until each one's PARAM_VALUE echoes ``value``,
    from a pymavlink peer on the fleet's UDP port before the ground station binds it (a
    vehicle's heartbeat first, which tells it where to send; loss: sent again). Raises
    RuntimeError naming what was not heard within ``timeout`` s (each step)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    try:
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout) is None:
            raise RuntimeError(f"no vehicle's heartbeat on port {port} within {timeout:g} s")
        pending, deadline = set(sysids), time.monotonic() + timeout
        while pending:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name} not set on {sorted(pending)}")
            for sysid in pending:
                conn.mav.param_set_send(
                    sysid, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32
                )
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
                if msg is not None and msg.param_id == name and abs(msg.param_value - value) < 1e-3:
                    pending.discard(msg.get_srcSystem())
    finally:
        conn.close()


def _line_counts(run_dir: Path) -> dict[str, int]:
    counts = {}
    for name in ("events.jsonl", "tags.jsonl", "network.jsonl"):
        path = run_dir / name
        counts[name] = path.read_bytes().count(b"\n") if path.exists() else 0
    return counts


def _run_gcs_restart(run: Run, folder: Path, procs: list[subprocess.Popen]) -> dict[str, Any]:
    p = run.params
    fleet, stats_path, run_dir = folder / "fleet.yaml", folder / "sim_stats.json", folder / "run"
    port = _free_udp_port()
    sim = _start_sim(run, folder, procs, port)
    set_fleet_param(port, list(range(1, p["vehicles"] + 1)), *HOLD_PARAM, timeout=60.0)
    base = [sys.executable, "-m", "gcs", "run", "--fleet", fleet, "--view", "lines"]
    limit = ["--time-limit", MAVLINK_TIME_LIMIT_S]
    first = _start([*base, "--out", run_dir, *limit], folder / "gcs-1.log", procs)
    events = _Events(run_dir / "events.jsonl")
    notes: list[str] = []
    checkpoint = run_dir / "checkpoint.json"

    def registered() -> int:
        return sum(
            e["event"] == "station_registered" and e["source"] == "engine" for e in events.read()
        )

    stations = _wait(
        lambda: registered() >= RESTART_AFTER_STATIONS or first.poll() is not None,
        WAIT_S, events.progress, DEPLOY_CAP_S,
    )  # fmt: skip
    if not stations or first.poll() is not None:
        raise RuntimeError(f"no {RESTART_AFTER_STATIONS} stations before the kill")
    marked = time.time()  # a checkpoint written after this holds those stations
    _wait(lambda: checkpoint.exists() and checkpoint.stat().st_mtime > marked, 30)
    first.kill()  # SIGKILL: no shutdown, no run_end, no land
    first.wait()
    killed_at = time.monotonic()
    before = _line_counts(run_dir)
    kept = registered()
    second = _start(
        [*base, "--resume", run_dir, "--exit-when-deployed", *limit], folder / "gcs-2.log", procs
    )
    resumed = _wait(
        lambda: events.first(lambda e: e["event"] == "resumed") or second.poll() is not None,
        WAIT_S, events.progress, DEPLOY_CAP_S,
    )  # fmt: skip
    back_s = (
        round((time.monotonic() - killed_at) * SPEEDUP, 2) if isinstance(resumed, dict) else None
    )
    if not isinstance(resumed, dict):
        notes.append("no resumed event")
    code = _wait(lambda: second.poll() is not None, WAIT_S, events.progress, DEPLOY_CAP_S)
    code = _stop(second, signal.SIGINT, WAIT_S) if not code else second.returncode
    deployed_in = round((time.monotonic() - killed_at) * SPEEDUP, 2)
    end = _end_run(sim, stats_path, run_dir, before)
    summary = end.summary
    restored = (
        code == 0 and summary.get("los3_fraction") == 1.0 and bool(summary.get("localizable"))
    )
    reason = None
    if not restored:
        reason = "; ".join(
            [*notes, f"exit {code}, los3 {summary.get('los3_fraction')}, "
             f"localizable {summary.get('localizable')}"]
        )  # fmt: skip
    return _row(
        run,
        status="ok",
        recoverable=True,  # every vehicle is still there: nothing but the GCS was lost
        restored=restored,
        restore_s=deployed_in if restored else None,
        **end.fields(),
        reason=reason,
        gcs_exit=code,
        stations_before_kill=kept,
        control_back_s=back_s,
        stations=summary.get("base_stations"),
        los3_fraction=summary.get("los3_fraction"),
        folder=str(folder),
    )


# Fault kinds of the MAVLink runs: name -> how it is injected (None: not yet available).
MAVLINK_FAULTS: dict[str, str | None] = {
    "packet_loss": f"sim_vehicle --loss {PACKET_LOSS}",
    "link_flap": "sim_vehicle --flap PERIOD_S:DOWN_S",
    "station_silence": "sim_vehicle --uwb-silence station@usr1, after the first deployed",
    "gcs_restart": "SIGKILL of gcs run mid-deployment, then gcs run --resume RUN_DIR",
}
RESTART_MIX = ("packet_loss", "gcs_restart")
RESTART_AFTER_STATIONS = 5  # registered stations (the first three included) before the kill
HOLD_PARAM = ("COM_FAIL_ACT_T", 300.0)  # PX4: hold this long after offboard loss, then land


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(REPO_ROOT), env.get("PYTHONPATH")] if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _free_udp_port() -> int:
    """A free UDP port below the ephemeral range (one the OS hands out could be taken again
    by any outgoing socket before sim_vehicle binds it); tests/util.py does the same."""
    try:
        low_ephemeral = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low_ephemeral = 32768
    pick = random.Random()
    for _ in range(200):
        port = pick.randrange(20000, max(20001, low_ephemeral - 64))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError("no free UDP port")


def _wait(
    predicate: Callable[[], Any],
    timeout: float,
    progress: Callable[[], Any] | None = None,
    cap: float = math.inf,
) -> Any:
    """Poll until ``predicate()`` is true (returned), or ``timeout`` wall s pass without a
    change of ``progress()``, or ``cap`` wall s pass in all (None returned)."""
    start = time.monotonic()
    deadline = start + timeout
    seen = progress() if progress else None
    while True:
        value = predicate()
        if value:
            return value
        if progress and (now := progress()) != seen:
            seen, deadline = now, time.monotonic() + timeout
        if time.monotonic() > min(deadline, start + cap):
            return None
        time.sleep(0.2)


class _Events:
    """events.jsonl read on as it grows (a line being written waits for the next read)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.events: list[dict[str, Any]] = []
        self._offset = 0

    def read(self) -> list[dict[str, Any]]:
        if self.path.exists():
            with self.path.open("rb") as fh:
                fh.seek(self._offset)
                data = fh.read()
            end = data.rfind(b"\n") + 1
            for line in data[:end].splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    self.events.append(json.loads(line))
            self._offset += end
        return self.events

    def first(self, predicate: Callable[[dict[str, Any]], bool]) -> dict[str, Any] | None:
        return next((e for e in self.read() if predicate(e)), None)

    def progress(self) -> int:
        return sum(e.get("event") not in NOT_PROGRESS for e in self.read())


def check_logs(run_dir: Path, before: dict[str, int] | None = None) -> tuple[int, list[str]]:
    """Lines lost from a run directory's logs, and what else is wrong with them. ``before``:
    the lines each file had when an earlier ground station process of the run was killed
    (its own ``run_end`` count then covers only what the last process wrote)."""
    lost, problems = 0, []
    lines: dict[str, int] = {}
    last: dict[str, Any] | None = None
    for name in ("events.jsonl", "tags.jsonl", "network.jsonl"):
        path = run_dir / name
        if not path.exists():
            problems.append(f"{name} missing")
            continue
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            problems.append(f"{name} ends mid-line")
        count = 0
        for line in data.splitlines():
            count += 1
            try:
                record = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                lost += 1
                problems.append(f"{name} line {count} does not parse")
                continue
            if name == "events.jsonl":
                last = record
        lines[name] = count
    if last is None or last.get("event") != "run_end":
        problems.append("events.jsonl does not end with run_end")
        lost += 1  # at least that line
    else:
        for name, written in (last.get("lines_written") or {}).items():
            earlier = (before or {}).get(name, 0)
            present = lines.get(name, 0) - (name == "events.jsonl") - earlier  # run_end too
            if present != written:
                lost += max(0, written - present)
                problems.append(f"{name}: {present} lines, {written} written")
        if not last.get("lines_written"):
            problems.append("run_end has no lines_written")
    try:
        json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        problems.append(f"summary.json: {exc}")
    return lost, problems


@dataclass
class _EndedRun:
    """What a MAVLink run left behind: the simulator's final vehicles and links, the GCS's
    summary, and the check of its logs."""

    vehicles: list[dict[str, Any]]
    links: list[dict[str, Any]]
    summary: dict[str, Any]
    log_lines_lost: int
    log_problems: list[str]

    def fields(self) -> dict[str, Any]:
        """The row's fields every MAVLink run has alike."""
        airborne = [v["sysid"] for v in self.vehicles if v["armed"] or v["position"][2] > 0.02]
        return {
            "airborne_at_exit": len(airborne) if self.vehicles else None,
            "flying_at_end": None,
            "airborne_sysids": airborne,
            **_collisions(self.summary, self.vehicles),
            "hazard_incursions": 0,
            "log_lines_lost": self.log_lines_lost,
            "log_problems": self.log_problems,
        }


def _end_run(
    sim: subprocess.Popen, stats_path: Path, run_dir: Path, before: dict[str, int] | None = None
) -> _EndedRun:
    """Stop the simulator (it writes its final state), then read that state, the GCS's
    summary and its logs (``before``: the line counts of a killed first GCS)."""
    stats: dict[str, Any] = {}
    _stop(sim, signal.SIGTERM, 60)
    with contextlib.suppress(OSError, json.JSONDecodeError):
        stats = json.loads(stats_path.read_text())
    lost, problems = check_logs(run_dir, before)
    summary: dict[str, Any] = {}
    with contextlib.suppress(OSError, json.JSONDecodeError):
        summary = json.loads((run_dir / "summary.json").read_text())
    return _EndedRun(stats.get("vehicles", []), stats.get("links", []), summary, lost, problems)


def _collisions(summary: dict[str, Any], vehicles: list[dict[str, Any]]) -> dict[str, int]:
    """Collisions of a MAVLink run by the simulator's truth: its wall contacts and its
    UAV-UAV contact pairs (each vehicle of a pair counts it). ``gcs_collisions`` is what the
    GCS counted on the positions it was told, which a lossy link leaves stale: one frame of
    two vehicles 0.49 m apart by their last reports (0.5 m is a contact), none in truth."""
    walls = sum(int(v.get("collisions", 0)) for v in vehicles)
    pairs = sum(int(v.get("uav_contacts", 0)) for v in vehicles) // 2
    return {
        "collisions": walls + pairs,
        "sim_wall_contacts": walls,
        "sim_uav_contacts": pairs,
        "gcs_collisions": int(summary.get("collisions", 0)),
    }


def run_mavlink(run: Run, folder: Path) -> dict[str, Any]:
    """One MAVLink run's row. Never raises: a failure is a row, its processes stopped."""
    return _guarded(_run_mavlink, run, folder)


def _guarded(
    body: Callable[[Run, Path, list[subprocess.Popen]], dict[str, Any]], run: Run, folder: Path
) -> dict[str, Any]:
    """``body``'s row, or a failed row if it raises; every process it started is stopped."""
    folder.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    try:
        return body(run, folder, procs)
    except Exception as exc:
        return _row(run, status="failed", error=f"{type(exc).__name__}: {exc}", folder=str(folder))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _start(cmd: list[object], log: Path, procs: list[subprocess.Popen]) -> subprocess.Popen:
    with log.open("w") as out:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [str(c) for c in cmd], cwd=REPO_ROOT, env=_env(), stdin=subprocess.DEVNULL,
            stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    procs.append(proc)
    return proc


def _start_sim(
    run: Run, folder: Path, procs: list[subprocess.Popen], port: int, *faults: object
) -> subprocess.Popen:
    """``sim_vehicle`` for a MAVLink run (its vehicles, 20 % loss, the UWB console, sending to
    ``port``) with ``faults`` options; returned once its fleet file is written."""
    p = run.params
    fleet = folder / "fleet.yaml"
    sim = _start(
        [
            sys.executable, "-m", "sim_vehicle", "--count", p["vehicles"], "--scenario",
            run.scenario, "--speedup", SPEEDUP, "--seed", run.seed, "--uwb", "tcp:0",
            "--url", f"udpout:127.0.0.1:{port}", "--loss", p["loss"], *faults,
            "--write-fleet", fleet, "--stats-json", folder / "sim_stats.json",
        ],
        folder / "sim_vehicle.log", procs,
    )  # fmt: skip
    if not _wait(lambda: fleet.exists() or sim.poll() is not None, 120) or sim.poll() is not None:
        raise RuntimeError(f"sim_vehicle did not start: {(folder / 'sim_vehicle.log').read_text()}")
    return sim


def _stop(proc: subprocess.Popen, sig: int, timeout: float) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return -9
    return proc.returncode


def _run_mavlink(run: Run, folder: Path, procs: list[subprocess.Popen]) -> dict[str, Any]:
    import yaml

    p = run.params
    fleet, stats_path, run_dir = folder / "fleet.yaml", folder / "sim_stats.json", folder / "run"
    sim = _start_sim(
        run, folder, procs, _free_udp_port(), "--flap", p["flap"], "--uwb-silence", "station@usr1"
    )
    doc = yaml.safe_load(fleet.read_text())
    doc["uwb"] = dict(doc["uwb"]) | {"station_silent_s": STATION_SILENT_S}
    fleet.write_text(yaml.safe_dump(doc, sort_keys=False))
    gcs = _start(
        [
            sys.executable, "-m", "gcs", "run", "--fleet", fleet, "--out", run_dir,
            "--view", "lines", "--time-limit", MAVLINK_TIME_LIMIT_S,
        ],
        folder / "gcs.log", procs,
    )  # fmt: skip
    events = _Events(run_dir / "events.jsonl")
    notes: list[str] = []

    def gcs_event(
        predicate: Callable[[dict[str, Any]], bool], cap: float
    ) -> dict[str, Any] | bool | None:
        """The event, True if the GCS exited first, None if the wait ran out."""
        return _wait(
            lambda: events.first(predicate) or gcs.poll() is not None,
            WAIT_S,
            events.progress,
            cap,
        )

    first = gcs_event(lambda e: e["event"] == "deployed", DEPLOY_CAP_S)
    retired = again = None
    parked: set[int] = set()
    if isinstance(first, dict):
        parked = {e["sysid"] for e in events.read() if e["event"] == "spare_parked"}
        sim.send_signal(signal.SIGUSR1)  # a flown station's module goes off
        retired = gcs_event(
            lambda e: e["event"] == "station_retired" and e["source"] == "gcs", RETIRE_CAP_S
        )
        if isinstance(retired, dict):
            t_retired = retired["t"]
            again = gcs_event(
                lambda e: e["event"] == "deployed" and e["t"] > t_retired, REPAIR_CAP_S
            )
            if not isinstance(again, dict):
                notes.append("not deployed again")
        else:
            # The simulator silences the first vehicle that came to rest after flying: one
            # that failed and was landed is no station, and nothing is retired.
            off = re.search(
                r"UWB module of sysid (\d+) off", (folder / "sim_vehicle.log").read_text()
            )
            victim = off.group(1) if off else "none"
            notes.append(f"no station retired (module off: sysid {victim})")
    else:
        notes.append("never deployed")
    code = _stop(gcs, signal.SIGINT, WAIT_S)  # stops a run still positioning tags
    end = _end_run(sim, stats_path, run_dir)
    summary = end.summary
    if not end.vehicles:
        notes.append("no simulator stats: vehicles' final state unknown")
    restored = summary.get("los3_fraction") == 1.0 and bool(summary.get("localizable"))
    restore_s = None
    if isinstance(retired, dict):
        covered = [
            e["t"]
            for e in events.read()
            if e["event"] == "cover_complete" and e["t"] > retired["t"]
        ]
        restore_s = round(covered[0] - retired["t"], 2) if restored and covered else None
        restored = restored and bool(covered)
    recoverable = restored or bool(parked)
    reason = None
    if not restored:
        reason = "; ".join(
            [*notes, f"los3 {summary.get('los3_fraction')}, spares parked {len(parked)}"]
        )
    links = end.links
    return _row(
        run,
        status="ok",
        recoverable=recoverable,
        restored=restored,
        restore_s=restore_s,
        **end.fields(),
        reason=reason,
        gcs_exit=code,
        retired_sysid=retired["sysid"] if isinstance(retired, dict) else None,
        deployed_at_s=first["t"] if isinstance(first, dict) else None,
        deployed_again_at_s=again["t"] if isinstance(again, dict) else None,
        spares_parked=len(parked),
        relaunched=summary.get("relaunched"),
        stations=summary.get("base_stations"),
        los3_fraction=summary.get("los3_fraction"),
        packets_flapped=sum(k.get("flapped_tx", 0) + k.get("flapped_rx", 0) for k in links),
        packets_lost=sum(k.get("lost_tx", 0) + k.get("lost_rx", 0) for k in links),
        folder=str(folder),
    )


# ----- the table ---------------------------------------------------------------------------
def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def table_rows(rows: list[dict[str, Any]], resume: bool) -> list[dict[str, Any]]:
    """One line per (kind, mix), then the totals per kind and overall; gcs_restart as not run."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(f"{row['kind']}: {row['mix']}", []).append(row)
    lines = [_summarise(name, group) for name, group in groups.items()]
    for kind in dict.fromkeys(r["kind"] for r in rows):
        lines.append(_summarise(f"{kind}: all", [r for r in rows if r["kind"] == kind]))
    lines.append(_summarise("total", rows))
    for name, how in MAVLINK_FAULTS.items():  # fault kinds not written yet: said, not hidden
        if how is not None:
            continue
        note = (
            "not run (gcs run --resume exists; bench_faults.run_gcs_restart not written)"
            if resume
            else "not run (gcs run --resume not available)"
        )
        lines.append({"row": f"mavlink: {name}", "runs": 0, "note": note})
    return lines


def _summarise(name: str, group: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in group if r["status"] == "ok"]
    recoverable = [r for r in ok if r["recoverable"]]
    restored = [r for r in recoverable if r["restored"]]
    times = [r["restore_s"] for r in restored if r["restore_s"] is not None]
    lost = [r["log_lines_lost"] for r in ok if r.get("log_lines_lost") is not None]
    airborne = [r["airborne_at_exit"] for r in ok if r["kind"] == "mavlink"]
    flying = [r["flying_at_end"] for r in ok if r["kind"] == "headless"]
    return {
        "row": name,
        "runs": len(group),
        "failed": len(group) - len(ok),
        "recoverable": len(recoverable),
        "restored": len(restored),
        "restored_fraction": round(len(restored) / len(recoverable), 4) if recoverable else None,
        "restore_median_s": round(statistics.median(times), 2) if times else None,
        "restore_max_s": max(times) if times else None,
        "airborne_at_exit": sum(a for a in airborne if a is not None),
        "airborne_unknown": sum(a is None for a in airborne),
        "exits": len(airborne),  # runs with an exit (MAVLink)
        "flying_at_end": sum(flying),
        "unsettled_runs": sum(f > 0 for f in flying),
        "collisions": sum(r["collisions"] for r in ok),
        "hazard_incursions": sum(r.get("hazard_incursions", 0) for r in ok),
        "log_lines_lost": sum(lost) if lost else None,
        "unrecoverable": len(ok) - len(recoverable),
        "not_restored": len(recoverable) - len(restored),
    }


def format_table(lines: list[dict[str, Any]]) -> str:
    head = (
        f"{'fault mix':<46} {'runs':>4} {'recov':>5} {'restored':>12} {'restore s':>12} "
        f"{'airb':>4} {'fly':>4} {'coll':>4} {'incur':>5} {'lost':>4} {'unrec':>5} {'fail':>4}"
    )
    out = [head, "-" * len(head)]
    for line in lines:
        if "note" in line:
            out.append(f"{line['row']:<46} {line['note']}")
            continue
        share = line["restored_fraction"]
        restored = f"{line['restored']}/{line['recoverable']}" + (
            f" {100 * share:.0f}%" if share is not None else ""
        )
        times = f"{_fmt(line['restore_median_s'])}/{_fmt(line['restore_max_s'])}"
        lost = "-" if line["log_lines_lost"] is None else line["log_lines_lost"]
        airborne = (
            str(line["airborne_at_exit"]) + ("?" if line["airborne_unknown"] else "")
            if line["exits"]
            else "-"
        )
        flying = str(line["flying_at_end"]) if line["exits"] < line["runs"] else "-"
        if line["row"] in ("total",) or line["row"].endswith(": all"):
            out.append("-" * len(head))
        out.append(
            f"{line['row']:<46} {line['runs']:>4} {line['recoverable']:>5} {restored:>12} "
            f"{times:>12} {airborne:>4} {flying:>4} {line['collisions']:>4} "
            f"{line['hazard_incursions']:>5} "
            f"{lost!s:>4} {line['unrecoverable']:>5} {line['failed']:>4}"
        )
    out.append(
        "restored: of the recoverable runs; restore s: median/max simulated s from the last "
        "fault to the cover complete again; airb: vehicles airborne at exit (MAVLink); fly: "
        "vehicles still flying when a headless run stopped at its time limit (no exit there); "
        "coll: collisions; incur: hazard incursions; lost: log lines lost (MAVLink); unrec: "
        "unrecoverable runs; fail: runs that raised"
    )
    return "\n".join(out)


def failures(rows: list[dict[str, Any]]) -> list[str]:
    """A line for every run that failed, was not restored, left a vehicle up or lost data."""
    out = []
    for r in rows:
        what = f"{r['kind']} {r['scenario']} seed {r['seed']} [{r['mix']}] {r['params']}"
        if r["status"] != "ok":
            out.append(f"FAILED {what}: {r['error']}")
            continue
        if not r["restored"]:
            verdict = "not restored" if r["recoverable"] else "unrecoverable"
            out.append(f"{verdict} {what}: {r['reason']}; shortfall {r.get('shortfall')}")
        if r["airborne_at_exit"]:
            out.append(f"AIRBORNE AT EXIT {what}: {r['airborne_at_exit']} {r['airborne_sysids']}")
        if r["flying_at_end"]:
            out.append(f"FLYING AT THE TIME LIMIT {what}: {r['flying_at_end']}")
        if r["collisions"] or r.get("hazard_incursions"):
            out.append(
                f"COLLISIONS {what}: {r['collisions']}, incursions {r.get('hazard_incursions')}"
            )
        if r.get("gcs_collisions", 0) > r["collisions"]:
            out.append(
                f"gcs-counted contacts {what}: {r['gcs_collisions']} on reported positions, "
                f"{r['collisions']} in the simulator's truth"
            )
        if r.get("log_lines_lost") or r.get("log_problems"):
            out.append(f"LOG {what}: {r['log_lines_lost']} lost; {r.get('log_problems')}")
    return out


REASON_CLASSES = (  # phrase of a reason -> its class, first match wins
    (" 0 vehicles left", "fleet exhausted: more stations needed, 0 vehicles left"),
    ("vehicles left", "more stations needed than vehicles left, some still flying"),
    ("no localisable site", "free cells out of reach of any localisable site"),
    ("not localisable in truth", "covered, not localisable in truth (a station sees < 3 earlier)"),
    ("cells short in truth", "covered on the belief map, cells short in truth"),
    ("not yet landed", "a station still needed, not landed when the run ended"),
)


def reason_class(reason: str | None) -> str:
    for phrase, name in REASON_CLASSES:
        if reason and phrase in reason:
            return name
    return f"other: {reason}"


def reasons(rows: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Runs not restored, by reason class: unrecoverable ones and recoverable ones apart."""
    out: dict[str, dict[str, int]] = {"unrecoverable": {}, "recoverable, not restored": {}}
    for r in rows:
        if r["status"] != "ok" or r["restored"]:
            continue
        side = out["recoverable, not restored" if r["recoverable"] else "unrecoverable"]
        name = f"{r['kind']}: {reason_class(r['reason'])}"
        side[name] = side.get(name, 0) + 1
    return out


def acceptance(lines: list[dict[str, Any]], runs: int) -> dict[str, bool]:
    """Issue 14's acceptance on the table; ``runs``: how many the campaign drew."""
    total = next(line for line in lines if line["row"] == "total")
    headless = next((line for line in lines if line["row"] == "headless: all"), None)
    share = total["restored_fraction"]
    verdicts = {
        "every run accounted for (a row each, none failed)": total["runs"] == runs
        and total["failed"] == 0,
        "0 vehicles airborne at exit": total["airborne_at_exit"] == 0
        and total["airborne_unknown"] == 0,
        "0 collisions": total["collisions"] == 0,
        "0 log lines lost": not total["log_lines_lost"],
        f"cover restored in >= {RESTORED_TARGET:.0%} of recoverable runs": share is not None
        and share >= RESTORED_TARGET,
    }
    if headless is not None and headless["runs"] >= ACCEPTANCE_RUNS:  # else a smoke run
        verdicts[f">= {ACCEPTANCE_RUNS} headless runs"] = True
    return verdicts


# ----- the command -------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m bench faults",
        description=__doc__.split("\n\n")[0],
        epilog="The campaign, scoring and table: bench/bench_faults.py's docstring.",
    )
    p.add_argument(
        "--runs", type=int, default=None, help=f"headless runs (default {HEADLESS_RUNS})"
    )
    p.add_argument(
        "--mavlink-runs", type=int, default=None, help=f"MAVLink runs (default {MAVLINK_RUNS})"
    )
    p.add_argument("--seed", type=int, default=14, help="the campaign's seed (default 14)")
    p.add_argument("--scenario", default=None, help="headless floor (default paper)")
    p.add_argument("--uavs", type=int, help="headless fleet size (default: the scenario's)")
    p.add_argument(
        "--mavlink-vehicles", type=int, default=10, help="vehicles per MAVLink run (default 10)"
    )
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="headless processes (0: here)"
    )
    p.add_argument(
        "--restart-runs",
        type=int,
        default=None,
        help=f"MAVLink runs with the GCS killed and resumed (default {RESTART_RUNS})",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: 4 headless runs, 1 MAVLink run",
    )
    p.add_argument("--out", type=Path, help="write campaign.json and campaign.csv here")
    p.add_argument("--json", type=Path, help="also write the table's figures as JSON here")
    return p


@dataclass
class Settings:
    runs: int
    mavlink_runs: int
    seed: int
    scenario: str
    uavs: int | None
    mavlink_vehicles: int
    workers: int
    restart_runs: int = 0


def settings_of(args: argparse.Namespace) -> Settings:
    quick = args.quick
    return Settings(
        runs=args.runs if args.runs is not None else (4 if quick else HEADLESS_RUNS),
        mavlink_runs=args.mavlink_runs
        if args.mavlink_runs is not None
        else (1 if quick else MAVLINK_RUNS),
        seed=args.seed,
        scenario=args.scenario or "paper",
        uavs=args.uavs,
        mavlink_vehicles=args.mavlink_vehicles,
        workers=args.workers,
        restart_runs=args.restart_runs
        if args.restart_runs is not None
        else (0 if quick else RESTART_RUNS),
    )


def campaign(settings: Settings, out: Path | None = None) -> dict[str, Any]:
    """Draw and run the campaign; print progress, the table and every failure."""
    start = time.perf_counter()
    runs = draw_campaign(
        settings.runs, settings.mavlink_runs, settings.seed, settings.scenario,
        settings.uavs, settings.mavlink_vehicles, settings.restart_runs,
    )  # fmt: skip
    headless = [r for r in runs if r.kind == "headless"]
    mavlink = [r for r in runs if r.kind == "mavlink"]
    total = len(runs)
    done = [0]

    def report(row: dict[str, Any]) -> None:
        done[0] += 1
        verdict = (
            f"failed: {row['error']}"
            if row["status"] != "ok"
            else ("restored" if row["restored"] else "NOT restored")
            + (f" in {row['restore_s']} s" if row.get("restore_s") is not None else "")
            + ("" if row["recoverable"] else " (unrecoverable)")
        )
        print(
            f"[{done[0]}/{total}] {row['kind']} {row['scenario']} seed {row['seed']} "
            f"{row['mix']}: {verdict}",
            flush=True,
        )

    print(
        f"fault campaign: {len(headless)} headless runs on {settings.scenario} "
        f"({settings.workers} workers), {len(mavlink)} MAVLink runs on small, seed "
        f"{settings.seed}",
        flush=True,
    )
    rows = run_headless_pool(headless, settings.workers, report)
    headless_wall = time.perf_counter() - start
    resume = gcs_resume_available()
    with contextlib.ExitStack() as stack:
        base = out / "mavlink" if out else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for run in mavlink:  # one at a time: each runs in real time on the shared cores
            runner = run_gcs_restart if "gcs_restart" in run.mix else run_mavlink
            row = runner(run, base / f"run{run.index:03d}-seed{run.seed}")
            report(row)
            rows.append(row)
    wall = time.perf_counter() - start
    lines = table_rows(rows, resume)
    print()
    print(format_table(lines))
    problems = failures(rows)
    why = reasons(rows)
    for side, counts in why.items():
        print(f"\n{side}, by reason:")
        for name, count in sorted(counts.items(), key=lambda kv: -kv[1]) or [("none", 0)]:
            print(f"  {count:>4}  {name}")
    print(f"\nruns not restored, unrecoverable, failed or with a finding ({len(problems)}):")
    for line in problems or ["none"]:
        print(f"  {line}")
    verdicts = acceptance(lines, len(runs))
    print("\nacceptance:")
    for what, ok in verdicts.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {what}")
    print(f"\nwall time {wall:.0f} s (headless {headless_wall:.0f} s)", flush=True)
    document = {
        "settings": asdict(settings),
        "gcs_resume_available": resume,
        "mavlink_faults": MAVLINK_FAULTS,
        "table": lines,
        "not_restored_by_reason": why,
        "acceptance": verdicts,
        "wall_time_s": round(wall, 1),
        "headless_wall_time_s": round(headless_wall, 1),
        "runs": rows,
    }
    if out:
        write_outputs(document, out)
    return document


def write_outputs(document: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps(document, indent=2, default=str) + "\n")
    rows = document["runs"]
    names: list[str] = []
    for row in rows:
        names += [k for k in row if k not in names]
    with (out / "campaign.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {
                    k: json.dumps(v) if isinstance(v, dict | list) else ("" if v is None else v)
                    for k, v in row.items()
                }
            )
    print(f"wrote {out / 'campaign.json'} and {out / 'campaign.csv'}", file=sys.stderr)


def figures_of(document: dict[str, Any]) -> dict[str, object]:
    """The table as bench figures (``python -m bench`` prints these)."""
    figures: dict[str, object] = {}
    for line in document["table"]:
        if "note" in line:
            figures[line["row"]] = line["note"]
            continue
        figures[f"{line['row']}: runs, recoverable, restored"] = (
            f"{line['runs']}, {line['recoverable']}, {line['restored']}"
        )
        figures[f"{line['row']}: restore median/max (s)"] = (
            f"{_fmt(line['restore_median_s'])}/{_fmt(line['restore_max_s'])}"
        )
        figures[f"{line['row']}: airborne at exit, flying at end, collisions, lines lost"] = (
            f"{line['airborne_at_exit']}, {line['flying_at_end']}, {line['collisions']}, "
            f"{line['log_lines_lost']}"
        )
    figures["acceptance"] = all(document["acceptance"].values())
    figures["wall time (s)"] = document["wall_time_s"]
    return figures


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    settings = settings_of(args)
    if min(settings.runs, settings.mavlink_runs, settings.restart_runs, settings.workers) < 0:
        print("python -m bench faults: counts must be >= 0", file=sys.stderr)
        return 2
    document = campaign(settings, args.out)
    if args.json:
        args.json.write_text(json.dumps(figures_of(document), indent=2, default=str) + "\n")
    return 0 if all(document["acceptance"].values()) else 1


def run() -> dict[str, object]:
    """``python -m bench`` (every benchmark): the default campaign."""
    return figures_of(campaign(settings_of(build_parser().parse_args([]))))


if __name__ == "__main__":
    sys.exit(main())
