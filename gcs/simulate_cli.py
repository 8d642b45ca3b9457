"""Run the deployment law headless on point-mass multirotors and score it against ground truth.

One seed prints the JSON summary (and writes it with --json, figures with --out). A sweep
(--seeds A-B) runs every seed, one process per core, and prints min, median and max of each
numeric metric; --json then holds every run and the statistics.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from sim_vehicle.world import load_world


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", help="bundled name or YAML file")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    seeds.add_argument("--seeds", metavar="A-B", type=_seed_range, help="sweep seeds A..B")
    parser.add_argument("--uavs", type=int, help="number of UAVs (default: the scenario's)")
    parser.add_argument(
        "--proximity-sectors",
        metavar="P",
        type=int,
        help="report obstacles as P proximity wedges, the least range in each (8: ArduPilot's "
        "DISTANCE_SENSOR sectors), not the scenario's ray scan",
    )
    parser.add_argument("--json", metavar="PATH", type=Path, help="write the summary as JSON")
    parser.add_argument("--out", metavar="DIR", type=Path, help="write figures to DIR")
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="processes for a sweep"
    )


def _seed_range(text: str) -> list[int]:
    try:
        lo, _, hi = text.partition("-")
        first, last = int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a range like 1-20") from None
    if last < first:
        raise argparse.ArgumentTypeError(f"'{text}': the range ends before it starts")
    return list(range(first, last + 1))


def run(args: argparse.Namespace) -> int:
    world = load_world(args.scenario)  # validate before any work
    if args.seeds:
        return _sweep(args)
    result = _simulate_with_progress(world, args.seed, args.uavs, args.proximity_sectors)
    summary = result.summary
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    if args.out:
        from .report import write_simulation_figures

        for path in write_simulation_figures(world, result, args.out):
            print(f"wrote {path}", file=sys.stderr)
    return 0 if summary["completion_time_s"] is not None else 1


def _simulate_with_progress(world, seed: int, uavs: int | None, proximity: int | None = None):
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
        )


def _one(scenario: str, seed: int, uavs: int | None, proximity: int | None = None) -> dict:
    from .simulate import simulate

    world = load_world(scenario)
    return simulate(world, seed=seed, uavs=uavs, proximity_sectors=proximity).summary


def _sweep(args: argparse.Namespace) -> int:
    summaries: list[dict] = []
    with (
        ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool,
        Progress(
            TextColumn(f"{args.scenario} seeds"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total}"),
            TimeRemainingColumn(),
            disable=not sys.stderr.isatty(),
        ) as progress,
    ):
        task = progress.add_task("sweep", total=len(args.seeds))
        futures = [
            pool.submit(_one, args.scenario, s, args.uavs, args.proximity_sectors)
            for s in args.seeds
        ]
        for future in futures:
            summaries.append(future.result())
            progress.advance(task)
    stats = sweep_statistics(summaries)
    _print_sweep(summaries, stats)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"runs": summaries, "statistics": stats}, indent=2) + "\n")
    return 0 if all(s["completion_time_s"] is not None for s in summaries) else 1


def sweep_statistics(summaries: list[dict]) -> dict[str, dict[str, float | None]]:
    """min / median / max of every numeric metric (None values are counted, not averaged)."""
    stats: dict[str, dict[str, float | None]] = {}
    for key in summaries[0]:
        values = [s[key] for s in summaries]
        numbers = [float(v) for v in values if isinstance(v, int | float) and v is not None]
        if not numbers or key == "seed":
            continue
        stats[key] = {
            "min": min(numbers),
            "median": statistics.median(numbers),
            "max": max(numbers),
            "missing": sum(v is None for v in values),
        }
    return stats


def _print_sweep(summaries: list[dict], stats: dict) -> None:
    print(f"{'metric':<28} {'min':>10} {'median':>10} {'max':>10} {'missing':>8}")
    for key, row in stats.items():
        print(
            f"{key:<28} {row['min']:>10.4g} {row['median']:>10.4g} {row['max']:>10.4g} "
            f"{row['missing']:>8}"
        )
    failed = [s["seed"] for s in summaries if s["completion_time_s"] is None]
    print(f"seeds not completed: {failed or 'none'}")
