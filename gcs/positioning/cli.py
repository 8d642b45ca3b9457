"""``gcs positioning``: reproduce the paper's positioning comparison (section 4, Figs. 3–5).

The tag is located from anchors around the outside of the floor (ranging through walls) and
from the base stations a headless deployment lands, at each LOS ranging σ, against the
Cramér-Rao bound of each geometry. ``python -m gcs.positioning`` runs it stand-alone.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from gcs.positioning.anchors import (
    AnchorError,
    deployed_anchors,
    load_anchors,
    perimeter_anchors,
    save_anchors,
)
from gcs.positioning.experiment import DEFAULT_SIGMAS, compare
from sim_vehicle.world import ScenarioError, load_world


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", help="bundled name or scenario file")
    parser.add_argument("--seed", type=int, default=0, help="seed of deployment and trials")
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    parser.add_argument("--out", metavar="DIR", help="write the paper-style figures here")
    parser.add_argument("--trials", type=int, default=2000, help="Monte-Carlo trials per σ")
    parser.add_argument(
        "--sigmas",
        type=float,
        nargs="+",
        default=list(DEFAULT_SIGMAS),
        metavar="M",
        help="LOS ranging σ values, m",
    )
    parser.add_argument(
        "--anchors",
        metavar="FILE",
        help="deployed base stations (JSON/CSV/.npy) instead of running gcs simulate",
    )
    parser.add_argument(
        "--save-anchors",
        metavar="FILE",
        help="write the deployed base stations here (JSON), for a later --anchors FILE",
    )
    parser.add_argument(
        "--tag",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="firefighter position, m (default: the scenario's first tag)",
    )
    parser.add_argument("--floor-resolution", type=float, default=1.0, help="map cell size, m")
    parser.add_argument("--floor-trials", type=int, default=10, help="trials per map cell")
    parser.add_argument("--chain-trials", type=int, default=200, help="self-localisation trials")
    parser.add_argument(
        "--network-trials",
        type=int,
        default=10,
        help="network solves per σ for the cooperative figures (each ~1 s on paper)",
    )
    parser.add_argument(
        "--network-samples",
        type=int,
        default=20,
        help="inter-station ranges per station pair accumulated before the network solve",
    )
    parser.add_argument(
        "--ideal",
        action="store_true",
        help="ideal UWB model (the paper's premise: concrete everywhere, the NLOS hint always "
        "right, no LOS bias, no decoding limit); default: the scenario's uwb.ideal",
    )


def _jsonable(value: object) -> object:
    """Non-finite floats become None (JSON has no Infinity/NaN)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _fmt(v: object) -> str:
    return "  n/a" if v is None else f"{v:5.2f}"


