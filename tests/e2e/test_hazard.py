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

# `small` is 20 m × 20 m, the start box on the west wall ([0, 5] × [7.5, 12.5]), the pillar at
# [12, 13.5] × [11, 12.5]. At engine t ≈ 6 s the explorers fan out east from x ≈ 5..11: the
# south-east corner is floor they are heading into (`gcs simulate --scenario small --seed 5
# --hazard 14,0,20,7@8`: the closest approach 0.75 m, the rest covered by 32 s).
RECT = (14.0, 0.0, 20.0, 7.0)
POLYGON = [[RECT[0], RECT[1]], [RECT[2], RECT[1]], [RECT[2], RECT[3]], [RECT[0], RECT[3]]]
DECLARE_AT_S = 6.0  # engine s
LEAVE_S = 20.0  # engine s for a vehicle caught inside to be out (v_max 2.5 m/s: ≤ 7 m to go)
ON_FLOOR_M = 0.1  # a vehicle this low is landed (a station: it does not fly out)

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


def _events(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def test_operator_hazard_is_kept_out_of(tmp_path: Path) -> None:
    sim = Sim(tmp_path / "sim", "--seed", 5, "--loss", 0.2)
    run = tmp_path / "run"
    gcs = Gcs(sim.fleet_path, run, "--exit-when-deployed", "--no-web")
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

    # The event log: the one declaration accepted, with its polygon and time, then the
    # engine's at its next tick; each malformed one refused with its reason.
    events = _events(run)
    ops = [e for e in events if e["source"] == "operator" and e.get("command") == "hazard"]
    accepted = [e for e in ops if e["ok"]]
    assert len(accepted) == 1 and accepted[0]["polygon"] == POLYGON, ops
    assert accepted[0]["engine_t"] == declared
    assert len(ops) == 1 + len(MALFORMED) + 1 and all(e["reason"] for e in ops if not e["ok"])
    engine = [e for e in events if e["event"] == "hazard_declared"]
    assert len(engine) == 1 and declared <= engine[0]["engine_t"] < declared + 1.0, engine

    # No vehicle's reported position enters the hazard after the declaration; one inside then
    # (flying) leaves it, and once out stays out.
    traj = np.load(run / "trajectory.npz")
    t, position = traj["t"], traj["position"]
    hazard = shapely.Polygon(POLYGON)
    after = t >= declared
    assert after.sum() > 50, "too few ticks after the declaration"
    report = []
    for i, sysid in enumerate(traj["sysid"]):
        p = position[after, i]
        known = np.isfinite(p).all(axis=1)
        inside = np.zeros(len(p), dtype=bool)
        inside[known] = shapely.contains_xy(hazard, p[known, 0], p[known, 1])
        first = int(np.argmax(known))
        out_at = np.flatnonzero(~inside & known)
        if inside[first]:  # caught inside at the declaration
            if p[first, 2] > ON_FLOOR_M:
                assert len(out_at), f"vehicle {sysid} never left the hazard"
                assert t[after][out_at[0]] - declared < LEAVE_S, f"vehicle {sysid} left late"
            if not len(out_at):
                continue
            back = inside[out_at[0] :]
        else:
            back = inside
        assert not back.any(), (
            f"vehicle {sysid} entered the hazard at engine t = "
            f"{t[after][np.flatnonzero(inside)][0]:.2f} s (declared at {declared} s)"
        )
        report.append((int(sysid), bool(inside[first])))
    # The hazard was where the fleet was going: some vehicle was inside at the declaration or
    # came within 1.5 m of it afterwards (the braking filter holds them 0.45 m off).
    gaps = [
        np.nanmin(shapely.distance(hazard, shapely.points(position[after, i][:, :2])))
        for i in range(position.shape[1])
    ]
    assert any(caught for _, caught in report) or min(gaps) < 1.5, (report, gaps)
