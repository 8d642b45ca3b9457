"""The operator's hazard command over a live ``gcs run``: 8 simulated vehicles on `small` on
20 % lossy UDP links; once the deployment is under way a rectangle of the floor the explorers
are heading into is declared a hazard; malformed declarations are refused with a reason."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from gcs.operator import send_command
from tests.e2e.helpers import Gcs, Sim, assert_all_landed, wait_for
from tests.e2e.test_operator import control, flying, status
from tests.util import free_port

# `small` is 20 m × 20 m, the start box on the west wall ([0, 5] × [7.5, 12.5]), the pillar at
# [12, 13.5] × [11, 12.5]. At engine t ≈ 6 s the explorers fan out east from x ≈ 5..11: the
# south-east corner is floor they are heading into (`gcs simulate --scenario small --seed 5
# --hazard 14,0,20,7@8`: the closest approach 0.75 m, the rest covered by 32 s).
RECT = (14.0, 0.0, 20.0, 7.0)
POLYGON = [[RECT[0], RECT[1]], [RECT[2], RECT[1]], [RECT[2], RECT[3]], [RECT[0], RECT[3]]]
DECLARE_AT_S = 6.0  # engine s
LEAVE_S = 20.0  # engine s for a vehicle caught inside to be out (v_max 2.5 m/s: ≤ 7 m to go)
ON_FLOOR_M = 0.1  # a vehicle this low is landed (a station: it does not fly out)
CAUGHT_HALF_M = 1.5  # the second hazard: a 3 m square about an explorer, declared on it
CAUGHT_AT_S = 10.0  # engine s
PILLAR = shapely.box(12.0, 11.0, 13.5, 12.5)
FLOOR_INNER = [[1.0, 1.0], [19.0, 1.0], [19.0, 19.0], [1.0, 19.0]]  # 1 m off the walls

MALFORMED = [  # polygon, what the refusal says
    ([[1.0, 1.0], [5.0, 1.0]], "at least 3 vertices"),
    ([[1.0, 1.0], [float("nan"), 1.0], [5.0, 5.0]], "finite"),
    ([[1.0, 1.0], [float("inf"), 1.0], [5.0, 5.0]], "finite"),
    ([[2.0, 2.0], [6.0, 6.0], [6.0, 2.0], [2.0, 6.0]], "must not cross itself"),  # a bow tie
    ([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]], "positive area"),
    ([[30.0, 30.0], [35.0, 30.0], [35.0, 35.0]], "outside the floor"),
    ("everywhere", "[[x, y], ...]"),
    ([[1.0, 1.0], [2.0, "a"], [3.0, 1.0]], "[[x, y], ...]"),
]


def _frame(port: int) -> dict[str, Any]:
    """The GCS's newest plan-view frame (its WebSocket, gcs/web): where it has the vehicles."""
    import asyncio

    import aiohttp

    async def main() -> dict[str, Any]:
        url = f"http://127.0.0.1:{port}/ws"
        async with aiohttp.ClientSession() as http, http.ws_connect(url, max_msg_size=0) as ws:
            while True:
                doc = json.loads((await asyncio.wait_for(ws.receive(), 10)).data)
                if doc["type"] == "frame" and doc["t"] is not None:
                    return doc

    return asyncio.run(main())


def _around_an_explorer(run: Path, port: int) -> list[list[float]] | None:
    """A square of CAUGHT_HALF_M about the slowest exploring vehicle away from every station:
    a hazard declared on a vehicle (it must leave by the shortest way), no station lost."""
    speed = {v["sysid"]: v["speed_m_s"] for v in flying(send_command(run, "status"))}
    frame = _frame(port)
    stations = [(b["x"], b["y"]) for b in frame["stations"]]
    h = CAUGHT_HALF_M

    def square(v: dict[str, Any]) -> list[list[float]]:
        x0, y0, x1, y1 = v["x"] - h, v["y"] - h, v["x"] + h, v["y"] + h
        return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]

    def clear(v: dict[str, Any]) -> bool:
        """Off the walls and the pillar by 1 m, as a closed room would be: the floor stays
        one piece to cover (next to the pillar it made the cover miss the time limit)."""
        zone = shapely.Polygon(square(v))
        return shapely.Polygon(FLOOR_INNER).contains(zone) and zone.distance(PILLAR) >= 1.0

    explorers = [
        v for v in frame["vehicles"]
        if v["phase"] == "explore" and v["sysid"] in speed and v["x"] is not None
        and all(np.hypot(v["x"] - x, v["y"] - y) > h + 1.5 for x, y in stations) and clear(v)
    ]  # fmt: skip
    if not explorers:
        return None
    return square(min(explorers, key=lambda v: speed[v["sysid"]]))


