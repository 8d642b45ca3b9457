"""The UWB side of the mission: the firefighter tag feed and the network solve's answers.

Every UWB frame goes to the network solve (``gcs.network_service``), to the vehicles' aiding
and to the tag tracker; a solve that comes back moves the tracker's anchors to the solved
station positions.
"""

from __future__ import annotations

import logging

from uwb_driver import UwbError

from ..positioning.live_network import LiveSolution
from ..tags import UwbFeed
from .slots import MissionError

log = logging.getLogger(__name__)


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

    def _on_network_solution(self, solution: LiveSolution, seconds: float) -> None:
        """A solve is back (loop thread): move the tracker's anchors, log it."""
        net = self.network_solver.network
        for node in solution.nodes.tolist():
            self.positioning.set_anchor(node, *net.anchor(node))
        self.positioning.range_offset_m = net.range_offset_m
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
