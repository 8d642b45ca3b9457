"""The driver: routes decoded messages to vehicles, creating them lazily from heartbeats.

Sans-IO like the codec: it is fed (message, link, source address, time) and calls back
``emit`` with events; it opens nothing and keeps no clock. Per message it does one dict lookup
by message id and one by system id; telemetry decoders write into the vehicle's slots.

A vehicle is created from the first HEARTBEAT of component 1 (the autopilot) whose autopilot is
not MAV_AUTOPILOT_INVALID, keyed by system id. Messages of systems not yet seen to beat are
ignored. Of other components of a known system only the messages in ``COMPONENT_DECODERS``
are taken (OBSTACLE_DISTANCE from a companion computer's lidar): they fill that vehicle's
telemetry, and nothing else of theirs (heartbeats, acks) reaches the vehicle, so a companion
never becomes a vehicle of its own nor answers for the autopilot.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilots import autopilot_for
from .telemetry import COMPONENT_DECODERS, TELEMETRY_DECODERS, StatusText
from .vehicle import AUTOPILOT_COMPONENT, SetpointStreamer, Vehicle

if TYPE_CHECKING:
    from .links import Link

HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_STATUSTEXT_LEN = 50


class Driver:
    """Vehicles by system id, and what happens to them as messages arrive."""

    def __init__(
        self,
        emit: Callable[..., None],
        streamer: SetpointStreamer,
        heartbeat_lost_s: float = 3.0,
        own_ids: tuple[int, int] = (255, 190),
    ) -> None:
        self.vehicles: dict[int, Vehicle] = {}
        self.heartbeat_lost_s = heartbeat_lost_s
        self.ignored = 0
        self._emit = emit
        self._streamer = streamer
        self._own_ids = own_ids
        self._decoders = TELEMETRY_DECODERS
        self._component_decoders = COMPONENT_DECODERS
        #: Messages taken from components other than the autopilot, by (sysid, compid).
        self.component_messages: dict[tuple[int, int], int] = {}
        self._handlers: dict[int, Callable[[Vehicle, Any, Link, Any, float], None]] = {
            HEARTBEAT_ID: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_ACK: self._on_command_ack,
            mavlink.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
        }

    def handle(self, msg, link: Link, address: Any, now: float) -> None:
        header = msg._header
        if header.srcComponent != AUTOPILOT_COMPONENT:
            self._from_component(msg, header, now)
            return
        # The header's id, not msg.id: STATUSTEXT has a field "id" that hides the class one.
        msg_id = header.msgId
        vehicle = self.vehicles.get(header.srcSystem)
        if vehicle is None:
            if msg_id == HEARTBEAT_ID and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                vehicle = self._discover(msg, header.srcSystem, link, address)
            else:
                self.ignored += 1
                return
        decoder = self._decoders.get(msg_id)
        if decoder is not None:
            decoder(vehicle.telemetry, msg, now)
        else:
            handler = self._handlers.get(msg_id)
            if handler is None:
                return
            handler(vehicle, msg, link, address, now)
        if vehicle._waiters:
            vehicle._check_waiters()

    def _from_component(self, msg, header, now: float) -> None:
        """A message of another component: only the companion's obstacle ranges count."""
        decoder = self._component_decoders.get(header.msgId)
        if decoder is None:
            return
        vehicle = self.vehicles.get(header.srcSystem)
        if vehicle is None:
            self.ignored += 1
            return
        decoder(vehicle.telemetry, msg, now)
        key = (header.srcSystem, header.srcComponent)
        self.component_messages[key] = self.component_messages.get(key, 0) + 1
        if vehicle._waiters:
            vehicle._check_waiters()

    def check_liveness(self, now: float) -> None:
        """Report vehicles whose heartbeat stopped ``heartbeat_lost_s`` ago (call ~1 Hz)."""
        limit = self.heartbeat_lost_s
        for vehicle in self.vehicles.values():
            last = vehicle.telemetry.last_heartbeat
            if not vehicle.lost and last is not None and now - last > limit:
                vehicle.lost = True
                self._emit("vehicle_lost", vehicle.sysid, silent_s=round(now - last, 3))

    def _discover(self, msg, sysid: int, link: Link, address: Any) -> Vehicle:
        vehicle = Vehicle(
            sysid,
            autopilot_for(msg.autopilot),
            link,
            address,
            link.codec.link_quality(sysid, AUTOPILOT_COMPONENT),
            self._emit,
            self._streamer,
            self._own_ids,
        )
        self.vehicles[sysid] = vehicle
        self._emit(
            "vehicle_discovered",
            sysid,
            flavor=vehicle.flavor,
            url=link.url,
            autopilot=msg.autopilot,
            vehicle_type=msg.type,
        )
        return vehicle

    def _on_heartbeat(self, vehicle: Vehicle, msg, link: Link, address: Any, now: float) -> None:
        t = vehicle.telemetry
        if vehicle.lost:
            vehicle.lost = False
            self._emit("vehicle_regained", vehicle.sysid, silent_s=round(now - t.last_heartbeat, 3))
        t.last_heartbeat = now
        vehicle.link = link
        vehicle.address = address
        t.system_status = msg.system_status
        if msg.base_mode == t.base_mode and msg.custom_mode == t.custom_mode:
            return
        t.autopilot = msg.autopilot
        t.vehicle_type = msg.type
        t.base_mode = msg.base_mode
        t.custom_mode = msg.custom_mode
        armed = bool(msg.base_mode & _ARMED)
        mode = vehicle.autopilot.decode_mode(msg.base_mode, msg.custom_mode)
        if mode != t.mode:
            previous, t.mode = t.mode, mode
            self._emit("mode_changed", vehicle.sysid, mode=mode, previous=previous)
        if armed != t.armed:
            t.armed = armed
            self._emit("armed_changed", vehicle.sysid, armed=armed)
            if not armed:
                vehicle._on_disarmed()

    def _on_command_ack(self, vehicle: Vehicle, msg, link: Link, address: Any, now: float) -> None:
        vehicle._on_command_ack(msg, now)

    def _on_statustext(self, vehicle: Vehicle, msg, link: Link, address: Any, now: float) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        chunk_id = getattr(msg, "id", 0)
        if chunk_id:
            # MAVLink 2 long texts: chunks share an id; a short chunk ends the text.
            chunks = vehicle._statustext_chunks.setdefault(chunk_id, [])
            chunks.append(text)
            if len(text) >= _STATUSTEXT_LEN and len(chunks) < 8:
                return
            text = "".join(vehicle._statustext_chunks.pop(chunk_id))
        vehicle.telemetry.statustexts.append(StatusText(now, msg.severity, text))
        self._emit("statustext", vehicle.sysid, severity=msg.severity, text=text)
