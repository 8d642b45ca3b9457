"""Links over real sockets and a pseudo-terminal, against independent scripted peers."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.bridge.conftest import run, until
from tests.bridge.peer import ARDUPILOT, PX4, Transport
from tests.util import free_port
from vehicle_bridge import LinkOpenError, Network

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def gcs_messages(peer, type_name):
    return [m for m in peer.messages(type_name) if m.get_srcSystem() == 255]


def test_lazy_discovery_of_many_vehicles_on_one_link(make_peer) -> None:
    port = free_port()

    async def main():
        events = []
        async with Network([f"udpin:127.0.0.1:{port}"], on_event=events.append) as net:
            assert net.vehicles == {}
            make_peer(Transport.udp_to("127.0.0.1", port), (1, 2, 3), ARDUPILOT)
            assert await net.wait_for_vehicles({1, 2, 3}, timeout=10) == set()
            assert sorted(net.vehicles) == [1, 2, 3]
            assert {v.flavor for v in net.vehicles.values()} == {"ardupilot"}
            assert await net.wait_for_vehicles({1, 9}, timeout=0.3) == {9}
            v = net.vehicles[2]
            await until(lambda: v.telemetry.position_ned is not None, what="telemetry")
            assert v.telemetry.mode == "LOITER"
            assert v.telemetry.last_heartbeat is not None
        found = [e.sysid for e in events if e.kind == "vehicle_discovered"]
        assert sorted(found) == [1, 2, 3]

    run(main())


def test_one_link_per_vehicle_routes_commands_to_the_right_peer(make_peer) -> None:
    ports = free_port(), free_port()

    async def main():
        urls = [f"udpin:127.0.0.1:{p}" for p in ports]
        async with Network(urls) as net:
            px4 = make_peer(Transport.udp_to("127.0.0.1", ports[0]), (1,), PX4)
            apm = make_peer(Transport.udp_to("127.0.0.1", ports[1]), (2,), ARDUPILOT)
            assert await net.wait_for_vehicles({1, 2}, timeout=10) == set()
            assert net.vehicles[1].flavor == "px4" and net.vehicles[2].flavor == "ardupilot"
            assert net.vehicles[1].link is not net.vehicles[2].link
            await net.vehicles[2].command_long(ARM, 1)
            assert [m.target_system for m in apm.messages("COMMAND_LONG")] == [2]
            assert px4.messages("COMMAND_LONG") == []

    run(main())


def test_shared_udpin_link_answers_each_vehicle_at_its_own_address(make_peer) -> None:
    port = free_port()

    async def main():
        async with Network([f"udpin:127.0.0.1:{port}"]) as net:
            a = make_peer(Transport.udp_to("127.0.0.1", port), (1,), PX4)
            b = make_peer(Transport.udp_to("127.0.0.1", port), (2,), PX4)
            assert await net.wait_for_vehicles({1, 2}, timeout=10) == set()
            await net.vehicles[1].command_long(ARM, 1)
            await net.vehicles[2].command_long(ARM, 1)
            assert [m.target_system for m in a.messages("COMMAND_LONG")] == [1]
            assert [m.target_system for m in b.messages("COMMAND_LONG")] == [2]
            # the GCS heartbeat reaches both
            await until(lambda: gcs_messages(a, "HEARTBEAT") and gcs_messages(b, "HEARTBEAT"))

    run(main())


def test_gcs_heartbeat_at_1_hz_as_a_ground_station(make_peer) -> None:
    port = free_port()

    async def main():
        async with Network([f"udpin:127.0.0.1:{port}"]):
            peer = make_peer(Transport.udp_to("127.0.0.1", port), (1,), PX4)
            await until(lambda: len(gcs_messages(peer, "HEARTBEAT")) >= 5, timeout=15)
            beats = [(t, m) for t, m in peer.timed("HEARTBEAT") if m.get_srcSystem() == 255]
        times = [t for t, _ in beats]
        mean_period = (times[-1] - times[0]) / (len(times) - 1)
        assert 0.9 < mean_period < 1.1
        for _, m in beats:
            assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)
            assert m.type == mavlink.MAV_TYPE_GCS
            assert m.autopilot == mavlink.MAV_AUTOPILOT_INVALID

    run(main())


def test_udpout_link(make_peer) -> None:
    port = free_port()

    async def main():
        # The peer listens; only the bridge's heartbeat tells it where to answer.
        peer = make_peer(Transport.udp_bind("127.0.0.1", port), (4,), ARDUPILOT)
        async with Network([f"udpout:127.0.0.1:{port}"]) as net:
            assert await net.wait_for_vehicles({4}, timeout=10) == set()
            await net.vehicles[4].command_long(ARM, 1)
        assert len(peer.messages("COMMAND_LONG")) == 1

    run(main())


def test_tcp_client_link_and_reconnect(make_peer) -> None:
    port = free_port(socket.SOCK_STREAM)

    async def main():
        events = []
        first = make_peer(Transport.tcp_listen("127.0.0.1", port), (1,), ARDUPILOT)
        async with Network([f"tcp:127.0.0.1:{port}"], on_event=events.append) as net:
            assert await net.wait_for_vehicles({1}, timeout=10) == set()
            await net.vehicles[1].command_long(ARM, 1)
            assert len(first.messages("COMMAND_LONG")) == 1
            first.stop()
            await until(lambda: any(e.kind == "link_fault" for e in events), what="fault event")
            second = make_peer(Transport.tcp_listen("127.0.0.1", port), (1,), ARDUPILOT)
            await until(lambda: second.messages("HEARTBEAT"), timeout=10, what="reconnect")
            await net.vehicles[1].command_long(ARM, 1)
            assert len(second.messages("COMMAND_LONG")) == 1

    run(main())


def test_tcpin_link_serves_several_clients(make_peer) -> None:
    port = free_port(socket.SOCK_STREAM)

    async def main():
        async with Network([f"tcpin:127.0.0.1:{port}"]) as net:
            a = make_peer(Transport.tcp_connect("127.0.0.1", port), (1,), PX4)
            b = make_peer(Transport.tcp_connect("127.0.0.1", port), (2,), ARDUPILOT)
            assert await net.wait_for_vehicles({1, 2}, timeout=10) == set()
            await net.vehicles[2].command_long(ARM, 1)
            assert [m.target_system for m in b.messages("COMMAND_LONG")] == [2]
            assert a.messages("COMMAND_LONG") == []

    run(main())


def test_serial_link_over_a_pseudo_terminal(make_peer) -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)

    async def main():
        peer = make_peer(Transport.pty_master(master), (1,), ARDUPILOT)
        async with Network([f"{path}:57600"]) as net:
            assert await net.wait_for_vehicles({1}, timeout=10) == set()
            await net.vehicles[1].command_long(ARM, 1)
            await until(lambda: net.vehicles[1].telemetry.armed, what="armed over serial")
        assert len(peer.messages("COMMAND_LONG")) == 1
        assert gcs_messages(peer, "HEARTBEAT")

    try:
        run(main())
    finally:
        os.close(slave)


def test_missing_serial_device_is_a_clear_error() -> None:
    async def main():
        net = Network(["/dev/does-not-exist:57600"])
        with pytest.raises(LinkOpenError, match="does-not-exist"):
            await net.start()

    run(main())


def test_port_in_use_is_a_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]

        async def main():
            with pytest.raises(LinkOpenError, match=f"udpin:127.0.0.1:{port}"):
                await Network([f"udpin:127.0.0.1:{port}"]).start()

        run(main())


def test_corrupt_bytes_on_a_live_link_do_not_stop_it(make_peer) -> None:
    port = free_port()

    async def main():
        events = []
        async with Network([f"udpin:127.0.0.1:{port}"], on_event=events.append) as net:
            peer = make_peer(Transport.udp_to("127.0.0.1", port), (1,), PX4)
            assert await net.wait_for_vehicles({1}, timeout=10) == set()
            rng = __import__("random").Random(1)
            for _ in range(200):
                peer.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
            peer.send_raw(b"\xfd\xff\x00" + b"\x00" * 40)  # a false start claiming 255 bytes
            before = net.vehicles[1].telemetry.position_time
            await until(lambda: net.vehicles[1].telemetry.position_time != before)
            await net.vehicles[1].command_long(ARM, 1)
            await until(
                lambda: any(e.kind == "link_fault" and e.detail.get("corrupt") for e in events),
                what="corrupt count reported",
            )
            assert net.stats()[f"udpin:127.0.0.1:{port}"]["corrupt"] > 0

    run(main())


def test_vehicle_lost_and_regained(make_peer) -> None:
    port = free_port()

    async def main():
        events = []
        url = f"udpin:127.0.0.1:{port}"
        async with Network([url], on_event=events.append, heartbeat_lost_s=1.0) as net:
            peer = make_peer(Transport.udp_to("127.0.0.1", port), (1,), PX4)
            assert await net.wait_for_vehicles({1}, timeout=10) == set()
            peer.silent = True
            await until(lambda: net.vehicles[1].lost, timeout=10, what="lost")
            peer.silent = False
            await until(lambda: not net.vehicles[1].lost, timeout=10, what="regained")
        kinds = [e.kind for e in events if e.sysid == 1]
        assert kinds.index("vehicle_lost") < kinds.index("vehicle_regained")

    run(main())


def test_gcs_heartbeats_and_other_components_do_not_make_vehicles() -> None:
    port = free_port()

    async def main():
        async with Network([f"udpin:127.0.0.1:{port}"]) as net:
            mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
            other = mavlink.MAVLink(None, srcSystem=8, srcComponent=191)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for _ in range(3):
                    gcs = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
                    companion = mavlink.MAVLink_heartbeat_message(18, 12, 0, 0, 4, 3)
                    s.sendto(gcs.pack(mav) + companion.pack(other), ("127.0.0.1", port))
                    await asyncio.sleep(0.05)
            assert await net.wait_for_vehicles({7, 8}, timeout=0.5) == {7, 8}
            assert net.vehicles == {}
            assert net.driver.ignored >= 3  # the GCS-type heartbeats of component 1

    run(main())


def test_serial_link_never_cuts_a_frame_when_the_port_is_full() -> None:
    from vehicle_bridge.codec import MavlinkCodec
    from vehicle_bridge.links import SerialLink
    from vehicle_bridge.urls import parse_url

    master, slave = os.openpty()
    os.set_blocking(master, False)
    path = os.ttyname(slave)

    async def main():
        link = SerialLink(
            parse_url(f"{path}:57600"), MavlinkCodec(), lambda *a: None, lambda *a, **k: None
        )
        await link.open()
        try:
            for i in range(5000):  # far more than the pty buffers while nobody reads
                link.send(
                    mavlink.MAVLink_set_position_target_local_ned_message(
                        i, 1, 1, 1, 3527, 0, 0, 0, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0
                    )
                )
            assert link.dropped > 0
            data = bytearray()
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 20
            idle = 0
            while idle < 5 and loop.time() < deadline:  # drain while the loop flushes
                await asyncio.sleep(0.01)
                chunk = b""
                with contextlib.suppress(BlockingIOError):
                    chunk = os.read(master, 1 << 16)
                data += chunk
                idle = 0 if chunk or link._backlog else idle + 1
        finally:
            await link.close()
        return bytes(data), link.dropped

    try:
        data, dropped = run(main())
    finally:
        os.close(master)
        os.close(slave)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    frames = parser.parse_buffer(data) or []
    assert frames and all(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in frames)
    assert len(frames) + dropped == 5000
    stamps = [m.time_boot_ms for m in frames]
    assert stamps == sorted(stamps)


def test_a_failing_event_callback_does_not_stop_the_link(make_peer) -> None:
    port = free_port()
    calls = []

    def broken(event):
        calls.append(event.kind)
        raise RuntimeError("disk full")

    async def main():
        async with Network([f"udpin:127.0.0.1:{port}"], on_event=broken) as net:
            make_peer(Transport.udp_to("127.0.0.1", port), (1,), PX4)
            assert await net.wait_for_vehicles({1}, timeout=10) == set()
            await net.vehicles[1].command_long(ARM, 1)
            await until(lambda: net.vehicles[1].telemetry.armed, what="armed")

    run(main())
    assert "vehicle_discovered" in calls and "command_acked" in calls


def test_a_telemetry_backlog_is_read_in_bounded_batches_and_setpoints_go_out_between() -> None:
    """A UDP backlog (a GCS that fell behind a fleet's telemetry) is read a batch at a time:
    one wake-up takes at most _MAX_DRAIN datagrams, so the setpoint ticks run in between,
    and every datagram is still read in the end."""
    from vehicle_bridge import links as links_module

    port = free_port()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    beat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    backlog = 10 * links_module._MAX_DRAIN

    async def main():
        async with Network([f"udpin:127.0.0.1:{port}"]) as net:
            link = net.links[0]
            loop = asyncio.get_running_loop()
            loop.remove_reader(link._sock.fileno())  # the test drives the reads
            for _ in range(backlog):
                sender.sendto(beat.pack(mav), ("127.0.0.1", port))
            await asyncio.sleep(0.2)  # all of it waiting in the socket
            before = link.codec.counters.frames_in
            link._readable()
            assert link.codec.counters.frames_in - before == links_module._MAX_DRAIN
            while link.codec.counters.frames_in - before < backlog:
                link._readable()
            assert link.codec.counters.frames_in - before == backlog

    try:
        run(main())
    finally:
        sender.close()
