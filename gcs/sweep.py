"""Seed sweeps of ``gcs simulate`` on Dask distributed, gathered into one table.

Each (scenario, seed) is one task. By default the tasks run on a ``LocalCluster`` of worker
processes on this machine; ``scheduler="tcp://HOST:8786"`` sends them to a running cluster
(its workers need this package installed; the scenario travels with the task, so a scenario
file need not exist on them). ``workers=0`` runs every seed one after another in this process.

Nothing is dropped silently:

* a task that raises is retried by Dask (``retries``);
* a task whose worker dies is rescheduled by the scheduler; a task that has outlived
  ``distributed.scheduler.allowed-failures`` workers fails with ``KilledWorker`` and is
  resubmitted, ``retries`` times;
* a seed that still fails is a row with ``status = "failed"`` and the error, beside the rows
  that ran.

A run's summary does not depend on where it ran, except ``wall_time_s`` and
``realtime_factor`` (:data:`TIMING_KEYS`), which measure the machine.
"""

from __future__ import annotations

import csv
import math
import os
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sim_vehicle.world import ScenarioSpec, World

DEFAULT_RETRIES = 2  # per seed, beyond the first attempt
TIMING_KEYS = frozenset({"wall_time_s", "realtime_factor"})  # the machine's, not the run's
ROW_KEYS = ("scenario", "seed", "status", "attempts", "error")  # first columns of the table


def run_one(
    spec: ScenarioSpec,
    label: str,
    seed: int,
    uavs: int | None,
    proximity: int | None,
    faults=None,
):
    """One seed's summary; runs on a worker (the world is rebuilt there from its spec).

    ``faults``: a :class:`gcs.simulate.Faults` (a frozen dataclass, it pickles), or None.
    """
    from .simulate import simulate

    world = World(spec, label)
    return simulate(world, seed=seed, uavs=uavs, proximity_sectors=proximity, faults=faults).summary


@dataclass
class Sweep:
    """Rows in (scenario, seed) order: a summary with ``status`` "ok", or a failure."""

    rows: list[dict[str, object]] = field(default_factory=list)

    @property
    def ok(self) -> list[dict[str, object]]:
        return [r for r in self.rows if r["status"] == "ok"]

    @property
    def failed(self) -> list[dict[str, object]]:
        return [r for r in self.rows if r["status"] != "ok"]

    def summaries(self) -> list[dict[str, object]]:
        """The summaries of the seeds that ran, without the table's own columns."""
        return [{k: v for k, v in r.items() if k not in ROW_KEYS[2:]} for r in self.ok]


def _ok_row(summary: dict[str, object], attempts: int) -> dict[str, object]:
    return {
        "scenario": summary["scenario"],
        "seed": summary["seed"],
        "status": "ok",
        "attempts": attempts,
        "error": None,
        **{k: v for k, v in summary.items() if k not in ("scenario", "seed")},
    }


def _failed_row(name: str, seed: int, attempts: int, error: BaseException) -> dict[str, object]:
    return {
        "scenario": name,
        "seed": seed,
        "status": "failed",
        "attempts": attempts,
        "error": f"{type(error).__name__}: {error}",
    }


def run_sweep(
    worlds: Sequence[World],
    seeds: Sequence[int],
    uavs: int | None = None,
    proximity: int | None = None,
    faults=None,
    workers: int | None = None,
    scheduler: str | None = None,
    client=None,
    retries: int = DEFAULT_RETRIES,
    on_done: Callable[[dict[str, object]], None] | None = None,
) -> Sweep:
    """Every seed of every world; ``on_done`` hears each row as it comes in.

    ``client``: a ``distributed.Client`` to use as it is; else ``scheduler`` (an address) or a
    LocalCluster of ``workers`` processes (default: one per core), closed afterwards;
    ``workers = 0``: in this process. ``faults``: injected into every run (see ``run_one``).
    """
    jobs = [(w, s) for w in worlds for s in seeds]
    if client is None and scheduler is None and workers == 0:
        rows = [_run_here(w, s, uavs, proximity, retries, on_done, faults) for w, s in jobs]
        return Sweep(rows)
    if client is not None:
        return Sweep(_run_dask(client, jobs, uavs, proximity, retries, on_done, faults))
    from distributed import Client, LocalCluster

    if scheduler is not None:
        with Client(scheduler) as remote:
            return Sweep(_run_dask(remote, jobs, uavs, proximity, retries, on_done, faults))
    n = workers or os.cpu_count() or 1
    # One thread per worker: a run is single-threaded numpy/numba, and the GIL would share it.
    with (
        LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as local,
    ):
        return Sweep(_run_dask(local, jobs, uavs, proximity, retries, on_done, faults))


