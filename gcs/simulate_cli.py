"""Run the deployment law headless on point-mass multirotors and score it against ground truth.

One seed prints the JSON summary (and writes it with --json, figures with --out). A sweep
(--seeds A-B, and --scenario A,B for several floors) runs every seed on Dask distributed
(``gcs.sweep``): a LocalCluster of --workers processes by default, --scheduler tcp://HOST:8786
for a running cluster, --workers 0 in this process. It prints min, median and max of each
numeric metric per scenario and the seeds that failed for good (retried first, never dropped);
--json then holds every run and the statistics; --out DIR writes the table (sweep.csv, and
sweep.parquet with pyarrow: one row per scenario and seed, every summary key) and the
distribution plot (sweep.png).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from sim_vehicle.world import load_world


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        default="paper",
        help="bundled name or YAML file (a sweep takes several, comma-separated)",
    )
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    seeds.add_argument("--seeds", metavar="A-B", type=_seed_range, help="sweep seeds A..B")
    parser.add_argument("--uavs", type=int, help="number of UAVs (default: the scenario's)")
    parser.add_argument(
        "--ideal", action="store_true", help="no error sources (navigation without drift)"
    )
    parser.add_argument(
        "--proximity-sectors",
        metavar="P",
        type=int,
        help="report obstacles as P proximity wedges, the least range in each (8: ArduPilot's "
        "DISTANCE_SENSOR sectors), not the scenario's ray scan",
    )
    faults = parser.add_argument_group("faults (seeded by the run's seed)")
    faults.add_argument(
        "--retire-stations",
        metavar="K",
        type=int,
        default=0,
        help="retire K random base stations at once; the engine repairs the cover",
    )
    faults.add_argument(
        "--retire-at",
        metavar="SECONDS|deployed",
        type=_retire_time,
        default=None,
        help="when: a simulated time, or 'deployed' (default: once the cover is complete)",
    )
    faults.add_argument(
        "--lose-fraction",
        metavar="F",
        type=float,
        default=0.0,
        help="lose this share of the fleet at random times (each lands where it is, for good)",
    )
    faults.add_argument(
        "--lose-within",
        metavar="SECONDS",
        type=float,
        default=60.0,
        help="loss times are uniform on (--lose-after, SECONDS] of simulated time (default 60)",
    )
    faults.add_argument(
        "--lose-after",
        metavar="SECONDS",
        type=float,
        default=0.0,
        help="no vehicle is lost before this simulated time (default 0)",
    )
    parser.add_argument(
        "--hazard",
        metavar="X0,Y0,X1,Y1@T",
        type=_hazard,
        action="append",
        default=[],
        help="declare the rectangle [X0, X1] × [Y0, Y1] (m) a hazard zone at T s of simulated "
        "time (repeatable; added to the scenario's hazards)",
    )
    parser.add_argument("--json", metavar="PATH", type=Path, help="write the summary as JSON")
    parser.add_argument(
        "--out", metavar="DIR", type=Path, help="write figures (a sweep: table and plot) to DIR"
    )
    parser.add_argument(
        "--workers",
        "--jobs",
        dest="workers",
        type=int,
        default=os.cpu_count() or 1,
        help="sweep: LocalCluster worker processes (default: one per core; 0: this process)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="sweep: run on this Dask scheduler (tcp://HOST:8786) instead of a LocalCluster",
    )
    parser.add_argument(
        "--retries",
        type=int,
        default=2,
        help="sweep: attempts beyond the first for a seed that fails or loses its worker",
    )


def _retire_time(text: str) -> float | None:
    if text == "deployed":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is neither seconds nor 'deployed'") from None


def _faults(args: argparse.Namespace):
    from .simulate import Faults

    return Faults(
        args.retire_stations, args.retire_at, args.lose_fraction, args.lose_within, args.lose_after
    )


def _hazard(text: str):
    from sim_vehicle.world import HazardSpec

    from .hazard import parse_rectangle

    try:
        vertices, t = parse_rectangle(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    (x0, y0), _, (x1, y1), _ = vertices
    return HazardSpec(at_s=t, rect=(x0, y0, x1, y1), name=f"--hazard {text}")


def _seed_range(text: str) -> list[int]:
    try:
        lo, _, hi = text.partition("-")
        first, last = int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a range like 1-20") from None
    if last < first:
        raise argparse.ArgumentTypeError(f"'{text}': the range ends before it starts")
    return list(range(first, last + 1))


def _world(args: argparse.Namespace, ref: str):
    world = load_world(ref)
    if getattr(args, "ideal", False):
        from .simulate import ideal_world

        world = ideal_world(world)
    if getattr(args, "hazard", None):
        from sim_vehicle.world import World

        spec = world.spec
        hazards = [*spec.hazards, *args.hazard]
        world = World(spec.model_copy(update={"hazards": hazards}), world.label)
    return world


def run(args: argparse.Namespace) -> int:
    if args.seeds:
        worlds = [_world(args, ref) for ref in args.scenario.split(",")]  # validate first
        return _sweep(args, worlds)
    world = _world(args, args.scenario)  # validate before any work
    result = _simulate_with_progress(
        world, args.seed, args.uavs, args.proximity_sectors, _faults(args)
    )
    summary = result.summary
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    if args.out:
        from .report import write_simulation_figures

        for path in write_simulation_figures(world, result, args.out):
            print(f"wrote {path}", file=sys.stderr)
    done = summary.get("cover_restored", summary["completion_time_s"] is not None)
    return 0 if done else 1


def _simulate_with_progress(
    world, seed: int, uavs: int | None, proximity: int | None = None, faults=None
):
    from .simulate import simulate

    columns = (
        TextColumn(f"{world.spec.name} seed {seed}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s simulated"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, transient=True, disable=not sys.stderr.isatty()) as progress:
        task = progress.add_task("sim", total=world.spec.time_limit_s)
        return simulate(
            world,
            seed=seed,
            uavs=uavs,
            progress=lambda t, _: progress.update(task, completed=t),
            proximity_sectors=proximity,
            faults=faults,
        )


def _sweep(args: argparse.Namespace, worlds: list) -> int:
    from .sweep import run_sweep, statistics_by_scenario

    names = ",".join(w.spec.name for w in worlds)
    with Progress(
        TextColumn(f"{names} seeds"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeRemainingColumn(),
        disable=not sys.stderr.isatty(),
    ) as progress:
        task = progress.add_task("sweep", total=len(args.seeds) * len(worlds))
        sweep = run_sweep(
            worlds,
            args.seeds,
            uavs=args.uavs,
            proximity=args.proximity_sectors,
            faults=_faults(args),
            workers=args.workers,
            scheduler=args.scheduler,
            retries=args.retries,
            on_done=lambda _row: progress.advance(task),
        )
    by_scenario = statistics_by_scenario(sweep)
    for name, stats in by_scenario.items():
        if len(by_scenario) > 1:
            print(f"== {name}")
        _print_sweep([r for r in sweep.ok if r["scenario"] == name], stats)
    for row in sweep.failed:
        print(f"seed {row['seed']} ({row['scenario']}) failed: {row['error']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        # "statistics" as before for one scenario; every scenario's under statistics_by_scenario.
        document = {
            "runs": sweep.summaries(),
            "failed": sweep.failed,
            "statistics": next(iter(by_scenario.values())) if len(by_scenario) == 1 else {},
            "statistics_by_scenario": by_scenario,
        }
        args.json.write_text(json.dumps(document, indent=2) + "\n")
    if args.out:
        from .sweep import plot_distributions, write_table

        plot = plot_distributions(sweep, args.out / "sweep.png")
        for path in [*write_table(sweep, args.out), plot]:
            print(f"wrote {path}", file=sys.stderr)
    completed = all(r.get("cover_restored", r["completion_time_s"] is not None) for r in sweep.ok)
    return 0 if completed and not sweep.failed else 1


def _print_sweep(summaries: list[dict], stats: dict) -> None:
    print(f"{'metric':<28} {'min':>10} {'median':>10} {'max':>10} {'missing':>8}")
    for key, row in stats.items():
        print(
            f"{key:<28} {row['min']:>10.4g} {row['median']:>10.4g} {row['max']:>10.4g} "
            f"{row['missing']:>8}"
        )
    failed = [s["seed"] for s in summaries if s.get("completion_time_s") is None]
    print(f"seeds not completed: {failed or 'none'}")
    if any("cover_restored" in s for s in summaries):
        broken = [s for s in summaries if not s["cover_restored"]]
        print(f"seeds not restored: {[s['seed'] for s in broken] or 'none'}")
        for s in broken:
            print(f"  seed {s['seed']}: {s['not_restored_reason']}")
