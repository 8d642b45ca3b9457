"""MAVLink links to vehicles (pymavlink): URLs, heartbeats, commands, modes, setpoints.

The ground-station side of MAVLink, shaped like Skybrush server's MAVLink extension:
``network`` (links and clocks, asyncio) → ``driver`` (vehicles created lazily from heartbeats,
keyed by system id) → ``vehicle`` (telemetry, command protocol), with ``autopilots/`` holding
one class per firmware flavor. The MAVLink work is sans-IO: ``codec`` (bytes in, messages out,
signing, sequence-gap link quality), ``telemetry`` decoders, ``commands`` (COMMAND_LONG/ACK
state machine); ``links`` is the only module that touches sockets and serial ports.

Use from asyncio::

    from vehicle_bridge import Network, CommandError

    net = Network(["udpin:127.0.0.1:14540", "tcp:127.0.0.1:5760"],
                  signing_key=None,        # or a key file path (32 raw bytes / 64 hex chars)
                  tlog_dir="runs/logs",    # one .tlog per link, or None
                  on_event=events.append,  # BridgeEvent(kind, sysid, detail, time)
                  setpoint_rate_hz=10)
    await net.start()
    missing = await net.wait_for_vehicles({1, 2, 3}, timeout=30)   # set of absent sysids
    v = net.vehicles[1]                     # Vehicle; v.flavor is "px4" or "ardupilot"
    await v.request_rates({"LOCAL_POSITION_NED": 10, v.autopilot.obstacle_message: 5})
    await v.set_ekf_origin(lat, lon, alt)   # ArduPilot without GPS: once, before arming
    await v.arm()                           # PX4: local position → arm
                                            # ArduPilot: EKF position → GUIDED → arm
    await v.takeoff(1.5)                    # returns at 90 % of the altitude
    await v.start_velocity_control()        # PX4: stream, then OFFBOARD; ArduPilot: stream
    v.set_velocity_ned(0.5, 0.0, 0.0)       # stored; the fleet streamer sends it (NaN raises)
    await v.land(); await v.wait_disarmed(20)
    await v.command_long(cmd, p1, ..., p7)  # CommandOutcome, or raises CommandError
    results = await net.land_all(timeout=30)  # Ctrl-C path: land all that took off
    await net.close()                       # stops clocks, closes links, flushes tlogs

Telemetry (``v.telemetry``): ``position_ned``, ``velocity_ned`` (m, m/s, local NED),
``attitude`` (roll, pitch, yaw rad), ``armed``, ``mode`` (e.g. "OFFBOARD", "GUIDED"),
``landed_state``, ``position_valid`` (EKF_STATUS_REPORT / ESTIMATOR_STATUS flags; ask a PX4
link that does not stream ESTIMATOR_STATUS for it), ``ekf_origin``, ``obstacle_distances``
(:class:`ObstacleDistances`, metres per sector, with ``receive_time``, ``source`` and
``widths_rad``: the one scan of the vehicle, from PX4's OBSTACLE_DISTANCE, a companion
component's OBSTACLE_DISTANCE or ArduPilot's 8 DISTANCE_SENSOR proximity sectors; see
:mod:`vehicle_bridge.telemetry`), ``obstacle_sources`` (the latest scan per source),
``distance_sensors`` (latest DISTANCE_SENSOR per orientation, e.g. the downward rangefinder),
``statustexts``, ``last_heartbeat`` (monotonic s), ``link_quality`` (:class:`LinkQuality`).

Events (``BridgeEvent.kind``): see :mod:`vehicle_bridge.events`.
"""

from .codec import LinkQuality, MavlinkCodec
from .commands import CommandOutcome, CommandTransaction
from .errors import (
    BridgeError,
    CommandError,
    LinkOpenError,
    LinkUrlError,
    SetpointError,
    SigningKeyError,
    UnsupportedAutopilotError,
    VehicleStateError,
    VehicleTimeoutError,
)
from .events import BridgeEvent
from .network import Network
from .telemetry import ObstacleDistances, RangeReading, StatusText, Telemetry
from .tlog import TlogWriter
from .urls import LinkSpec, parse_url
from .vehicle import Vehicle

__all__ = [
    "BridgeError",
    "BridgeEvent",
    "CommandError",
    "CommandOutcome",
    "CommandTransaction",
    "LinkOpenError",
    "LinkQuality",
    "LinkSpec",
    "LinkUrlError",
    "MavlinkCodec",
    "Network",
    "ObstacleDistances",
    "RangeReading",
    "SetpointError",
    "SigningKeyError",
    "StatusText",
    "Telemetry",
    "TlogWriter",
    "UnsupportedAutopilotError",
    "Vehicle",
    "VehicleStateError",
    "VehicleTimeoutError",
    "parse_url",
]
