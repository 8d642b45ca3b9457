"""Run every benchmark (or those named) and print the figures each one reports.

A benchmark is a module ``bench/bench_<name>.py`` with ``run() -> dict[str, object]``. Figures
are ratios or rates measured in the same run, since the machines are shared and noisy.

A benchmark with options of its own also has ``main(argv) -> int``: ``python -m bench NAME
[OPTIONS]`` (its name first and alone) hands it the rest of the command line, e.g.
``python -m bench faults --quick`` (the fault campaign, ``bench/bench_faults.py``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time

import bench


def main(argv: list[str] | None = None) -> int:
    names = sorted(
        m.name[len("bench_") :]
        for m in pkgutil.iter_modules(bench.__path__)
        if m.name.startswith("bench_")
    )
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in names:  # a benchmark with options of its own takes the rest
        module = importlib.import_module(f"bench.bench_{argv[0]}")
        if hasattr(module, "main"):
            return module.main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default: all of {names})")
    parser.add_argument("--json", metavar="PATH", help="also write all figures as JSON")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(names))
    if unknown:
        parser.error(f"unknown benchmark {', '.join(unknown)}; known: {', '.join(names)}")
    results: dict[str, dict[str, object]] = {}
    for name in args.names or names:
        module = importlib.import_module(f"bench.bench_{name}")
        print(f"== {name}", flush=True)
        start = time.perf_counter()
        figures = module.run()
        for key, value in figures.items():
            shown = f"{value:.4g}" if isinstance(value, float) else value
            print(f"  {key:<48} {shown}")
        print(f"  ({time.perf_counter() - start:.1f} s)", flush=True)
        results[name] = figures
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
