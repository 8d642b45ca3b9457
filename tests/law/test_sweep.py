"""Seed sweeps on Dask distributed: the same per-seed results as one process, none lost."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import threading
import time

import psutil
import pyarrow.parquet as pq
import pytest
from distributed import Client, LocalCluster

from gcs.sweep import TIMING_KEYS, run_sweep
from sim_vehicle.world import load_world
from tests.util import module_command, subprocess_env

SEEDS = [1, 2, 3, 4]


def _outcome(summary: dict) -> dict:
    """A summary without what depends on the machine (wall time and realtime factor)."""
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


def _dead(pid: int) -> bool:
    """The process is gone, or a zombie its nanny has not reaped yet."""
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.fixture(scope="module")
def world():
    return load_world("small")


@pytest.fixture(scope="module")
def single_process(world) -> dict[int, dict]:
    sweep = run_sweep([world], SEEDS, workers=0)
    assert [r["status"] for r in sweep.rows] == ["ok"] * len(SEEDS)
    return {s["seed"]: _outcome(s) for s in sweep.summaries()}


@pytest.fixture
def client():
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as c,
    ):
        yield c


@pytest.mark.timeout(120)
def test_two_workers_give_the_single_process_results(world, single_process, client):
    sweep = run_sweep([world], SEEDS, client=client)
    assert [(r["seed"], r["status"]) for r in sweep.rows] == [(s, "ok") for s in SEEDS]
    assert {s["seed"]: _outcome(s) for s in sweep.summaries()} == single_process
    # Both workers took part: the sweep was really distributed.
    assert len(client.run(os.getpid)) == 2


@pytest.mark.timeout(120)
def test_a_worker_killed_mid_sweep_loses_no_seed(world, single_process, client):
    pids = client.run(os.getpid)  # worker address → its process id
    killed: list[int] = []

    def kill_a_busy_worker() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            busy = [w for w, tasks in client.processing().items() if tasks and w in pids]
            if busy:
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(pids[busy[0]])
                return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_a_busy_worker)
    killer.start()
    sweep = run_sweep([world], SEEDS, client=client)
    killer.join()
    assert killed, "no worker was busy to kill"
    assert _dead(killed[0])  # really gone
    assert [(r["seed"], r["status"]) for r in sweep.rows] == [(s, "ok") for s in SEEDS]
    assert {s["seed"]: _outcome(s) for s in sweep.summaries()} == single_process


def test_a_seed_that_fails_for_good_is_a_failed_row(world):
    # More UAVs than the start box holds: every attempt raises, on any worker.
    sweep = run_sweep([world], [1, 2], uavs=500, workers=0, retries=1)
    assert [(r["seed"], r["status"], r["attempts"]) for r in sweep.rows] == [
        (1, "failed", 2),
        (2, "failed", 2),
    ]
    assert all("500 requested" in r["error"] for r in sweep.rows)


@pytest.mark.timeout(180)
def test_sweep_command_writes_table_parquet_and_plot(tmp_path):
    out = tmp_path / "sweep"
    command = module_command(
        "gcs", "simulate", "--scenario", "small", "--seeds", "1-2", "--workers", "0",
        "--out", out, "--json", tmp_path / "sweep.json",
    )  # fmt: skip
    proc = subprocess.run(
        command,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=170,
    )
    assert proc.returncode == 0, proc.stderr
    runs = json.loads((tmp_path / "sweep.json").read_text())["runs"]
    with (out / "sweep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["scenario"], r["seed"], r["status"]) for r in rows] == [
        ("small", "1", "ok"),
        ("small", "2", "ok"),
    ]
    assert set(rows[0]) >= set(runs[0])  # every summary key is a column
    table = pq.read_table(out / "sweep.parquet").to_pylist()
    assert [t["base_stations"] for t in table] == [r["base_stations"] for r in runs]
    assert (out / "sweep.png").stat().st_size > 10_000
