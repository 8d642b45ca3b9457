"""Reports: the figures of a deployment, from a simulation result or a recorded run.

``gcs report RUN_DIR`` draws, from a ``gcs run`` directory, the figures ``gcs simulate --out``
draws: deployment snapshots (flying UAVs and the stations registered by then, from
``trajectory.npz`` and the engine's ``station_registered`` events) and the final LOS cover map
against the scenario's ground truth, plus each tag's tracked path (``tags.jsonl``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_vehicle.world import World

from . import figures
from .deployment import AIRBORNE
from .rundir import load_jsonl


def write_simulation_figures(world: World, result, out: Path) -> list[Path]:
    """Fig. 2-style snapshots and the final LOS cover map of a ``gcs simulate`` result."""
    out.mkdir(parents=True, exist_ok=True)
    airborne = {p.value for p in AIRBORNE}
    panels = []
    for snap in result.snapshots:
        flying = np.array([phase in airborne for phase in snap.phases], dtype=bool)
        panels.append((snap.t, snap.positions[flying], snap.stations))
    relay = result.engine.params.relay_distance_m
    name = world.spec.name
    return [
        figures.snapshot_figure(world, panels, relay, out / f"{name}_deployment.png"),
        figures.cover_map_figure(world, result.base_stations, out / f"{name}_los_cover.png"),
    ]


# ----- `gcs report RUN_DIR`: the same figures from a recorded `gcs run` ------------------------


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a gcs run directory")
    parser.add_argument("--out", type=Path, help="where to write figures (default RUN_DIR)")
    from . import web

    web.add_arguments(parser, live=False)
    parser.add_argument("--screenshot", type=Path, metavar="PNG", help="photograph the replay")
    parser.add_argument("--at", type=float, metavar="T", help="with --screenshot: engine time, s")


def run(args) -> int:
    import sys

    if args.web is not None or args.screenshot is not None:
        from .web.replay import serve_replay

        return serve_replay(args)
    try:
        paths = write_run_figures(args.run_dir, args.out or args.run_dir)
    except RunDirError as exc:
        print(f"gcs report: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(f"wrote {path}")
    return 0


TRACK_GAP_S = 1.0  # a tag track is drawn in pieces where estimates stop for this long


class RunDirError(ValueError):
    """A run directory that lacks what the report needs."""


def _stations_over_time(events: list[dict]) -> list[tuple[float, tuple[float, float]]]:
    return [
        (float(e["engine_t"]), (float(e["position"][0]), float(e["position"][1])))
        for e in events
        if e.get("source") == "engine" and e.get("event") == "station_registered"
    ]


def write_run_figures(run_dir: Path, out: Path) -> list[Path]:
    """Fig. 2-style snapshots, the final LOS cover map and the tag track of a recorded run."""
    import json

    from sim_vehicle.world import load_world

    from .simulate import SNAPSHOT_TIMES

    run_dir = Path(run_dir)
    try:
        info = json.loads((run_dir / "run.json").read_text())
        events = load_jsonl(run_dir / "events.jsonl")
    except (OSError, ValueError) as exc:
        raise RunDirError(f"{run_dir}: not a gcs run directory ({exc})") from None
    world = load_world(info["scenario"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = world.spec.name
    stations_t = _stations_over_time(events)
    stations = np.array([p for _, p in stations_t]).reshape(-1, 2)
    paths = []
    relay = _relay_distance(world)
    trajectory = run_dir / "trajectory.npz"
    if trajectory.exists():
        data = np.load(trajectory)
        t, pos, phase = data["t"], data["position"], data["phase"]
        names = [str(n) for n in data["phase_names"]]
        airborne = np.array([n in {p.value for p in AIRBORNE} for n in names])
        times = [s for s in SNAPSHOT_TIMES if s <= t[-1]] + [float(t[-1])]
        panels = []
        for ts in times:
            k = int(np.argmin(np.abs(t - ts)))
            flying = airborne[phase[k]] & (pos[k, :, 2] > 0.1)
            landed = np.array([p for tr, p in stations_t if tr <= t[k] + 1e-6]).reshape(-1, 2)
            panels.append((float(t[k]), pos[k, flying, :2].astype(float), landed))
        paths.append(figures.snapshot_figure(world, panels, relay, out / f"{name}_deployment.png"))
    paths.append(figures.cover_map_figure(world, stations, out / f"{name}_los_cover.png"))
    tags = run_dir / "tags.jsonl"
    if tags.exists() and tags.stat().st_size:
        paths.append(_tag_figure(world, tags, stations, out / f"{name}_tags.png"))
    return paths


def _relay_distance(world: World) -> float:
    from .scenario import mission_of

    return mission_of(world).law.relay_distance_m


def _tag_figure(world: World, tags: Path, stations: np.ndarray, path: Path) -> Path:
    """Each tag's tracked path over the floor, and its scripted path where the scenario has it."""
    import matplotlib.pyplot as plt

    tracks: dict[int, list[tuple[float, float, float]]] = {}
    for rec in load_jsonl(tags):
        if rec.get("x") is not None:
            tracks.setdefault(rec["tag"], []).append((rec["module_time_s"], rec["x"], rec["y"]))
    fig, ax = plt.subplots(figsize=(7, 6))
    figures.draw_deployment(ax, world, np.zeros((0, 2)), stations, 0.0, "tag positions")
    scripted = {t.node_id: t for t in world.spec.tags}
    for k, (tag, points) in enumerate(sorted(tracks.items())):
        txy = np.array(points)
        pieces = np.split(txy[:, 1:], np.flatnonzero(np.diff(txy[:, 0]) > TRACK_GAP_S) + 1)
        for m, xy in enumerate(pieces):  # the tag was out of the stations' reach in between
            ax.plot(
                xy[:, 0], xy[:, 1], lw=0.8, color=f"C{k}", label=None if m else f"tag {tag} tracked"
            )
        if tag in scripted:
            path_xy = np.array(scripted[tag].path + scripted[tag].path[:1])
            ax.plot(path_xy[:, 0], path_xy[:, 1], "k--", lw=0.8, label=f"tag {tag} walked")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