def _run_here(
    world: World,
    seed: int,
    uavs: int | None,
    proximity: int | None,
    retries: int,
    on_done: Callable[[dict[str, object]], None] | None,
    faults=None,
) -> dict[str, object]:
    for attempt in range(1, retries + 2):
        try:
            summary = run_one(world.spec, world.label, seed, uavs, proximity, faults)
            row = _ok_row(summary, attempt)
            break
        except Exception as exc:  # any failure of one seed is that seed's row, not the sweep's
            row = _failed_row(world.spec.name, seed, attempt, exc)
    if on_done:
        on_done(row)
    return row


def _run_dask(
    client,
    jobs: list[tuple[World, int]],
    uavs: int | None,
    proximity: int | None,
    retries: int,
    on_done: Callable[[dict[str, object]], None] | None,
    faults=None,
) -> list[dict[str, object]]:
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    def submit(k: int, attempt: int):
        world, seed = jobs[k]
        return client.submit(
            run_one, world.spec, world.label, seed, uavs, proximity, faults,
            key=f"simulate-{world.spec.name}-{seed}-{k}-{attempt}", retries=retries, pure=False,
        )  # fmt: skip

    rows: list[dict[str, object] | None] = [None] * len(jobs)
    attempts = [1] * len(jobs)
    index = {}
    futures = []
    for k in range(len(jobs)):
        future = submit(k, 1)
        index[future.key] = k
        futures.append(future)
    pending = as_completed(futures)
    for future in pending:
        k = index.pop(future.key)
        world, seed = jobs[k]
        try:
            row = _ok_row(future.result(), attempts[k])
        except KilledWorker as exc:
            # Its workers kept dying under it: resubmit, a few times.
            if attempts[k] <= retries:
                attempts[k] += 1
                again = submit(k, attempts[k])
                index[again.key] = k
                pending.add(again)
                continue
            row = _failed_row(world.spec.name, seed, attempts[k], exc)
        except Exception as exc:  # Dask retried it already: it fails for good
            row = _failed_row(world.spec.name, seed, attempts[k] + retries, exc)
        rows[k] = row
        if on_done:
            on_done(row)
    assert all(r is not None for r in rows)  # every job ends as a row, by construction
    return rows  # type: ignore[return-value]


# ----- the table -------------------------------------------------------------------------------
def columns(rows: list[dict[str, object]]) -> list[str]:
    """Table columns: the row keys first, then every summary key in first-seen order."""
    names = list(ROW_KEYS)
    for row in rows:
        names += [k for k in row if k not in names]
    return names


def write_table(sweep: Sweep, out: Path) -> list[Path]:
    """``sweep.csv`` and, when pyarrow is installed, ``sweep.parquet`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    names = columns(sweep.rows)
    written = [out / "sweep.csv"]
    with written[0].open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        for row in sweep.rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in names})
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    table = pa.Table.from_pylist([{k: row.get(k) for k in names} for row in sweep.rows])
    pq.write_table(table, out / "sweep.parquet")
    written.append(out / "sweep.parquet")
    return written


def statistics_by_scenario(sweep: Sweep) -> dict[str, dict[str, dict[str, float | None]]]:
    """min / median / max of every numeric summary key, per scenario, over the seeds that ran;
    ``missing`` counts the seeds whose value is None (or that failed)."""
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for name in dict.fromkeys(r["scenario"] for r in sweep.rows):
        rows = [r for r in sweep.rows if r["scenario"] == name]
        ok = [r for r in rows if r["status"] == "ok"]
        stats: dict[str, dict[str, float | None]] = {}
        for key in columns(ok)[len(ROW_KEYS) :]:
            values = [r.get(key) for r in ok]
            numbers = [
                float(v) for v in values if isinstance(v, int | float) and not isinstance(v, bool)
            ]
            numbers = [v for v in numbers if math.isfinite(v)]
            if not numbers:
                continue
            stats[key] = {
                "min": min(numbers),
                "median": statistics.median(numbers),
                "max": max(numbers),
                "missing": len(rows) - len(numbers),
            }
        out[name] = stats
    return out


def plot_distributions(sweep: Sweep, path: Path) -> Path:
    """One panel per numeric metric: each seed a dot per scenario, the median a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = statistics_by_scenario(sweep)
    keys = list(dict.fromkeys(k for s in stats.values() for k in s))
    cols = 4
    rows = max(1, math.ceil(len(keys) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    names = list(stats)
    for ax, key in zip(axes.ravel(), keys, strict=False):
        for x, name in enumerate(names):
            values = [
                float(r[key])
                for r in sweep.ok
                if r["scenario"] == name and isinstance(r.get(key), int | float)
            ]
            if not values:
                continue
            jitter = [x + 0.25 * ((i * 0.618) % 1.0 - 0.5) for i in range(len(values))]
            ax.scatter(jitter, values, s=10, alpha=0.7)
            ax.hlines(statistics.median(values), x - 0.3, x + 0.3, color="black")
        ax.set_title(key, fontsize=8)
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes.ravel()[len(keys) :]:
        ax.set_visible(False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
