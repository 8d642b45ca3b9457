"""The fewest stations for 3-LOS cover of a scenario's ground truth, against FireField's count.

Solves the set multi-cover on the online planner's candidate lattice by integer programming
(HiGHS through scipy.optimize.milp), with its LP bound, and the localisable variant (the three
start-box stations fixed, each further one ranging to three earlier ones). Prints a table (and
writes JSON with --json); FireField's online station count comes from a headless
``gcs simulate`` run of the same scenario and seed, or from --online. The equations and what
each figure bounds: ``gcs/oracle.py``.

Exit status 0 when the cover optimum was proven within the time limit, 1 otherwise, 2 on bad
input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from sim_vehicle.world import load_world

from . import metrics, oracle


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", help="bundled name or YAML file")
    parser.add_argument(
        "--seed", type=int, default=1, help="seed of the start positions and the online run"
    )
    parser.add_argument("--uavs", type=int, help="number of UAVs (default: the scenario's)")
    parser.add_argument(
        "--online",
        type=int,
        metavar="N",
        help="FireField's station count, if known (default: run gcs simulate on the seed)",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=oracle.DEFAULT_TIME_LIMIT_S,
        metavar="S",
        help="seconds for each of the cover MILP, its LP and the localisable variant",
    )
    parser.add_argument(
        "--radius",
        type=float,
        metavar="M",
        help="LOS range for cover (default: the scenario's uwb.los_range_m, as scored)",
    )
    parser.add_argument("--no-localisable", action="store_true", help="skip the ordered variant")
    parser.add_argument("--json", metavar="PATH", type=Path, help="write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    world = load_world(args.scenario)
    report = compute(
        world,
        seed=args.seed,
        uavs=args.uavs,
        online=args.online,
        time_limit=args.time_limit,
        radius=args.radius,
        localisable=not args.no_localisable,
    )
    print_table(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["cover"]["proven_optimal"] else 1


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(float(value), digits)


def compute(
    world,
    seed: int = 1,
    uavs: int | None = None,
    online: int | None = None,
    time_limit: float = oracle.DEFAULT_TIME_LIMIT_S,
    radius: float | None = None,
    localisable: bool = True,
) -> dict[str, object]:
    """Every figure of the report, as JSON-ready values."""
    problem = oracle.build_problem(world, seed=seed, uavs=uavs, radius=radius)
    cover, lp = oracle.solve_cover(problem, time_limit)
    chosen = problem.candidates[cover.chosen]
    # Checked with the evaluation's own sight lines (gcs.metrics), not the oracle's matrix.
    counts = metrics.los_counts(world, chosen, problem.radius)
    free = counts >= 0
    report: dict[str, object] = {
        "scenario": world.spec.name,
        "seed": seed,
        "radius_m": problem.radius,
        "lattice_step_cells": problem.lattice_step,
        "candidates": len(problem.candidates),
        "free_cells": len(problem.cells),
        "uncoverable_cells": problem.uncoverable_cells,
        "build_time_s": round(problem.build_time_s, 2),
        "cover": {
            "stations": int(cover.value) if cover.value is not None else None,
            "lp_bound": _round(lp.value),
            "lp_proven": lp.optimal,
            "dual_bound": _round(cover.bound),
            "gap": _round(cover.gap, 4),
            "proven_optimal": cover.optimal,
            "solver_time_s": round(cover.time_s, 2),
            "lp_time_s": round(lp.time_s, 2),
            "row_generation_rounds": cover.rounds,
            "verified_los3_fraction": float((counts[free] >= metrics.REQUIRED_VIEWS).mean()),
            "positions": [[round(float(v), 3) for v in p] for p in chosen],
        },
    }
    if localisable:
        loc = oracle.solve_localisable(problem, time_limit)
        summary = (
            metrics.cover_summary(world, loc.stations)
            if problem.radius == (world.spec.uwb.los_range_m)
            else None
        )
        report["localisable"] = {
            "stations": loc.upper,
            "relaxation_stations": loc.relaxation_stations,
            "lower_bound": _round(loc.lower_bound),
            "lp_bound": _round(loc.lp_bound),
            "covers": loc.covers,
            "cover_exists": loc.cover_exists,
            "exact": loc.exact,
            "cut_rounds": loc.cut_rounds,
            "repair_added": loc.repaired,
            "solver_time_s": round(loc.time_s, 2),
            "verified_los3_fraction": None if summary is None else summary["los3_fraction"],
            "verified_localizable": None if summary is None else summary["localizable"],
            "positions": [[round(float(v), 3) for v in p] for p in loc.stations],
        }
    if online is None:
        from .simulate import simulate

        online = int(simulate(world, seed=seed, uavs=uavs).summary["base_stations"])
        report["online_source"] = "gcs simulate"
    else:
        report["online_source"] = "given"
    report["online_stations"] = online
    best = report["cover"]["stations"]
    # A localisable cover is a cover: when the cover MILP stopped at its time limit with a worse
    # incumbent, the localisable solution is the best integer cover the oracle knows.
    report["cover"]["best_source"] = "cover MILP"
    loc_report = report.get("localisable")
    if (
        loc_report
        and loc_report["covers"]
        and loc_report["stations"]
        and (best is None or loc_report["stations"] < best)
    ):
        best = loc_report["stations"]
        report["cover"]["best_source"] = "localisable solution"
    report["cover"]["best_integer"] = best
    lower = report["cover"]["dual_bound"] or report["cover"]["lp_bound"]
    report["online_ratio_lower_bound"] = _round(
        online / math.ceil(lower - 1e-6) if lower else None, 3
    )
    report["online_ratio"] = _round(online / best if best else None, 3)
    if localisable and report["localisable"]["stations"]:
        report["online_ratio_localisable"] = _round(online / report["localisable"]["stations"], 3)
    return report


def print_table(report: dict) -> None:
    print(
        f"oracle {report['scenario']} seed {report['seed']}: {report['candidates']} lattice "
        f"candidates, {report['free_cells']} free cells, r = {report['radius_m']:g} m, "
        f"{report['uncoverable_cells']} cells fewer than 3 candidates see"
    )
    head = f"{'variant':<14} {'stations':>8} {'LP bound':>9} {'lower':>7} {'gap':>7} "
    print(head + f"{'time s':>8}  proven")

    def fmt(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    c = report["cover"]
    print(
        f"{'cover':<14} {fmt(c['stations'], 'd'):>8} {fmt(c['lp_bound'], '.2f'):>9} "
        f"{fmt(c['dual_bound'], '.2f'):>7} {fmt(c['gap'], '.1%'):>7} "
        f"{c['solver_time_s'] + c['lp_time_s']:>8.1f}  {'yes' if c['proven_optimal'] else 'no'}"
    )
    loc = report.get("localisable")
    if loc:
        print(
            f"{'localisable':<14} {fmt(loc['stations'], 'd'):>8} {fmt(loc['lp_bound'], '.2f'):>9} "
            f"{fmt(loc['lower_bound'], '.2f'):>7} {'':>7} {loc['solver_time_s']:>8.1f}  "
            f"{'yes' if loc['exact'] else 'no'} (relaxation {loc['relaxation_stations']}, "
            f"+{loc['repair_added']} repair)"
        )
    ratio = report["online_ratio"]
    print(
        f"FireField online ({report['online_source']}): {report['online_stations']} stations, "
        f"{fmt(ratio, '.3f')} × the best integer cover ({c['best_integer']}, from the "
        f"{c['best_source']}), {fmt(report['online_ratio_lower_bound'], '.3f')} × its lower bound"
        + (
            f", {report['online_ratio_localisable']:.3f} × the localisable solution"
            if "online_ratio_localisable" in report
            else ""
        )
    )
    sys.stdout.flush()
