"""The fence upload for SITL's proximity sensor, against a pymavlink stand-in mission server."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_vehicle import companion
from sim_vehicle.fleet import scenario_xy
from sim_vehicle.sitl_fence import FenceUpload, Stage, fence_vertices, upload_fleet_fences
from sim_vehicle.urls import LinkUrl
from sim_vehicle.world import load_world
from tests.sim_vehicle.helpers import M, mavutil
from tests.util import free_port


class MissionServer(threading.Thread):
    """An autopilot's mission, parameter and reboot handling, as ArduPilot answers them.

    The first item is asked for with MISSION_REQUEST_INT, the others with MISSION_REQUEST (as
    ArduPilot's MissionItemProtocol does). A reboot drops the connection and keeps silent for
    ``reboot_s``; parameters survive it. ``refuse`` is the MAV_MISSION_RESULT of the final ACK.
    """

    def __init__(self, port: int, sysid: int = 1, refuse: int = 0, reboot_s: float = 1.5) -> None:
        super().__init__(daemon=True)
        self.port, self.sysid, self.refuse, self.reboot_s = port, sysid, refuse, reboot_s
        self.items: dict[int, object] = {}
        self.count = 0
        self.params = {"PRX1_TYPE": 0.0}
        self.reboots = 0
        self.stop = threading.Event()
        self.ready = threading.Event()

    def run(self) -> None:
        conn = mavutil.mavlink_connection(
            f"tcpin:127.0.0.1:{self.port}", source_system=self.sysid, source_component=1
        )
        self.ready.set()
        next_hb = 0.0
        silent_until = 0.0
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                if now < silent_until:
                    time.sleep(0.02)
                    continue
                if now >= next_hb:
                    conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            0, 0, M.MAV_STATE_STANDBY)  # fmt: skip
                    next_hb = now + 0.5
                msg = conn.recv_match(blocking=True, timeout=0.05)
                if msg is None:
                    continue
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                mtype = msg.get_type()
                if mtype == "MISSION_COUNT" and msg.mission_type == M.MAV_MISSION_TYPE_FENCE:
                    self.count, self.items = msg.count, {}
                    conn.mav.mission_request_int_send(*src, 0, M.MAV_MISSION_TYPE_FENCE)
                elif mtype == "MISSION_ITEM_INT" and msg.mission_type == M.MAV_MISSION_TYPE_FENCE:
                    self.items[msg.seq] = msg
                    if msg.seq + 1 < self.count:
                        conn.mav.mission_request_send(*src, msg.seq + 1, M.MAV_MISSION_TYPE_FENCE)
                    else:
                        conn.mav.mission_ack_send(*src, self.refuse, M.MAV_MISSION_TYPE_FENCE)
                elif mtype in ("PARAM_SET", "PARAM_REQUEST_READ"):
                    if mtype == "PARAM_SET":
                        self.params[msg.param_id] = msg.param_value
                    value = self.params.get(msg.param_id, 0.0)
                    conn.mav.param_value_send(msg.param_id.encode(), value,
                                              M.MAV_PARAM_TYPE_INT8, 1, 0)  # fmt: skip
                elif mtype == "COMMAND_LONG" and msg.command == 246:
                    conn.mav.command_ack_send(246, M.MAV_RESULT_ACCEPTED, 0, 0, *src)
                    time.sleep(0.05)
                    self.reboots += 1
                    if conn.port is not None:  # the reboot drops the connection
                        conn.port.close()
                        conn.port = None
                    silent_until = time.monotonic() + self.reboot_s
        finally:
            conn.close()


@pytest.fixture
def server():
    started: list[MissionServer] = []

    def start(**kw: object) -> MissionServer:
        s = MissionServer(free_port(socket.SOCK_STREAM), **kw)
        s.start()
        assert s.ready.wait(5)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop.set()
        s.join(5)


def test_fence_is_the_outline_then_each_obstacle_in_deg_e7() -> None:
    world = load_world("small")
    vertices = fence_vertices(world)
    assert [v.command for v in vertices] == [5001] * 4 + [5002] * 4
    assert all(v.vertex_count == 4 for v in vertices)
    xy = scenario_xy(np.array([v.lat_e7 for v in vertices]) * 1e-7,
                     np.array([v.lon_e7 for v in vertices]) * 1e-7)  # fmt: skip
    outline = np.asarray(world.area.exterior.coords)[:-1]
    pillar = np.asarray(world.obstacles[0].exterior.coords)[:-1]
    assert np.abs(xy - np.vstack([outline, pillar])).max() < 0.02  # degE7 ≈ 1.1 cm


def upload(urls, **kw) -> int:
    world = load_world("small")
    sysids = kw.pop("sysids", [1])
    return asyncio.run(upload_fleet_fences(world, sysids, urls, **kw))


def test_upload_sets_the_parameter_and_reboots(server, capsys) -> None:
    s = server()
    knocks: list[int] = []
    door = socket.create_server(("127.0.0.1", 0))
    door.settimeout(0.1)

    def count_knocks() -> None:  # SITL's SERIAL0 while it waits for a ground station
        while not s.stop.is_set():
            try:
                conn, _ = door.accept()
            except TimeoutError:
                continue
            except OSError:  # closed: the test is over
                return
            knocks.append(1)
            conn.close()

    counter = threading.Thread(target=count_knocks, daemon=True)
    counter.start()
    try:
        status = upload(
            [LinkUrl("tcp", "127.0.0.1", s.port)],
            timeout_s=20,
            knock=[LinkUrl("tcp", "127.0.0.1", door.getsockname()[1])],
        )
    finally:
        s.stop.set()
        counter.join(5)
        door.close()
    assert status == 0, capsys.readouterr().out
    assert "system 1: 8 fence vertices, PRX1_TYPE=10, rebooted" in capsys.readouterr().out
    assert sorted(s.items) == list(range(8))
    first = s.items[0]
    assert (first.command, first.param1, first.frame) == (5001, 4.0, M.MAV_FRAME_GLOBAL)
    assert (s.items[4].command, s.items[4].param1) == (5002, 4.0)
    assert (first.get_srcSystem(), first.get_srcComponent()) == (1, 196)
    assert s.params["PRX1_TYPE"] == 10.0
    assert s.reboots == 1
    assert knocks, "the ground-station port was never knocked on"


def test_upload_without_reboot(server, capsys) -> None:
    s = server()
    assert upload([LinkUrl("tcp", "127.0.0.1", s.port)], reboot=False, timeout_s=20) == 0
    assert s.reboots == 0 and s.params["PRX1_TYPE"] == 10.0


def test_a_refused_fence_fails_with_the_reason(server, capsys) -> None:
    s = server(refuse=M.MAV_MISSION_NO_SPACE)
    assert upload([LinkUrl("tcp", "127.0.0.1", s.port)], timeout_s=20) == 1
    assert "fence upload refused: MAV_MISSION_NO_SPACE" in capsys.readouterr().out
    assert s.params["PRX1_TYPE"] == 0.0


def test_a_silent_vehicle_times_out_naming_the_stage(capsys) -> None:
    port = free_port(socket.SOCK_STREAM)
    assert upload([LinkUrl("tcp", "127.0.0.1", port)], timeout_s=1.5) == 1
    assert "timed out after 1.5 s waiting for the autopilot's heartbeat" in capsys.readouterr().out


def test_cli_uploads_to_every_vehicle_of_the_fleet(server, tmp_path: Path, capsys) -> None:
    a, b = server(sysid=1), server(sysid=2)
    fleet = {
        "scenario": "small",
        "vehicles": [
            {"url": "udpin:127.0.0.1:14550", "sysid": 1, "uwb_node": 1, "origin": [1.0, 10.0]},
            {"url": "udpin:127.0.0.1:14551", "sysid": 2, "uwb_node": 2, "origin": [2.0, 10.0]},
        ],
    }
    (tmp_path / "fleet.yaml").write_text(yaml.safe_dump(fleet))
    template = f"tcp:127.0.0.1:{{{a.port}+{b.port - a.port}*i}}"
    argv = ["--fleet", str(tmp_path / "fleet.yaml"), "--url-template", template, "--upload-fence"]
    assert companion.main([*argv, "--timeout", "20"]) == 0, capsys.readouterr().out
    assert a.params["PRX1_TYPE"] == b.params["PRX1_TYPE"] == 10.0
    assert a.reboots == b.reboots == 1


def test_state_machine_ignores_other_systems_and_components() -> None:
    from sim_vehicle.protocol import Decoder, Encoder

    up = FenceUpload(1, fence_vertices(load_world("small")), Encoder(1, 196))
    for sysid, compid in ((2, 1), (1, 190)):
        (msg,) = Decoder().feed(Encoder(sysid, compid).pack(
            M.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)))  # fmt: skip
        up.receive(msg, 0.0)
    assert up.stage is Stage.WAIT_HEARTBEAT
    (msg,) = Decoder().feed(Encoder(1, 1).pack(M.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)))
    up.receive(msg, 0.0)
    assert up.stage is Stage.UPLOAD
    (count,) = Decoder().feed(b"".join(up.poll(0.0)))
    assert count.get_type() == "MISSION_COUNT" and count.count == 8
    assert count.mission_type == M.MAV_MISSION_TYPE_FENCE