def _events(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def test_operator_hazard_is_kept_out_of(tmp_path: Path) -> None:
    sim = Sim(tmp_path / "sim", "--seed", 5, "--loss", 0.2)
    run = tmp_path / "run"
    port = free_port(1)  # the plan view: the test reads where the GCS has the vehicles
    gcs = Gcs(sim.fleet_path, run, "--exit-when-deployed", "--web", f"127.0.0.1:{port}")
    try:
        wait_for(lambda: (run / "control.json").exists(), 60, "the control channel")
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 300, "the deployment")
        # Polled in-process: a CLI start-up per poll is CPU the shared host's fleet needs.
        wait_for(
            lambda: (
                (now := send_command(run, "status"))["engine_t"] >= DECLARE_AT_S
                and any(v["speed_m_s"] > 0.5 for v in flying(now))
            ),
            120,
            "the deployment under way",
            poll=0.5,
        )

        # Acknowledged within 1 s (timed without the CLI's own start-up), with its time.
        start = time.monotonic()
        reply = send_command(run, "hazard", polygon=POLYGON)
        took = time.monotonic() - start
        assert reply["ok"] and took < 1.0, (reply, took)
        declared = reply["engine_t"]
        assert declared >= DECLARE_AT_S

        # Malformed declarations: refused with a reason, and the mission flies on.
        for polygon, why in MALFORMED:
            bad = send_command(run, "hazard", polygon=polygon)  # type: ignore[arg-type]
            assert not bad["ok"] and why in bad["reason"], (polygon, bad)
        code, bad, _ = control(run, "hazard", "1,1,inf,5")  # the CLI sends what it parsed
        assert code == 1 and "finite" in bad["reason"], bad
        code, bad, _ = control(run, "hazard", "5,5,1,1")  # the CLI's own check: nothing sent
        assert code == 2 and bad == {}
        code, bad, _ = control(run, "hazard")
        assert code == 2
        assert gcs.proc.poll() is None and status(run)["engine_t"] >= declared

        # A second hazard, on an explorer: it leaves by the shortest way, and stays out.
        wait_for(lambda: send_command(run, "status")["engine_t"] >= CAUGHT_AT_S, 120, "t", poll=0.5)
        second = _around_an_explorer(run, port)
        hazards = [(declared, POLYGON)]
        if second is not None:
            reply = send_command(run, "hazard", polygon=second)
            assert reply["ok"], reply
            hazards.append((reply["engine_t"], second))

        exit_code = gcs.wait(300)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    summary = gcs.summary()
    # 1: the objective not met in time on a host too busy for the law's ticks (as test_deploy)
    assert exit_code == 0 or (exit_code == 1 and "time limit" in summary["exit_reason"]), out
    assert "Traceback" not in out, out
    assert_all_landed(stats, sim.output())

    # The event log: each declaration accepted, with its polygon and time, then the engine's
    # at its next tick; each malformed one refused with its reason.
    events = _events(run)
    ops = [e for e in events if e["source"] == "operator" and e.get("command") == "hazard"]
    accepted = [(e["engine_t"], e["polygon"]) for e in ops if e["ok"]]
    assert accepted == hazards, ops
    assert len(ops) == len(hazards) + len(MALFORMED) + 1
    assert all(e["reason"] for e in ops if not e["ok"])
    engine = [e["engine_t"] for e in events if e["event"] == "hazard_declared"]
    assert len(engine) == len(hazards), engine
    # The next tick is 0.1 engine s on; a host too busy for the law's ticks makes it later.
    assert all(d <= e < d + 5.0 for e, (d, _) in zip(engine, hazards, strict=True)), engine

    # No vehicle's reported position enters a hazard after its declaration; one inside then
    # (flying) leaves it, and once out stays out.
    traj = np.load(run / "trajectory.npz")
    caught, gaps = _kept_out(traj, *hazards[0])
    # The first was where the fleet was going: some vehicle was inside at the declaration or
    # came within 1.5 m of it afterwards (the braking filter holds them 0.45 m off).
    assert caught or min(gaps) < 1.5, (caught, gaps)
    if len(hazards) > 1:
        caught, _ = _kept_out(traj, *hazards[1])
        print(f"second hazard {hazards[1]}: vehicles caught inside {caught}")


def _kept_out(
    traj: Any, declared: float, polygon: list[list[float]]
) -> tuple[list[int], list[float]]:
    """Check that no vehicle enters ``polygon`` after ``declared`` (engine s) unless it was
    inside then, and that one caught flying leaves within LEAVE_S and stays out. Returns the
    sysids caught inside and each vehicle's closest approach afterwards (m)."""
    t, position = traj["t"], traj["position"]
    hazard = shapely.Polygon(polygon)
    after = t >= declared
    assert after.sum() > 50, "too few ticks after the declaration"
    caught = []
    for i, sysid in enumerate(traj["sysid"]):
        p = position[after, i]
        known = np.isfinite(p).all(axis=1)
        inside = np.zeros(len(p), dtype=bool)
        inside[known] = shapely.contains_xy(hazard, p[known, 0], p[known, 1])
        first = int(np.argmax(known))
        out_at = np.flatnonzero(~inside & known)
        back = inside
        if inside[first]:  # caught inside at the declaration
            caught.append(int(sysid))
            if p[first, 2] > ON_FLOOR_M:
                assert len(out_at), f"vehicle {sysid} never left the hazard {polygon}"
                left = t[after][out_at[0]] - declared
                assert left < LEAVE_S, f"vehicle {sysid} took {left:.1f} s to leave {polygon}"
            back = inside[out_at[0] :] if len(out_at) else inside[:0]
        assert not back.any(), (
            f"vehicle {sysid} entered the hazard {polygon} at engine t = "
            f"{t[after][np.flatnonzero(inside)][-1]:.2f} s (declared at {declared} s)"
        )
    gaps = [
        float(np.nanmin(shapely.distance(hazard, shapely.points(position[after, i][:, :2]))))
        for i in range(position.shape[1])
    ]
    return caught, gaps
