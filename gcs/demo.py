"""The paper scenario end to end over real MAVLink: simulated vehicles flown by `gcs run`.

Starts one `sim_vehicle` process with the scenario's UAVs (78 for `paper`, PX4 flavour by
default) on one UDP link on 127.0.0.1, with its simulated UWB console and a firefighter tag
walking through the floor; waits for its fleet file; runs `gcs run --exit-when-deployed`
against it in real time (or --speedup K); then prints the summary and draws the report
figures into the run directory. The simulator runs in its own session, so Ctrl-C reaches the
ground station (which lands the fleet) and not the vehicles; it is stopped on every way out.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from sim_vehicle.world import load_world, read_scenario_file

FLEET_WAIT_S = 120.0
# A firefighter's walk through the paper floor, clear of its blocks (checked at start).
PAPER_WALK = [[8, 50], [40, 50], [56, 48], [56, 36], [20, 34], [3, 36], [3, 48]]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", help="bundled name or YAML file")
    parser.add_argument("--seed", type=int, default=1, help="start positions and faults")
    parser.add_argument("--out", type=Path, help="demo directory (default runs/demo-<time>)")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulated s per wall s")
    parser.add_argument("--flavor", choices=("px4", "ardupilot"), default="px4")
    parser.add_argument("--uavs", type=int, help="number of vehicles (default: the scenario's)")
    parser.add_argument(
        "--ideal",
        action="store_true",
        help="simulate no error sources: navigation without drift and the ideal UWB model "
        "(the paper's premise; docs/error_model.md, docs/navigation.md)",
    )
    parser.add_argument(
        "--view", choices=("auto", "live", "lines", "none"), default="auto", help="as gcs run"
    )
    from . import web

    web.add_arguments(parser)


def demo_scenario(ref: str, out: Path, ideal: bool = False) -> Path:
    """The scenario with a walking tag: the paper's standing tag is given PAPER_WALK;
    ``ideal``: with ``vehicle.nav_drift: none``."""
    raw, _label = read_scenario_file(ref)
    if ideal:
        raw = dict(raw)
        raw["vehicle"] = {**raw.get("vehicle", {}), "nav_drift": "none"}
    world = load_world(ref)
    if world.spec.name == "paper":
        path = np.array(PAPER_WALK, dtype=float)
        closed = np.vstack([path, path[:1]])
        clear = world.line_of_sight(closed[:-1], closed[1:]).all()
        if clear and world.is_free(path).all():
            raw = dict(raw)
            raw["tags"] = [{"node_id": 200, "path": PAPER_WALK, "speed_m_s": 1.0, "loop": True}]
    target = out / "scenario.yaml"
    target.write_text(yaml.safe_dump(raw, sort_keys=False))
    return target


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the simulator, before exec: SIGTERM it if the demo dies, even by SIGKILL (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _network_truth(summary_path: Path, summary: dict, stats_path: Path) -> None:
    """Score the final network solve against the simulator's true station positions (its
    stats file: evaluation only, the live GCS never saw them) into summary.json's
    ``network.truth``, and print it."""
    from .rundir import network_errors, write_json

    network = summary.get("network")
    if not network or not stats_path.exists():
        return
    stats = json.loads(stats_path.read_text())
    truth = {v["sysid"]: tuple(v["position"]) for v in stats.get("vehicles", [])}
    network["truth"] = network_errors(network, truth)
    write_json(summary_path, summary)
    scored = network["truth"]
    if scored is not None:
        print(
            f"gcs demo: network solve of {scored['stations']} free stations: RMSE "
            f"{scored['solved_rmse_m']} m against the truth (registered positions "
            f"{scored['registered_rmse_m']} m, predicted σ {scored['predicted_rmse_m']} m)",
            flush=True,
        )


def _cover_truth(summary_path: Path, summary: dict, stats_path: Path, run_dir: Path, world) -> None:
    """The cover on the stations' true positions (the simulator's stats: evaluation only),
    and the vehicles' navigation error at the end, into summary.json's ``truth``."""
    from . import metrics
    from .rundir import write_json

    stations_path = run_dir / "base_stations.json"
    if not stats_path.exists() or not stations_path.exists():
        return
    stats = json.loads(stats_path.read_text())
    truth = {v["sysid"]: v for v in stats.get("vehicles", [])}
    order = json.loads(stations_path.read_text())
    if not order or any(s["sysid"] not in truth for s in order):
        return
    true_xy = np.array([truth[s["sysid"]]["position"][:2] for s in order], dtype=float)
    registered = np.array([s["position"] for s in order], dtype=float)
    cover = metrics.cover_summary(world, true_xy)
    nav = [np.hypot(*v["nav_error_m"]) for v in truth.values() if "nav_error_m" in v]
    summary["truth"] = {
        "los3_fraction": cover["los3_fraction"],
        "localizable": cover["localizable"],
        "registered_rmse_m": round(float(np.sqrt(((registered - true_xy) ** 2).sum(1).mean())), 3),
        "wall_collisions": sum(v.get("collisions", 0) for v in truth.values()),
        "uav_contacts": sum(v.get("uav_contacts", 0) for v in truth.values()) // 2,
        "odometry_error_median_m": round(float(np.median(nav)), 3) if nav else None,
        "odometry_error_max_m": round(float(np.max(nav)), 3) if nav else None,
    }
    write_json(summary_path, summary)
    print(f"gcs demo: on the simulator's truth: {summary['truth']}", flush=True)


def run(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    scenario = demo_scenario(args.scenario, out, getattr(args, "ideal", False))
    world = load_world(scenario)
    count = args.uavs or world.spec.uavs
    port = _free_udp_port()
    fleet_file = out / "fleet.yaml"
    sim_log = out / "sim_vehicle.log"
    command = [
        sys.executable, "-m", "sim_vehicle", "--count", str(count), "--flavor", args.flavor,
        "--scenario", str(scenario), "--seed", str(args.seed),
        "--url", f"udpout:127.0.0.1:{port}", "--speedup", f"{args.speedup:g}",
        "--uwb", "tcp:0", "--uwb-base-rate", "2",
        "--write-fleet", str(fleet_file), "--stats-json", str(out / "sim_stats.json"),
    ] + (["--ideal"] if args.ideal else [])  # fmt: skip
    print(
        f"gcs demo: {count} simulated {args.flavor} vehicles on {world.spec.name}, "
        f"speedup {args.speedup:g}, in {out}",
        flush=True,
    )
    with open(sim_log, "w") as log:
        sim = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True, preexec_fn=_die_with_parent,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + FLEET_WAIT_S
        while not fleet_file.exists():
            if sim.poll() is not None:
                print(
                    f"gcs demo: sim_vehicle exited early:\n{sim_log.read_text()}", file=sys.stderr
                )
                return 2
            if time.monotonic() > deadline:
                print("gcs demo: sim_vehicle wrote no fleet file", file=sys.stderr)
                return 2
            time.sleep(0.1)
        from . import run_cli

        run_dir = out / "run"
        code = run_cli.run(
            argparse.Namespace(
                fleet=fleet_file,
                out=run_dir,
                allow_partial=False,
                exit_when_deployed=True,
                time_limit=None,
                view=args.view,
                web=args.web,
                no_web=args.no_web,
                web_token=args.web_token,
                web_rate=args.web_rate,
            )
        )
    finally:
        _stop(sim)
    if (run_dir / "run.json").exists():
        from .report import write_run_figures

        for path in write_run_figures(run_dir, run_dir):
            print(f"gcs demo: wrote {path}", flush=True)
    summary = run_dir / "summary.json"
    if summary.exists():
        data = json.loads(summary.read_text())
        _network_truth(summary, data, out / "sim_stats.json")
        _cover_truth(summary, data, out / "sim_stats.json", run_dir, world)
        tags = data.get("tags") or {}
        for tag, err in tags.items():
            for label, e in (("deployed", err["deployed"]), ("whole run", err)):
                if e is not None:
                    print(
                        f"gcs demo: tag {tag} ({label}): median error {e['median_error_m']} m, "
                        f"95 % {e['p95_error_m']} m over {e['estimates']} estimates",
                        flush=True,
                    )
    return code
