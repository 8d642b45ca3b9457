"""Bad input ends `gcs run` with a clear error naming the problem, exit code 2, no traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.e2e.helpers import Sim, run_gcs
from tests.util import free_port

GOOD = {
    "scenario": "small",
    "vehicles": [
        {"url": "udpin:127.0.0.1:14600", "sysid": 1, "uwb_node": 1, "origin": [1.0, 16.0]},
        {"url": "udpin:127.0.0.1:14600", "sysid": 2, "uwb_node": 2, "origin": [2.0, 16.0]},
        {"url": "udpin:127.0.0.1:14600", "sysid": 3, "uwb_node": 3, "origin": [3.0, 16.0]},
    ],
    "uwb": {"url": "socket://127.0.0.1:7000", "protocol": "nlink"},
}


def fleet_with(tmp_path: Path, doc: object, name: str = "fleet.yaml") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    return path


def edited(**changes: object) -> dict:
    doc = yaml.safe_load(yaml.safe_dump(GOOD))
    for dotted, value in changes.items():
        *head, last = dotted.split("__")
        target = doc
        for part in head:
            target = target[int(part)] if part.isdigit() else target[part]
        if value is KeyError:
            del target[last]
        else:
            target[int(last) if last.isdigit() else last] = value
    return doc


@pytest.mark.parametrize(
    ("doc", "field", "words"),
    [
        (edited(vehicles=KeyError), "vehicles", "Field required"),  # uwb is optional now
        (edited(vehicles__1__sysid="two"), "vehicles.1.sysid", "valid integer"),
        (edited(vehicles__0__url="udpin:127.0.0.1:port"), "vehicles.0.url", "not an integer"),
        (edited(vehicles__2__url="carrier-pigeon:x"), "vehicles.2.url", "unknown scheme"),
        (edited(vehicles__0__origin=[1.0]), "vehicles.0.origin.1", "Field required"),
        (edited(vehicles__1__sysid=1), None, "vehicles.1.sysid 1 repeats vehicles.0.sysid"),
        (edited(uwb__protocol="morse"), "uwb.protocol", "unknown protocol"),
        (edited(setpoint_rate_hz=1.0), "setpoint_rate_hz", "greater than or equal to 4"),
        (edited(surprise=1), "surprise", "Extra inputs"),
        (
            edited(timeouts={"setpoint_stale_s": 0.1}),
            None,
            "timeouts.setpoint_stale_s 0.1 s is shorter than two setpoint periods",
        ),
    ],
    ids=[
        "missing-vehicles",
        "sysid-type",
        "url-port",
        "url-scheme",
        "origin",
        "duplicate-sysid",
        "uwb-protocol",
        "rate",
        "unknown-field",
        "stale-under-two-ticks",
    ],
)
def test_bad_fleet_file_names_the_field(
    tmp_path: Path, doc: dict, field: str | None, words: str
) -> None:
    result = run_gcs("run", "--fleet", fleet_with(tmp_path, doc), "--out", tmp_path / "run")
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert field is None or f"field '{field}'" in result.stderr, result.stderr
    assert words in result.stderr, result.stderr


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (None, "cannot read fleet file"),
        ("vehicles: [unclosed", "not valid YAML"),
        ("- just\n- a list\n", "expected a mapping"),
    ],
    ids=["missing-file", "bad-yaml", "not-a-mapping"],
)
def test_unreadable_fleet_file(tmp_path: Path, text: str | None, words: str) -> None:
    path = tmp_path / "fleet.yaml"
    if text is not None:
        path.write_text(text)
    result = run_gcs("run", "--fleet", path)
    assert result.returncode == 2 and words in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_scenario(tmp_path: Path) -> None:
    result = run_gcs("run", "--fleet", fleet_with(tmp_path, edited(scenario="atlantis")))
    assert result.returncode == 2 and "atlantis" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_missing_signing_key_file(tmp_path: Path) -> None:
    doc = edited(signing={"key_file": "nowhere.key"})
    result = run_gcs("run", "--fleet", fleet_with(tmp_path, doc))
    assert result.returncode == 2 and "signing.key_file" in result.stderr, result.stderr


def test_unreachable_vehicles_are_listed(tmp_path: Path) -> None:
    port = free_port()  # nobody sends there
    doc = edited(timeouts={"connect_s": 2})
    for v in doc["vehicles"]:
        v["url"] = f"udpin:127.0.0.1:{port}"
    doc["vehicles"][2]["url"] = f"tcp:127.0.0.1:{free_port(kind=1)}"  # nothing listens
    result = run_gcs("run", "--fleet", fleet_with(tmp_path, doc), "--out", tmp_path / "run")
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert "3 of 3 vehicle(s) not heard" in result.stderr
    for sysid in (1, 2, 3):
        assert f"sysid {sysid} at " in result.stderr
    assert (tmp_path / "run" / "summary.json").exists()  # the run directory is still written


def test_signing_mismatch(tmp_path: Path) -> None:
    key = tmp_path / "vehicles.key"
    key.write_bytes(bytes(range(32)))
    other = tmp_path / "other.key"
    other.write_bytes(bytes(range(1, 33)))
    sim = Sim(tmp_path / "sim", "--signing-key", key, count=3)
    try:
        wrong = sim.write_fleet(
            tmp_path / "wrong.yaml",
            signing={"key_file": str(other)},
            timeouts={"connect_s": 3},
        )
        result = run_gcs("run", "--fleet", wrong, "--out", tmp_path / "run1")
        assert result.returncode == 2, result.stdout + result.stderr
        assert "refused for a missing or wrong signature" in result.stderr, result.stderr
        unkeyed = dict(sim.fleet)
        unkeyed.pop("signing")
        unkeyed_path = fleet_with(tmp_path, unkeyed, "unkeyed.yaml")
        result = run_gcs("run", "--fleet", unkeyed_path, "--out", tmp_path / "run2")
        assert result.returncode == 2, result.stdout + result.stderr
        assert "sign their MAVLink frames but the fleet file has no signing key" in result.stderr
        for r in (result,):
            assert "Traceback" not in r.stderr + r.stdout
    finally:
        stats = sim.stop()
    # Nothing was flown on a mismatched key.
    assert all(not v["armed"] for v in stats["vehicles"])


def test_unreachable_uwb_console(tmp_path: Path) -> None:
    sim = Sim(tmp_path / "sim", count=3)
    try:
        fleet = sim.write_fleet(
            tmp_path / "fleet.yaml",
            uwb={"url": f"socket://127.0.0.1:{free_port(kind=1)}", "protocol": "nlink"},
        )
        result = run_gcs("run", "--fleet", fleet, "--out", tmp_path / "run")
    finally:
        stats = sim.stop()
    assert result.returncode == 2, result.stdout + result.stderr
    assert "uwb: cannot open UWB port" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert all(not v["armed"] for v in stats["vehicles"])


@pytest.mark.parametrize(
    ("flavor", "fix"),
    [("px4", "enable collision prevention (CP_DIST > 0"), ("ardupilot", "PRX1_TYPE")],
)
def test_vehicle_without_obstacle_ranges_fails_preflight(
    tmp_path: Path, flavor: str, fix: str
) -> None:
    """No eyes, no flight: the error names what to set up on that autopilot."""
    sim = Sim(tmp_path / "sim", "--flavor", flavor, "--no-obstacle-sensor", count=3)
    try:
        fleet = sim.write_fleet(tmp_path / "fleet.yaml", timeouts={"preflight_s": 45})
        result = run_gcs("run", "--fleet", fleet, "--out", tmp_path / "run", timeout=120)
    finally:
        stats = sim.stop()
    out = result.stdout + result.stderr
    assert result.returncode == 2, out
    assert "preflight failed for 3 vehicle(s)" in result.stderr, out
    assert "no obstacle ranges heard: " in result.stderr and fix in result.stderr, out
    assert "Traceback" not in out
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").open()]
    preflight = [e for e in events if e["event"] == "preflight"]
    assert len(preflight) == 3 and all(e["obstacle_sources"] == [] for e in preflight)
    assert all(not v["armed"] for v in stats["vehicles"])
