"""The flight battery as an autopilot reports it in SYS_STATUS: voltage, current, remaining.

Coulomb counting, as PX4's and ArduPilot's battery monitors do from a current sensor: the
charge drawn is integrated at each report (1 Hz) from the current of the vehicle's state at
that moment (flying, armed on the floor, or disarmed with the autopilot and the UWB module on):

    q ← q − I(state) · Δt,    remaining = 100 · q / Q,
    V = n · (V_empty + (V_full − V_empty) · q / Q)

The figures are those of a 250-class indoor quadrotor on a 4S 1500 mAh LiPo, of the order
of published ones (hover 10–15 A for 5–8 min of flight; a flight controller draws about
0.1–0.2 A and a DWM1001 module about 0.03 A at 15 V): hover 12 A, armed idle 2 A, disarmed
0.2 A. The linear voltage curve is coarser than a LiPo's plateau; ground stations read
``battery_remaining``, as FireField does.

A fault (:meth:`Battery.fail`: a damaged cell, a connector working loose in the heat) drops
the charge to ``FAULT_REMAINING`` of its capacity and a cell's voltage: the autopilot then
reports a critical battery (``critical``), as its low-battery monitor would.
"""

from __future__ import annotations

from dataclasses import dataclass

FAULT_REMAINING = 0.04  # share of capacity left after a battery fault
CRITICAL_REMAINING = 0.10  # at or below this share the autopilot calls the battery critical


@dataclass
class BatterySpec:
    """A LiPo pack and the vehicle's current draw by state (A)."""

    capacity_mah: float = 1500.0
    cells: int = 4
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.5
    flying_a: float = 12.0
    armed_a: float = 2.0
    idle_a: float = 0.2


class Battery:
    """One vehicle's pack: charge drawn by state, what SYS_STATUS says of it."""

    def __init__(self, spec: BatterySpec | None = None) -> None:
        self.spec = spec or BatterySpec()
        self.charge_mah = self.spec.capacity_mah
        self.failed_cells = 0
        self._last_t: float | None = None
        self.current_a = self.spec.idle_a

    def update(self, t: float, flying: bool, armed: bool) -> None:
        """Draw the charge since the last update at the current of the state now."""
        s = self.spec
        self.current_a = s.flying_a if flying else s.armed_a if armed else s.idle_a
        if self._last_t is not None and t > self._last_t:
            drawn = self.current_a * (t - self._last_t) / 3.6  # A·s → mAh
            self.charge_mah = max(0.0, self.charge_mah - drawn)
        self._last_t = t

    def fail(self) -> None:
        """A battery fault: most of the charge and one cell's voltage gone at once."""
        self.charge_mah = min(self.charge_mah, FAULT_REMAINING * self.spec.capacity_mah)
        self.failed_cells = 1

    @property
    def fraction(self) -> float:
        return self.charge_mah / self.spec.capacity_mah

    @property
    def remaining_percent(self) -> int:
        """SYS_STATUS ``battery_remaining``, 0..100 %."""
        return round(100.0 * self.fraction)

    @property
    def voltage_mv(self) -> int:
        s = self.spec
        cell = s.cell_empty_v + (s.cell_full_v - s.cell_empty_v) * self.fraction
        return round(1000.0 * cell * (s.cells - self.failed_cells))

    @property
    def current_ca(self) -> int:
        """SYS_STATUS ``current_battery``, cA."""
        return round(100.0 * self.current_a)

    @property
    def critical(self) -> bool:
        return self.fraction <= CRITICAL_REMAINING or self.failed_cells > 0
