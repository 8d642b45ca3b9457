"""The network: a set of links sharing one system-id namespace, run on asyncio.

It opens the links, runs two clocks — housekeeping at 1 Hz (GCS heartbeat on every link,
heartbeat-loss detection, link fault counters, tlog flush) and the fleet-wide setpoint streamer
— and hands events to ``on_event``. The MAVLink work itself is in the sans-IO codec and driver.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .codec import MavlinkCodec
from .driver import Driver
from .errors import BridgeError, SigningKeyError
from .events import BridgeEvent
from .links import LINK_CLASSES, Link
from .signing import KEY_LENGTH, load_key
from .tlog import TlogWriter, tlog_name
from .urls import parse_url
from .vehicle import SetpointStreamer, Vehicle

_log = logging.getLogger(__name__)
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
HEARTBEAT_PERIOD_S = 1.0


class Network:
    """MAVLink links to a fleet. See the package docstring for the API tour."""

    def __init__(
        self,
        urls: Iterable[str],
        *,
        signing_key: bytes | str | Path | None = None,
        tlog_dir: str | Path | None = None,
        on_event: Callable[[BridgeEvent], None] | None = None,
        setpoint_rate_hz: float = 10.0,
        heartbeat_lost_s: float = 3.0,
        system_id: int = GCS_SYSTEM_ID,
        component_id: int = GCS_COMPONENT_ID,
    ) -> None:
        self.specs = [parse_url(url) for url in dict.fromkeys(urls)]
        if not self.specs:
            raise ValueError("Network needs at least one connection URL")
        if isinstance(signing_key, (bytes, bytearray)):
            if len(signing_key) != KEY_LENGTH:
                raise SigningKeyError(
                    f"signing key must be {KEY_LENGTH} bytes, got {len(signing_key)}"
                )
            self.signing_key: bytes | None = bytes(signing_key)
        else:
            self.signing_key = None if signing_key is None else load_key(signing_key)
        self.tlog_dir = None if tlog_dir is None else Path(tlog_dir)
        self.system_id = system_id
        self.component_id = component_id
        self._on_event = on_event
        self.streamer = SetpointStreamer(setpoint_rate_hz)
        self.driver = Driver(self.emit, self.streamer, heartbeat_lost_s, (system_id, component_id))
        self.links: list[Link] = []
        self._tasks: list[asyncio.Task] = []
        self._reported_faults: dict[int, tuple[int, int]] = {}
        self._boot = time.monotonic()
        self._heartbeat = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )

    # Lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        """Open every link and start the clocks. A link that cannot open raises LinkOpenError."""
        wall = time.time()
        try:
            for index, spec in enumerate(self.specs):
                codec = MavlinkCodec(
                    self.system_id, self.component_id, self.signing_key, index, wall
                )
                tlog = None
                if self.tlog_dir is not None:
                    tlog = TlogWriter(self.tlog_dir / tlog_name(spec.url, index, wall))
                link = LINK_CLASSES[spec.kind](spec, codec, self.driver.handle, self.emit, tlog)
                self.links.append(link)
                await link.open()
                self.emit("link_opened", None, url=spec.url, signing=self.signing_key is not None)
        except BaseException:
            await self.close()
            raise
        self._tasks = [
            asyncio.create_task(self._housekeeping(), name="bridge housekeeping"),
            asyncio.create_task(self._stream_setpoints(), name="bridge setpoints"),
        ]

    async def close(self) -> None:
        """Stop the clocks, close every link and flush its tlog. Safe to call twice."""
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        links, self.links = self.links, []
        for link in links:
            try:
                await link.close()
            finally:
                self.emit("link_closed", None, url=link.url)

    async def __aenter__(self) -> Network:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    # Fleet ----------------------------------------------------------------------------------

    @property
    def vehicles(self) -> dict[int, Vehicle]:
        return self.driver.vehicles

    async def wait_for_vehicles(self, sysids: Iterable[int], timeout: float) -> set[int]:
        """Wait until every system id has been discovered; return those still missing."""
        wanted = set(sysids)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            missing = wanted - self.vehicles.keys()
            if not missing or loop.time() >= deadline:
                return missing
            await asyncio.sleep(min(0.05, max(0.0, deadline - loop.time())))

    async def land_all(self, timeout: float = 30.0) -> dict[int, str]:
        """Land every vehicle the bridge took off, concurrently, and wait for disarm.

        Bounded by ``timeout`` s in all. Velocities are zeroed first so nothing drifts while the
        land commands go out. Returns per system id ``"landed"``, ``"timeout"`` or
        ``"failed: <reason>"``; never raises for one vehicle's failure.
        """
        targets = [v for v in self.vehicles.values() if v.commanded_airborne]
        for vehicle in targets:
            vehicle.set_velocity_ned(0.0, 0.0, 0.0)
        if not targets:
            return {}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout

        async def land_one(vehicle: Vehicle) -> str:
            try:
                await vehicle.land()
                await vehicle.wait_disarmed(max(0.1, deadline - loop.time()))
                return "landed"
            except BridgeError as exc:
                return f"failed: {exc}"

        tasks = {asyncio.create_task(land_one(v)): v.sysid for v in targets}
        done, pending = await asyncio.wait(tasks, timeout=timeout)
        for task in pending:
            task.cancel()
        results = {tasks[task]: task.result() for task in done}
        results.update({tasks[task]: "timeout" for task in pending})
        for task in pending:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        return results

    def stats(self) -> dict[str, object]:
        """Counters per link (frames, corrupt, bad signatures, drops) for status displays."""
        return {
            link.url: {
                "frames_in": link.codec.counters.frames_in,
                "frames_out": link.codec.counters.frames_out,
                "corrupt": link.codec.counters.corrupt,
                "bad_signature": link.codec.counters.bad_signature,
                "dropped": link.dropped,
            }
            for link in self.links
        }

    # Events ---------------------------------------------------------------------------------

    def emit(self, kind: str, sysid: int | None = None, **detail: object) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(BridgeEvent(kind, sysid, detail))
        except Exception:  # the GCS's logger failing must not stop MAVLink handling
            _log.exception("on_event callback failed for %s event", kind)

    # Clocks ---------------------------------------------------------------------------------

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000)

    async def _housekeeping(self) -> None:
        loop = asyncio.get_running_loop()
        next_beat = loop.time()
        while True:
            for link in self.links:
                link.broadcast(self._heartbeat)
            self.driver.check_liveness(time.monotonic())
            self._report_codec_faults()
            for link in self.links:
                if link.tlog is not None:
                    link.tlog.flush()
            next_beat += HEARTBEAT_PERIOD_S
            await asyncio.sleep(max(0.0, next_beat - loop.time()))

    def _report_codec_faults(self) -> None:
        for index, link in enumerate(self.links):
            counters = link.codec.counters
            now = (counters.corrupt, counters.bad_signature)
            before = self._reported_faults.get(index, (0, 0))
            if now != before:
                self._reported_faults[index] = now
                self.emit(
                    "link_fault",
                    None,
                    url=link.url,
                    problem=counters.last_error,
                    corrupt=now[0] - before[0],
                    bad_signature=now[1] - before[1],
                )

    async def _stream_setpoints(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.streamer.rate_hz
        next_tick = loop.time()
        while True:
            next_tick += period
            delay = next_tick - loop.time()
            if delay < -period:  # fell behind (loop stalled): skip, don't burst
                next_tick = loop.time() + period
                delay = period
            await asyncio.sleep(max(0.0, delay))
            if len(self.streamer):
                for link in self.links:
                    link.cork()
                try:
                    self.streamer.tick(self.time_boot_ms())
                finally:
                    for link in self.links:
                        link.uncork()