def run(args: argparse.Namespace) -> int:
    problems = []
    if args.trials < 2:
        problems.append(f"--trials must be at least 2, got {args.trials}")
    if any(not (s > 0 and math.isfinite(s)) for s in args.sigmas):
        problems.append(f"--sigmas must be positive, got {args.sigmas}")
    if (
        args.floor_trials < 1
        or args.chain_trials < 1
        or args.network_trials < 1
        or args.network_samples < 1
        or not args.floor_resolution > 0
    ):
        problems.append(
            "--floor-trials, --chain-trials, --network-trials, --network-samples and "
            "--floor-resolution must be positive"
        )
    if problems:
        print("gcs positioning: " + "; ".join(problems), file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        world = load_world(args.scenario)
        deployed = (
            load_anchors(args.anchors) if args.anchors else deployed_anchors(world, args.seed)
        )
    except (ScenarioError, AnchorError) as exc:
        print(f"gcs positioning: {exc}", file=sys.stderr)
        return 2
    deploy_s = time.perf_counter() - start
    if args.save_anchors:
        save_anchors(args.save_anchors, deployed, scenario=world.spec.name, seed=args.seed)
    if args.tag is not None:
        tag = np.array(args.tag, dtype=float)
    elif world.spec.tags:
        tag = np.array(world.spec.tags[0].path[0], dtype=float)
    else:
        print(f"gcs positioning: {world.label} has no tag; pass --tag X Y", file=sys.stderr)
        return 2
    if not world.is_free(tag):
        print(f"gcs positioning: tag {tag.tolist()} is not in free space", file=sys.stderr)
        return 2

    result = compare(
        world,
        deployed,
        tag,
        perimeter_anchors(world),
        sigmas=tuple(args.sigmas),
        trials=args.trials,
        seed=args.seed,
        floor_resolution_m=args.floor_resolution,
        floor_trials=args.floor_trials,
        chain_trials=args.chain_trials,
        ideal=args.ideal or None,
        network_trials=args.network_trials,
        network_samples=args.network_samples,
    )
    report = _jsonable(result.report)
    report["deployment_source"] = str(args.anchors) if args.anchors else "gcs simulate"
    report["timing_s"] = {
        "deployment": deploy_s,
        "experiment": time.perf_counter() - start - deploy_s,
    }
    print(
        f"{world.spec.name}: tag {tag.tolist()}, {len(deployed)} deployed stations "
        f"({report['deployment_source']}), {args.trials} trials per σ (seed {args.seed})"
    )
    print(
        f"  baseline (the paper's premise): 8 perimeter anchors ranging up to "
        f"{report['baseline_max_range_m']:g} m (scenario limit {report['deployed_max_range_m']:g}"
        " m) through the blocks; with a real receiver "
        f"{report['baseline_direct_paths_detectable']} of 8 direct paths survive (detour column)"
    )
    print(
        f"  UWB model: {'ideal (the paper premise)' if report['ideal'] else 'realistic'}; "
        "real receiver: -106 dBm, the scenario's range limit, LS and robust on the same ranges"
    )
    print(
        "  RMSE (m)  baseline: LS  robust  detour  real  real-robust | "
        "deployed: all-LOS  CRLB  nearest3  self-loc | hint wrong: LOS→N  NLOS→L"
    )
    for row in report["rows"]:
        print(
            f"  σ {row['sigma_m']:4.2f}            {_fmt(row['baseline_rmse_m'])}   "
            f"{_fmt(row['baseline_robust_rmse_m'])}   {_fmt(row['baseline_detour_rmse_fixed_m'])} "
            f"{_fmt(row['baseline_real_rmse_fixed_m'])}   "
            f"{_fmt(row['baseline_real_robust_rmse_fixed_m'])}      |"
            f"           {_fmt(row['deployed_rmse_m'])} {_fmt(row['deployed_crlb_m'])}     "
            f"{_fmt(row['deployed_nearest3_rmse_m'])}     "
            f"{_fmt(row['deployed_selflocalised_rmse_m'])} |"
            f"             {_fmt(row['deployed_hint_los_as_nlos'])}  "
            f"{_fmt(row['deployed_hint_nlos_as_los'])}"
        )
    coop = report["cooperative"]
    print(
        f"  cooperative: stations located by the network solve ({coop['samples_per_pair']} "
        f"ranges per pair, drift priors median σ {coop['drift_prior_sigma_median_m']:.2f} m, "
        f"{coop['network_trials']} solves per σ) vs the landing chain; the tag from the solved "
        "stations vs the cooperative CRLB (anchors uncertain)"
    )
    print(
        "  RMSE (m)  stations: network  CRLB  ratio  chain | tag: true anchors  ratio  "
        "solved anchors  coop CRLB  ratio | station hint wrong"
    )
    for row in report["rows"]:
        print(
            f"  σ {row['sigma_m']:4.2f}             {_fmt(row['station_network_rmse_m'])} "
            f"{_fmt(row['station_network_crlb_m'])} {_fmt(row['station_network_crlb_ratio'])} "
            f"{_fmt(row['station_chain_rmse_m'])} |            {_fmt(row['deployed_rmse_m'])}  "
            f"{_fmt(row['deployed_crlb_ratio'])}           {_fmt(row['deployed_coop_rmse_m'])}"
            f"      {_fmt(row['deployed_coop_crlb_m'])}  {_fmt(row['deployed_coop_crlb_ratio'])} |"
            f"    {_fmt(100 * row['station_hint_misclassified'])} %"
        )
    last = report["rows"][-1]
    print(
        f"  real receiver: {last['baseline_real_ranges']:.1f} of 8 ranges arrive, "
        f"no fix in {100 * last['baseline_real_no_fix_fraction']:.0f} % of trials "
        f"(detour: {100 * last['baseline_detour_no_fix_fraction']:.1f} %; the detour and real "
        "columns are over the trials with a fix)"
    )
    print(
        f"  whole floor at σ = {report['floor']['sigma_m']:g} m: "
        f"p95 error {_fmt(report['deployed_p95_error_m'])} m over {report['floor']['cells']} cells"
        f"; hint wrong on {_fmt(100 * report['floor']['hint_los_as_nlos'])} % of LOS and "
        f"{_fmt(100 * report['floor']['hint_nlos_as_los'])} % of NLOS links"
    )
    print(
        f"  took {report['timing_s']['deployment']:.1f} s (deployment) + "
        f"{report['timing_s']['experiment']:.1f} s (experiment)"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
    if args.out:
        from gcs.positioning.figures import write_all

        for path in write_all(result, Path(args.out)):
            print(f"  wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gcs positioning", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))
