"""Runs a fleet in real (or sped-up) time on one asyncio loop, wired to its links.

The :class:`Simulator` owns the clock. Physics ticks at ``fleet.dt`` of simulated time, which
is ``fleet.dt / speedup`` of wall time; every timeout inside the vehicles counts simulated
time, as ArduPilot SITL's speed-up does. Other periodic tasks in the same loop (a simulated
UWB console fed with the true positions) register with :meth:`Simulator.add_periodic`.

A tick is *late* when it starts more than one tick period (wall time) after its deadline. A
simulator that falls further behind than it can catch up slows its clock rather than run its
vehicles' timers ahead of the messages waiting in its sockets (``RunStats.clock_slip_s``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass

from sim_vehicle.fleet import Fleet
from sim_vehicle.links import Link
from sim_vehicle.protocol import SignatureGate, mavlink

log = logging.getLogger(__name__)
MAX_CATCH_UP_S = 0.1  # wall s behind schedule that ticks catch up; beyond, the clock slows
SLIP_REPORT_S = 0.5  # a slip of this much simulated time is logged


@dataclass
class Periodic:
    period: float  # simulated s
    callback: Callable[[float], None]
    next_due: float = 0.0


@dataclass
class RunStats:
    ticks: int = 0
    late_ticks: int = 0
    max_lag_s: float = 0.0
    max_lag_at_s: float = 0.0  # simulated time of the worst lag
    clock_slip_s: float = 0.0  # simulated time the clock fell behind real time × speedup
    slips: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    peak_rss_mb: float = 0.0

    @property
    def late_share(self) -> float:
        return self.late_ticks / self.ticks if self.ticks else 0.0

    @property
    def cpu_per_sim_s(self) -> float:
        return self.cpu_s / self.sim_s if self.sim_s else math.nan

    def as_dict(self) -> dict[str, float]:
        d = dataclasses.asdict(self)
        d["late_share"] = self.late_share
        d["cpu_per_sim_s"] = self.cpu_per_sim_s
        return d


class Simulator:
    """One fleet, its links (one per vehicle or shared) and the clock that drives them."""

    def __init__(self, fleet: Fleet, vehicle_links: list[Link], speedup: float = 1.0) -> None:
        if len(vehicle_links) != fleet.count:
            raise ValueError("one link per vehicle is needed (links may be shared)")
        if not speedup > 0:
            raise ValueError(f"speedup {speedup}: must be > 0")
        self.fleet = fleet
        self.speedup = speedup
        self.vehicle_links = vehicle_links
        self.links: list[Link] = list(dict.fromkeys(vehicle_links))
        for i, link in enumerate(vehicle_links):
            link.members[fleet.vehicles[i].sysid] = i
        for link in self.links:
            link.on_message = self._on_message
            link.faults.clock = lambda: fleet.time  # a flap's outages run on simulated time
        self.periodic: list[Periodic] = []
        self.stats = RunStats()
        self._dirty: set[Link] = set()

    def add_periodic(self, period_s: float, callback: Callable[[float], None]) -> None:
        """Call ``callback(sim_time)`` every ``period_s`` simulated seconds, after physics."""
        self.periodic.append(Periodic(period_s, callback, self.fleet.time))

    # ----- message plumbing ----------------------------------------------------------------
    def _on_message(self, link: Link, msgs: list[mavlink.MAVLink_message]) -> None:
        for msg in msgs:
            if link.gate is not None and not link.gate.verify(msg):
                self._count_drop(link, msg)
                continue
            self.fleet.receive(link.members, msg)
        self.dispatch()

    def _count_drop(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        frame = msg.get_msgbuf()
        signed = len(frame) > 2 and frame[0] == 0xFD and frame[2] & 0x01
        for i in self.fleet.recipients(link.members, msg):
            v = self.fleet.vehicles[i]
            if signed:
                v.dropped_bad_signature += 1
            else:
                v.dropped_unsigned += 1

    def dispatch(self) -> None:
        """Send what the fleet queued, each packet on its vehicle's link."""
        out = self.fleet.outbox
        if not out:
            return
        self.fleet.outbox = []
        links = self.vehicle_links
        for i, data in out:
            link = links[i]
            link.send(data)
            self._dirty.add(link)
        for link in self._dirty:
            link.flush()
        self._dirty.clear()

    def _set_signing_clocks(self) -> None:
        now = time.time()
        for v in self.fleet.vehicles:
            v.encoder.set_clock(now)
        if self.fleet.companions is not None:
            self.fleet.companions.set_clock(now)
        for link in self.links:
            if isinstance(link.gate, SignatureGate):
                link.gate.set_clock(now)

    # ----- running -------------------------------------------------------------------------
    async def open(self) -> None:
        for link in self.links:
            await link.open()

    async def close(self) -> None:
        for link in self.links:
            await link.close()

    async def run(self, stop: asyncio.Event, sim_duration: float = math.inf) -> RunStats:
        """Tick until ``stop`` is set or ``sim_duration`` simulated seconds have passed.

        One tick per pass, each after reading every link, so a message that arrived before a
        tick acts in it. Behind its deadlines by up to ``MAX_CATCH_UP_S`` the loop catches up
        tick by tick (yielding to the event loop between ticks); further behind (a stalled or
        starved process) it does not burst ahead of its input, whose timers would then expire
        on messages still waiting in its sockets: the simulated clock slows instead, and
        ``clock_slip_s`` says by how much.
        """
        loop = asyncio.get_running_loop()
        fleet = self.fleet
        period = fleet.dt / self.speedup
        catch_up = max(MAX_CATCH_UP_S, 2 * period)
        t_start, cpu_start, sim_start = loop.time(), time.process_time(), fleet.time
        anchor, anchor_tick = t_start, fleet.ticks
        last_clock = -math.inf
        stats = self.stats
        end_time = sim_start + sim_duration
        while not stop.is_set() and fleet.time < end_time - 1e-9:
            deadline = anchor + (fleet.ticks + 1 - anchor_tick) * period
            await asyncio.sleep(max(deadline - loop.time(), 0.0))
            now = loop.time()
            lag = now - deadline
            if lag > stats.max_lag_s:
                stats.max_lag_s, stats.max_lag_at_s = lag, fleet.time
            if lag > period:
                stats.late_ticks += 1
            if lag > catch_up:
                slip = lag * self.speedup
                stats.clock_slip_s += slip
                stats.slips += 1
                if slip >= SLIP_REPORT_S:
                    log.warning(
                        "fell %.2f s behind real time: the simulated clock slowed (input kept)",
                        lag,
                    )
                anchor, anchor_tick = now - period, fleet.ticks
            if now - last_clock >= 1.0:
                self._set_signing_clocks()
                last_clock = now
            for link in self.links:
                link.poll()
            fleet.step()
            stats.ticks += 1
            for task in self.periodic:
                if fleet.time + 1e-9 >= task.next_due:
                    task.next_due += task.period
                    task.callback(fleet.time)
            self.dispatch()
        stats.sim_s = fleet.time - sim_start
        stats.wall_s = loop.time() - t_start
        stats.cpu_s = time.process_time() - cpu_start
        stats.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return stats

    def link_summary(self) -> list[dict[str, object]]:
        return [
            {
                "url": str(link.url),
                "vehicles": len(link.members),
                "peers": link.peer_count,
                "tx_packets": link.tx_packets,
                "rx_packets": link.rx_packets,
                "lost_tx": link.lost_tx,
                "lost_rx": link.lost_rx,
                "flapped_tx": link.flapped_tx,
                "flapped_rx": link.flapped_rx,
                "bad_frames": link.bad_frames,
            }
            for link in self.links
        ]

    def summary_table(self) -> str:
        rows = self.fleet.summary()
        lines = [
            f"{'sysid':>5} {'mode':<10} {'armed':<5} {'x':>8} {'y':>8} {'z':>6} {'dist':>7} "
            f"{'coll':>4} {'rx':>6} {'tx':>7} {'unsigned':>8} {'badsig':>6} {'sp_rej':>6}"
        ]
        for r in rows:
            x, y, z = r["position"]  # type: ignore[misc]
            lines.append(
                f"{r['sysid']:>5} {r['mode']!s:<10} {r['armed']!s:<5} {x:>8.2f} {y:>8.2f} "
                f"{z:>6.2f} {r['distance_m']:>7.1f} {r['collisions']:>4} {r['rx']:>6} "
                f"{r['tx']:>7} {r['dropped_unsigned']:>8} {r['dropped_bad_signature']:>6} "
                f"{r['setpoints_rejected']:>6}"
            )
        totals = {
            k: sum(link[k] for link in self.link_summary())
            for k in (
                "tx_packets", "rx_packets", "lost_tx", "lost_rx", "flapped_tx", "flapped_rx",
                "bad_frames",
            )
        }  # fmt: skip
        lines.append(
            f"links {len(self.links)}: sent {totals['tx_packets']}, received "
            f"{totals['rx_packets']}, lost (injected) {totals['lost_tx']} out / "
            f"{totals['lost_rx']} in, dropped by flaps {totals['flapped_tx']} out / "
            f"{totals['flapped_rx']} in, undecodable frames {totals['bad_frames']}"
        )
        s = self.stats
        lines.append(
            f"ticks {s.ticks}, late {s.late_ticks} ({100 * s.late_share:.2f} %), "
            f"clock slowed {s.clock_slip_s:.2f} s in {s.slips} slip(s), "
            f"sim {s.sim_s:.1f} s, wall {s.wall_s:.1f} s, cpu {s.cpu_s:.2f} s "
            f"({s.cpu_per_sim_s:.3f} cpu-s per sim-s), peak RSS {s.peak_rss_mb:.0f} MB"
        )
        return "\n".join(lines)
