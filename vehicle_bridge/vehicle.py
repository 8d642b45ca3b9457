"""One vehicle as the GCS sees it: telemetry, the command protocol, and flight sequences.

Vehicles are created by the driver from the first autopilot HEARTBEAT of a system id; the GCS
never constructs them. All coroutines run on the network's event loop.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilots.base import Autopilot
from .codec import LinkQuality
from .commands import CommandOutcome, CommandTransaction
from .errors import CommandError, SetpointError, VehicleTimeoutError, command_name
from .telemetry import Telemetry

if TYPE_CHECKING:
    from .links import Link

#: Where REQUEST_DATA_STREAM finds each message on ArduPilot (GCS_Common.cpp stream tables).
#: OBSTACLE_DISTANCE is not in ArduPilot's tables (ArduPilot never sends it: its proximity
#: sectors are DISTANCE_SENSOR, in EXTRA3); a PX4 asked this way gets it with EXTRA3 too.
DATA_STREAM_OF_MESSAGE = {
    "SYS_STATUS": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "EXTENDED_SYS_STATE": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GPS_RAW_INT": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,
    "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,
    "VFR_HUD": mavlink.MAV_DATA_STREAM_EXTRA2,
    "EKF_STATUS_REPORT": mavlink.MAV_DATA_STREAM_EXTRA3,
    "DISTANCE_SENSOR": mavlink.MAV_DATA_STREAM_EXTRA3,
    "OBSTACLE_DISTANCE": mavlink.MAV_DATA_STREAM_EXTRA3,
    "BATTERY_STATUS": mavlink.MAV_DATA_STREAM_EXTRA3,
}
#: Results after which a vehicle is taken not to do SET_MESSAGE_INTERVAL at all.
_INTERVAL_IGNORED = {"UNSUPPORTED", "TIMEOUT"}

#: SET_POSITION_TARGET_LOCAL_NED type masks: velocity only, yaw ignored (3527) or used (2503).
VELOCITY_MASK = 3527
VELOCITY_YAW_MASK = VELOCITY_MASK & ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
AUTOPILOT_COMPONENT = 1


class Vehicle:
    """A vehicle behind one link, keyed by its MAVLink system id.

    ``telemetry`` holds the latest state; ``flavor`` is ``"px4"`` or ``"ardupilot"`` (or
    ``"unknown"`` for an autopilot the bridge does not fly).
    """

    def __init__(
        self,
        sysid: int,
        autopilot: Autopilot,
        link: Link,
        address: Any,
        link_quality: LinkQuality,
        emit: Callable[..., None],
        streamer: SetpointStreamer,
        own_ids: tuple[int, int] = (255, 190),
    ) -> None:
        self.sysid = sysid
        self.autopilot = autopilot
        self.telemetry = Telemetry(link_quality)
        self.link = link
        self.address = address
        self.lost = False
        #: Set when the bridge sent a takeoff; cleared when the vehicle disarms.
        self.commanded_airborne = False
        self.setpoints_sent = 0
        self._emit = emit
        self._streamer = streamer
        self._own_ids = own_ids
        self._setpoint = (0.0, 0.0, 0.0, math.nan)
        self._pending: dict[int, tuple[CommandTransaction, asyncio.Future]] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future]] = []
        self._interval_ignored = False
        self._statustext_chunks: dict[int, list[str]] = {}

    def __repr__(self) -> str:
        return f"Vehicle(sysid={self.sysid}, flavor={self.flavor!r}, mode={self.telemetry.mode!r})"

    @property
    def flavor(self) -> str:
        return self.autopilot.flavor

    @property
    def streaming(self) -> bool:
        return self._streamer.is_streaming(self)

    # Sending --------------------------------------------------------------------------------

    def send(self, msg) -> None:
        """Send a message to this vehicle on its link (to its address on shared links)."""
        self.link.send(msg, self.address)

    # Command protocol -----------------------------------------------------------------------

    async def command_long(
        self,
        command: int,
        p1: float = 0,
        p2: float = 0,
        p3: float = 0,
        p4: float = 0,
        p5: float = 0,
        p6: float = 0,
        p7: float = 0,
        *,
        ack_timeout: float = 0.5,
        attempts: int = 4,
        in_progress_timeout: float = 10.0,
    ) -> CommandOutcome:
        """Send COMMAND_LONG and wait for its final COMMAND_ACK.

        Retries ``attempts`` times ``ack_timeout`` apart with ``confirmation`` counting up;
        IN_PROGRESS extends the wait. Returns the outcome when ACCEPTED, else raises
        :class:`CommandError` naming the vehicle, the command and the result.
        """
        params = (p1, p2, p3, p4, p5, p6, p7)
        lock = self._command_locks.get(command)
        if lock is None:
            lock = self._command_locks[command] = asyncio.Lock()
        async with lock:  # COMMAND_ACK names only the command, so one of each at a time
            loop = asyncio.get_running_loop()
            tx = CommandTransaction(
                self.sysid,
                AUTOPILOT_COMPONENT,
                command,
                params,
                own_system=self._own_ids[0],
                own_component=self._own_ids[1],
                ack_timeout=ack_timeout,
                attempts=attempts,
                in_progress_timeout=in_progress_timeout,
            )
            done = loop.create_future()
            self._pending[command] = (tx, done)
            name = command_name(command)
            try:
                msg = tx.next_message(loop.time())
                while True:
                    self.send(msg)
                    self._emit(
                        "command_sent", self.sysid, command=command, name=name, attempt=tx.sent
                    )
                    msg = None
                    while msg is None and tx.outcome is None:
                        await asyncio.wait((done,), timeout=max(0.0, tx.deadline - loop.time()))
                        if tx.outcome is None:
                            msg = tx.on_deadline(loop.time())
                    if tx.outcome is not None:
                        break
            finally:
                self._pending.pop(command, None)
        outcome = tx.outcome
        detail = dict(command=command, name=name, result=outcome.result, attempts=outcome.attempts)
        if outcome.accepted:
            self._emit("command_acked", self.sysid, **detail)
            return outcome
        self._emit("command_failed", self.sysid, **detail)
        raise CommandError(self.sysid, command, outcome.result, self._recent_statustext())

    def _on_command_ack(self, ack, now: float) -> None:
        entry = self._pending.get(ack.command)
        if entry is None:
            return
        tx, done = entry
        if tx.matches(ack, self.sysid) and tx.on_ack(ack, now) is not None and not done.done():
            done.set_result(None)

    def _recent_statustext(self, within_s: float = 2.0) -> str:
        texts = self.telemetry.statustexts
        if texts and time.monotonic() - texts[-1].time <= within_s:
            return f'last STATUSTEXT "{texts[-1].text}"'
        return ""

    # Parameters and message rates -----------------------------------------------------------

    async def set_param(self, name: str, value: float, *, timeout: float = 0.5, attempts: int = 4):
        """PARAM_SET a float parameter and wait for the PARAM_VALUE that confirms it."""
        params = self.telemetry.params
        params.pop(name, None)
        expected = float(value)

        def confirmed() -> bool:
            got = params.get(name)
            return got is not None and math.isclose(got, expected, rel_tol=1e-6, abs_tol=1e-6)

        msg = mavlink.MAVLink_param_set_message(
            self.sysid,
            AUTOPILOT_COMPONENT,
            name.encode(),
            expected,
            mavlink.MAV_PARAM_TYPE_REAL32,
        )
        for _attempt in range(attempts):
            self.send(msg)
            try:
                await self.wait_until(confirmed, timeout, f"PARAM_VALUE {name}")
                return
            except VehicleTimeoutError:
                continue
        got = params.get(name)
        raise VehicleTimeoutError(
            f"vehicle {self.sysid}: PARAM_SET {name}={expected:g} not confirmed by PARAM_VALUE "
            f"after {attempts} sends" + (f" (vehicle reports {got:g})" if got is not None else "")
        )

    async def set_ekf_origin(
        self,
        latitude_deg: float,
        longitude_deg: float,
        altitude_m: float,
        *,
        timeout: float = 0.5,
        attempts: int = 4,
    ) -> None:
        """SET_GPS_GLOBAL_ORIGIN, confirmed by the GPS_GLOBAL_ORIGIN the autopilot answers.

        An ArduPilot without GPS needs this once before arming (ArduPilot "Setting Home and/or
        EKF origin"): its EKF has no origin for the local frame otherwise. ArduPilot accepts it
        once; later calls change nothing and still get the origin echoed.
        """
        for value, what in (
            (latitude_deg, "latitude"),
            (longitude_deg, "longitude"),
            (altitude_m, "altitude"),
        ):
            if not math.isfinite(value):
                raise ValueError(f"vehicle {self.sysid}: EKF origin {what} {value!r} invalid")
        msg = mavlink.MAVLink_set_gps_global_origin_message(
            self.sysid,
            round(latitude_deg * 1e7),
            round(longitude_deg * 1e7),
            round(altitude_m * 1000),
            int(time.time() * 1e6),
        )
        t = self.telemetry
        t.ekf_origin = None
        for _attempt in range(attempts):
            self.send(msg)
            try:
                await self.wait_until(
                    lambda: t.ekf_origin is not None, timeout, "GPS_GLOBAL_ORIGIN"
                )
                return
            except VehicleTimeoutError:
                continue
        raise VehicleTimeoutError(
            f"vehicle {self.sysid}: SET_GPS_GLOBAL_ORIGIN not confirmed by GPS_GLOBAL_ORIGIN "
            f"after {attempts} sends"
        )

    async def request_rates(self, rates: Mapping[str, float]) -> dict[str, str]:
        """Ask for message rates (Hz) by message name; returns the method used per message.

        SET_MESSAGE_INTERVAL first; if the vehicle ignores it (UNSUPPORTED or no ACK) the rest
        go by REQUEST_DATA_STREAM, one request per stream at the highest rate asked of any of
        its messages, including those already set by SET_MESSAGE_INTERVAL: a stream asked 0 Hz
        for one message (GLOBAL_POSITION_INT) must not stop another (LOCAL_POSITION_NED).
        """
        methods: dict[str, str] = {}
        streams: dict[int, float] = {}
        asked: dict[int, float] = {}  # every stream's highest rate, whatever the method
        for name, rate_hz in rates.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise ValueError(f"vehicle {self.sysid}: unknown MAVLink message {name!r}")
            if not math.isfinite(rate_hz) or rate_hz < 0:
                raise ValueError(f"vehicle {self.sysid}: rate {rate_hz!r} Hz for {name} invalid")
            stream = DATA_STREAM_OF_MESSAGE.get(name, mavlink.MAV_DATA_STREAM_ALL)
            asked[stream] = max(asked.get(stream, 0.0), rate_hz)
            if not self._interval_ignored:
                interval_us = 1e6 / rate_hz if rate_hz > 0 else -1
                try:
                    await self.command_long(
                        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us
                    )
                    methods[name] = "SET_MESSAGE_INTERVAL"
                    continue
                except CommandError as exc:
                    if exc.result in _INTERVAL_IGNORED:
                        self._interval_ignored = True
            streams[stream] = max(streams.get(stream, 0.0), rate_hz)
            methods[name] = "REQUEST_DATA_STREAM"
        for stream in streams:
            rate_hz = asked[stream]
            self.send(
                mavlink.MAVLink_request_data_stream_message(
                    self.sysid, AUTOPILOT_COMPONENT, stream, math.ceil(rate_hz), 1 if rate_hz else 0
                )
            )
        self._emit("rates_requested", self.sysid, methods=methods, rates=dict(rates))
        return methods

    # Waiting on telemetry -------------------------------------------------------------------

    async def wait_until(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait until ``predicate()`` holds, checked as messages arrive; raise on timeout."""
        if predicate():
            return
        future = asyncio.get_running_loop().create_future()
        entry = (predicate, future)
        self._waiters.append(entry)
        try:
            await asyncio.wait_for(future, timeout)
        except TimeoutError:
            raise VehicleTimeoutError(
                f"vehicle {self.sysid}: {what} not reached within {timeout:g} s"
            ) from None
        finally:
            self._waiters.remove(entry)

    def _check_waiters(self) -> None:
        for predicate, future in self._waiters:
            if not future.done() and predicate():
                future.set_result(None)

    async def wait_disarmed(self, timeout: float) -> None:
        await self.wait_until(lambda: not self.telemetry.armed, timeout, "disarmed")

    # Flight sequences (the flavor decides how) ----------------------------------------------

    async def arm(self) -> None:
        """Get ready (estimator, mode) and arm, the flavor's way."""
        await self.autopilot.arm(self)

    async def takeoff(self, altitude: float) -> None:
        """Take off to ``altitude`` m above the origin and return once 90 % of it is reached."""
        if not math.isfinite(altitude) or altitude <= 0:
            raise ValueError(f"vehicle {self.sysid}: takeoff altitude {altitude!r} m invalid")
        await self.autopilot.takeoff(self, altitude)

    async def start_velocity_control(self) -> None:
        """Start streaming this vehicle's velocity setpoint (zero at first) and hand it control."""
        await self.autopilot.start_velocity_control(self)

    async def land(self) -> None:
        """Land at the current position; setpoints stop once the autopilot accepts."""
        await self.autopilot.land(self)

    # Setpoints ------------------------------------------------------------------------------

    def set_velocity_ned(self, vn: float, ve: float, vd: float, yaw: float | None = None) -> None:
        """Store the velocity setpoint (m/s, local NED; yaw rad or None to leave yaw alone).

        The fleet-wide streamer sends it at the network's rate. NaN or inf raises
        :class:`SetpointError` and keeps the previous setpoint.
        """
        values = (vn, ve, vd) if yaw is None else (vn, ve, vd, yaw)
        for value in values:
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise SetpointError(
                    f"vehicle {self.sysid}: refusing setpoint "
                    f"(vn={vn!r}, ve={ve!r}, vd={vd!r}, yaw={yaw!r}): not finite"
                )
        self._setpoint = (float(vn), float(ve), float(vd), math.nan if yaw is None else float(yaw))

    @property
    def velocity_setpoint(self) -> tuple[float, float, float, float | None]:
        vn, ve, vd, yaw = self._setpoint
        return (vn, ve, vd, None if math.isnan(yaw) else yaw)

    def start_setpoints(self) -> None:
        self._streamer.add(self)

    def stop_setpoints(self) -> None:
        self._streamer.remove(self)

    async def wait_setpoints_streamed(self, duration: float) -> None:
        """Wait until setpoints have been streamed for about ``duration`` seconds."""
        target = self.setpoints_sent + max(1, math.ceil(duration * self._streamer.rate_hz))
        await self.wait_until(
            lambda: self.setpoints_sent >= target, duration * 4 + 2.0, "setpoints streaming"
        )

    def _setpoint_message(self, time_boot_ms: int):
        vn, ve, vd, yaw = self._setpoint
        yaw_unused = yaw != yaw
        return mavlink.MAVLink_set_position_target_local_ned_message(
            time_boot_ms,
            self.sysid,
            AUTOPILOT_COMPONENT,
            mavlink.MAV_FRAME_LOCAL_NED,
            VELOCITY_MASK if yaw_unused else VELOCITY_YAW_MASK,
            0.0,
            0.0,
            0.0,
            vn,
            ve,
            vd,
            0.0,
            0.0,
            0.0,
            0.0 if yaw_unused else yaw,
            0.0,
        )

    def _on_disarmed(self) -> None:
        self.commanded_airborne = False
        self.stop_setpoints()


class SetpointStreamer:
    """The fleet-wide setpoint clock: one rate, every streaming vehicle, one pass per tick."""

    def __init__(self, rate_hz: float) -> None:
        if not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"setpoint rate {rate_hz!r} Hz must be positive")
        self.rate_hz = rate_hz
        self._vehicles: dict[int, Vehicle] = {}
        self.ticks = 0

    def add(self, vehicle: Vehicle) -> None:
        if vehicle.autopilot.min_setpoint_rate_hz > self.rate_hz:
            raise SetpointError(
                f"vehicle {vehicle.sysid}: setpoint rate {self.rate_hz:g} Hz is below the "
                f"{vehicle.autopilot.min_setpoint_rate_hz:g} Hz {vehicle.flavor} needs"
            )
        self._vehicles[vehicle.sysid] = vehicle

    def remove(self, vehicle: Vehicle) -> None:
        self._vehicles.pop(vehicle.sysid, None)

    def is_streaming(self, vehicle: Vehicle) -> bool:
        return vehicle.sysid in self._vehicles

    def __len__(self) -> int:
        return len(self._vehicles)

    def tick(self, time_boot_ms: int) -> int:
        """Send every streaming vehicle its current setpoint; returns how many were sent."""
        self.ticks += 1
        time_boot_ms &= 0xFFFFFFFF
        vehicles = list(self._vehicles.values())
        for vehicle in vehicles:
            vehicle.send(vehicle._setpoint_message(time_boot_ms))
            vehicle.setpoints_sent += 1
            if vehicle._waiters:
                vehicle._check_waiters()
        return len(vehicles)
