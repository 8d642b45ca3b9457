"""The UWB side of the mission: the firefighter tag feed, the network solve's answers and
the stations that stop serving (a silent module, a critical battery, a vehicle's fault).

Every UWB frame goes to the network solve (``gcs.network_service``), to the vehicles' aiding
and to the tag tracker; a solve that comes back moves the tracker's anchors to the solved
station positions. A station whose module has sent nothing for ``uwb.station_silent_s`` while
the others report (``gcs.station_silence``) is retired: the engine repairs the cover, and the
tracker drops it as an anchor. It stays in the network solve: it has not moved, so the ranges
it measured before it fell silent still hold (and, with none new, it pulls on no one).
"""

from __future__ import annotations

import logging

from uwb_driver import UwbError

from ..positioning.live_network import LiveSolution
from ..station_faults import reports_of
from ..station_moved import displacement_hint
from ..tags import UwbFeed
from .slots import MissionError

log = logging.getLogger(__name__)

MOVED_CHECK_S = 0.5  # mission s between checks of the stations' ranges against the solve


class UwbPositioning:
    """Open the UWB feed; take the network solve's answers.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    async def _open_uwb(self) -> None:
        uwb = self.fleet.uwb
        if uwb is None:
            self.say(
                "gcs run: no uwb entry in the fleet file: firefighter positioning is off; "
                "stations are registered from the vehicles' reported positions"
            )
            self.log_event("gcs", "uwb_off", None)
            return

        def on_frame(frame) -> None:
            t = self.clock.now()
            self.silence.heard(frame.id, t)
            self.network_solver.on_frame(frame)
            if self.aiding is not None:
                self.aiding.on_frame(frame, self.network_solver.network.anchor)
            for estimate in self.positioning.on_frame(frame):
                self.run_dir.tag({"t": round(t, 3), **estimate.as_dict()})

        try:
            self.uwb = await UwbFeed.open(
                uwb.url,
                uwb.protocol,
                on_frame,
                baudrate=uwb.baudrate,
                connect_timeout_s=min(self.fleet.timeouts.connect_s, 10.0),
            )
        except UwbError as exc:
            raise MissionError(f"uwb: {exc}") from None
        self.log_event("gcs", "uwb_open", None, url=uwb.url, protocol=uwb.protocol)

    def _check_stations(self) -> None:
        """Retire the stations whose module fell silent, or whose vehicle reports a critical
        battery or a fault: the engine hears of it at this tick."""
        t = self.clock.now()
        by_sysid = {s.sysid: s for s in self.uavs}
        for sysid in list(self.station_faults.watched):
            slot = by_sysid[sysid]
            vehicle = slot.vehicle
            reports = reports_of(
                self.sys_status.get(sysid),
                vehicle.telemetry.system_status,
                vehicle.autopilot.fault_states,
            )
            self.station_faults.report(sysid, t, **reports)
        for sysid, reason, detail in self.station_faults.failing(t):
            what = (
                f"its battery is critical ({detail['battery_percent']} %)"
                if reason == "battery_critical"
                else f"its autopilot reports a fault (state {detail['system_status']})"
            )
            self._retire_station(by_sysid[sysid], reason, what, **detail)
        if self.uwb is None:  # no feed, no silence or ranges to judge
            return
        by_node = {s.entry.uwb_node: s for s in self.uavs}
        for node, quiet in self.silence.silent(t):
            self._retire_station(
                by_node[node], "uwb_silent", f"its UWB module silent for {quiet:.1f} s",
                silent_s=round(quiet, 2),
            )  # fmt: skip
        if t - self._moved_checked >= MOVED_CHECK_S:
            self._moved_checked = t
            network = self.network_solver.network
            for node, detail in self.station_moved.check(t, network):
                slot = by_node.get(node)
                if slot is None or slot.uav in self.stations_retired:
                    continue
                network.suspend_station(node)  # its ranges no longer hold where it was solved
                self._retire_station(slot, "moved", displacement_hint(detail), **detail)

    def _retire_station(self, slot, reason: str, what: str, **detail) -> None:
        """Take a station out of service: no anchor for the tags, the engine repairs."""
        node = slot.entry.uwb_node
        self.silence.forget(node)
        self.station_faults.forget(slot.sysid)
        self.station_moved.forget(node)
        self.stations_retired.append(slot.uav)
        self.positioning.remove_anchor(node)  # it will not serve the tags any more
        self._pending_retired.append((slot.uav, reason))
        self.log_event("gcs", "station_retired", slot.sysid, reason=reason, **detail)
        self.say(f"gcs run: base station sysid {slot.sysid} retired: {what}; repairing the cover")

    def _on_network_solution(self, solution: LiveSolution, seconds: float) -> None:
        """A solve is back (loop thread): move the tracker's anchors, log it."""
        net = self.network_solver.network
        for node in solution.nodes.tolist():
            if node in self.positioning.anchors:  # not a retired one, nor one flown again
                self.positioning.set_anchor(node, *net.anchor(node))
        self.positioning.range_offset_m = net.range_offset_m
        self.station_moved.update_references(net)
        if self.aiding is not None:
            self.aiding.range_offset_m = net.range_offset_m
        detail = solution.event()
        self.log_event("gcs", "network_solve", None, solve_s=round(seconds, 4), **detail)
        sysid = {s.entry.uwb_node: s.sysid for s in self.uavs}
        self.run_dir.network(
            {
                "engine_t": round(self._engine_time(), 3),
                "module_time_s": detail["module_time_s"],
                "stations": [
                    {
                        "sysid": sysid.get(int(node)),
                        "x": round(float(p[0]), 3),
                        "y": round(float(p[1]), 3),
                        "cov": [round(float(c), 6) for c in (cov[0, 0], cov[0, 1], cov[1, 1])],
                        "std": round(float(std), 4),
                        "fixed": bool(fixed),
                    }
                    for node, p, cov, std, fixed in zip(
                        solution.nodes, solution.positions, solution.covariance,
                        solution.sigma_m, solution.fixed, strict=True,
                    )
                ],
            }
        )  # fmt: skip
        log.info(
            "network solve: %d stations, %d/%d links, residual RMS %s m, %.3f s",
            detail["stations"], detail["links_used"], detail["pairs"], detail["residual_rms_m"],
            seconds,
        )  # fmt: skip

    def _on_network_error(self, exc: BaseException) -> None:
        self.log_event("gcs", "network_solve_failed", None, error=repr(exc))
