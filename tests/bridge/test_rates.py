"""Message-rate requests: SET_MESSAGE_INTERVAL, falling back to REQUEST_DATA_STREAM."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.bridge.conftest import run, until
from tests.bridge.peer import ARDUPILOT, PX4, Transport
from tests.util import free_port
from vehicle_bridge import Network

INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
RATES = {"LOCAL_POSITION_NED": 10, "ATTITUDE": 5, "OBSTACLE_DISTANCE": 5, "EKF_STATUS_REPORT": 2}


async def vehicle(make_peer, flavor, **kwargs):
    port = free_port()
    net = Network([f"udpin:127.0.0.1:{port}"])
    await net.start()
    peer = make_peer(Transport.udp_to("127.0.0.1", port), (1,), flavor, **kwargs)
    assert await net.wait_for_vehicles({1}, timeout=10) == set()
    return net, peer


def test_set_message_interval_per_message(make_peer) -> None:
    async def main():
        net, peer = await vehicle(make_peer, PX4)
        try:
            methods = await net.vehicles[1].request_rates(RATES)
        finally:
            await net.close()
        assert set(methods.values()) == {"SET_MESSAGE_INTERVAL"}
        asked = {int(m.param1): m.param2 for m in peer.messages("COMMAND_LONG")}
        assert asked == {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: pytest.approx(100_000),
            mavlink.MAVLINK_MSG_ID_ATTITUDE: pytest.approx(200_000),
            mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: pytest.approx(200_000),
            mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: pytest.approx(500_000),
        }
        assert peer.messages("REQUEST_DATA_STREAM") == []

    run(main())


@pytest.mark.parametrize(
    "answer", [None, mavlink.MAV_RESULT_UNSUPPORTED], ids=["ignored", "unsupported"]
)
def test_fallback_to_request_data_stream(make_peer, answer) -> None:
    async def main():
        net, peer = await vehicle(make_peer, ARDUPILOT, results={INTERVAL: [answer]})
        try:
            methods = await net.vehicles[1].request_rates(RATES)
            await until(lambda: len(peer.messages("REQUEST_DATA_STREAM")) == 3)
        finally:
            await net.close()
        assert set(methods.values()) == {"REQUEST_DATA_STREAM"}
        # the vehicle is asked once (4 sends if silent); the rest go straight to the fallback
        intervals = peer.messages("COMMAND_LONG")
        assert {int(m.param1) for m in intervals} == {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
        assert len(intervals) == (4 if answer is None else 1)
        streams = {
            m.req_stream_id: (m.req_message_rate, m.start_stop)
            for m in peer.messages("REQUEST_DATA_STREAM")
        }
        assert streams == {
            mavlink.MAV_DATA_STREAM_POSITION: (10, 1),
            mavlink.MAV_DATA_STREAM_EXTRA1: (5, 1),
            mavlink.MAV_DATA_STREAM_EXTRA3: (5, 1),  # OBSTACLE_DISTANCE 5 and EKF 2: the max
        }
        assert all(m.target_system == 1 for m in peer.messages("REQUEST_DATA_STREAM"))

    run(main())


def test_a_fallback_stream_asked_off_keeps_what_another_message_needs(make_peer) -> None:
    """LOCAL_POSITION_NED set by SET_MESSAGE_INTERVAL, then the vehicle stops answering: the
    rest go by stream, and GLOBAL_POSITION_INT's 0 Hz must not stop the POSITION stream."""

    async def main():
        net, peer = await vehicle(make_peer, ARDUPILOT, results={INTERVAL: [0, None]})
        rates = {"LOCAL_POSITION_NED": 10, "ATTITUDE": 5, "GLOBAL_POSITION_INT": 0}
        try:
            methods = await net.vehicles[1].request_rates(rates)
            await until(lambda: len(peer.messages("REQUEST_DATA_STREAM")) == 2)
        finally:
            await net.close()
        assert methods == {
            "LOCAL_POSITION_NED": "SET_MESSAGE_INTERVAL",
            "ATTITUDE": "REQUEST_DATA_STREAM",
            "GLOBAL_POSITION_INT": "REQUEST_DATA_STREAM",
        }
        streams = {
            m.req_stream_id: (m.req_message_rate, m.start_stop)
            for m in peer.messages("REQUEST_DATA_STREAM")
        }
        assert streams == {
            mavlink.MAV_DATA_STREAM_POSITION: (10, 1),  # not stopped: LOCAL_POSITION_NED is in it
            mavlink.MAV_DATA_STREAM_EXTRA1: (5, 1),
        }

    run(main())


def test_unknown_message_name_is_a_clear_error(make_peer) -> None:
    async def main():
        net, _ = await vehicle(make_peer, PX4)
        try:
            with pytest.raises(ValueError, match="vehicle 1: unknown MAVLink message 'LOCAL_POS'"):
                await net.vehicles[1].request_rates({"LOCAL_POS": 10})
        finally:
            await net.close()

    run(main())
