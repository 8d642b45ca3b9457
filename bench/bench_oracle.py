"""FireField's station count against the oracle's (``gcs oracle``) on `small` and `paper`.

For each floor: the cover MILP's best integer solution, HiGHS's dual bound and the LP bound
(3-LOS cover of the ground truth on the planner's candidate lattice), the localisable
variant's solution and lower bound, the solver times, and FireField's online count (seed 1 of
``gcs simulate``) as a ratio to the integer solution. Target (issue 13): on `paper`, online
≤ 1.2 × the oracle's best integer solution. Solver times depend on the machine: the figures
are counts, the times only say what it took here.
"""

from __future__ import annotations

from gcs.oracle_cli import compute
from sim_vehicle.world import load_world

FLOORS = ("small", "paper")
TIME_LIMIT_S = 300.0  # per solve: paper's cover MILP is proven within about this


def run() -> dict[str, object]:
    figures: dict[str, object] = {}
    for name in FLOORS:
        report = compute(load_world(name), seed=1, time_limit=TIME_LIMIT_S)
        cover, loc = report["cover"], report["localisable"]
        figures |= {
            f"{name}: candidates, free cells": f"{report['candidates']}, {report['free_cells']}",
            f"{name}: cover, best integer solution": cover["stations"],
            f"{name}: cover, dual bound (proven: {cover['proven_optimal']})": cover["dual_bound"],
            f"{name}: cover, LP bound": cover["lp_bound"],
            f"{name}: cover, MILP + LP solver time (s)": cover["solver_time_s"]
            + cover["lp_time_s"],
            f"{name}: localisable, solution (roots included)": loc["stations"],
            f"{name}: localisable, lower bound": loc["lower_bound"],
            f"{name}: localisable, solver time (s)": loc["solver_time_s"],
            f"{name}: FireField online stations (seed 1)": report["online_stations"],
            f"{name}: online / cover integer solution"
            + ("  [target <= 1.2]" if name == "paper" else ""): report["online_ratio"],
            f"{name}: online / localisable solution": report.get("online_ratio_localisable"),
        }
    return figures
