"""The live network solve's edge: ``gcs.positioning.live_network`` run off the asyncio loop.

Frames and registrations arrive on the loop's thread and only fill the collector (a few
microseconds a range). A due solve is snapshotted there and handed to a single worker thread
(``loop.run_in_executor`` on a one-thread pool): the setpoint and law loops never wait for it.
Only one solve is in flight; frames that arrive meanwhile go on filling the rings, and the
next solve, started when the previous one is done and one is due again, takes all of them
(the latest data wins; nothing queues). Each answer comes back on the loop's thread, where
``on_solution`` moves the tag tracker's anchors and logs it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from gcs.positioning.live_network import LiveNetwork, LiveSolution, SolveRequest, solve
from uwb_driver.frame import NodeFrame

log = logging.getLogger(__name__)


def timed_solve(request: SolveRequest) -> tuple[LiveSolution, float]:
    """The solve and its duration in s (worker thread)."""
    start = time.perf_counter()
    solution = solve(request)
    return solution, time.perf_counter() - start


class NetworkService:
    """Collects inter-station ranges and re-solves the network in a worker thread."""

    def __init__(
        self,
        network: LiveNetwork,
        on_solution: Callable[[LiveSolution, float], None],
        on_error: Callable[[BaseException], None],
        *,
        solver: Callable[[SolveRequest], tuple[LiveSolution, float]] = timed_solve,
    ) -> None:
        self.network = network
        self.on_solution = on_solution
        self.on_error = on_error
        self.solver = solver
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="network-solve")
        self.in_flight: asyncio.Future | None = None
        self.solve_times_s: list[float] = []  # one per solve (every few s): small
        self.failures = 0
        self.closed = False  # frames still arrive while the run shuts down: collected, not solved

    def add_station(
        self, node: int, position: np.ndarray, fixed: bool, prior_sigma_m: float | None = None
    ) -> None:
        if self.network.add_station(node, position, fixed, prior_sigma_m):
            self.poke()

    def on_frame(self, frame: NodeFrame) -> None:
        if self.network.on_frame(frame):
            self.poke()

    def poke(self) -> None:
        """Start a solve if one is due and none is running (loop thread)."""
        if not self.closed and self.in_flight is None and self.network.due():
            self._start()

    def _start(self) -> None:
        request = self.network.request()
        loop = asyncio.get_running_loop()
        self.in_flight = loop.run_in_executor(self.pool, self.solver, request)
        self.in_flight.add_done_callback(self._done)

    def _done(self, future: asyncio.Future) -> None:
        self.in_flight = None
        if future.cancelled():
            return
        exc = future.exception()
        if exc is not None:
            self.failures += 1
            self.on_error(exc)
            return
        solution, seconds = future.result()
        self.solve_times_s.append(seconds)
        self.network.accept(solution)
        self.on_solution(solution, seconds)
        self.poke()  # data that came in meanwhile may be due already

    async def finish(self, timeout_s: float) -> None:
        """Wait for the running solve, then solve once more on everything collected (the
        run's final solution), each within ``timeout_s`` of wall time."""
        for _ in range(3):
            if not self.closed and self.in_flight is None and self.network.fresh():
                self._start()
            if self.in_flight is None:
                return
            try:
                await asyncio.wait_for(asyncio.shield(self.in_flight), timeout_s)
            except TimeoutError:
                return  # the run ends on the last solution it has
            except Exception:  # reported by the done callback
                pass
            await asyncio.sleep(0)  # the done callback runs before this returns

    def close(self) -> None:
        self.closed = True
        self.pool.shutdown(wait=False, cancel_futures=True)
