"""Building materials for UWB propagation: ITU-R P.2040-2 Table 3 electrical properties.

Each material has a real relative permittivity εr' = a·f^b and a conductivity σ = c·f^d S/m,
f in GHz (ITU-R P.2040-2, Table 3, "Material properties"). From them, for a wave at normal
incidence (P.2040-2 §2 and §3):

    α   = 1636 · σ / √εr'                       dB/m   attenuation rate inside the material
                                                        (P.2040-2 eq. (27), low-loss form)
    Γ   = (1 − √εr') / (1 + √εr')                      amplitude reflection at an interface
    T   = −10·log10(1 − Γ²)                     dB     transmission loss of each interface
    τ/L = (√εr − 1) / c                                excess delay per metre crossed

The low-loss form needs σ/(2π f ε0 εr') ≪ 1: 0.11 for concrete at 6.5 GHz, below 0.05 for
the others. Metal (σ = 10⁷ S/m) is opaque: α = T = ∞, no direct path through it.

| name (alias)              | a     | c      | d      | ITU range   | α at 6.49 GHz | T     |
|---------------------------|-------|--------|--------|-------------|---------------|-------|
| concrete                  | 5.24  | 0.0462 | 0.7822 | 1–100 GHz   | 143 dB/m      | 0.72  |
| masonry (brick)           | 3.91  | 0.0238 | 0.16   | 1–40 GHz    | 27 dB/m       | 0.50  |
| drywall (plasterboard)    | 2.73  | 0.0085 | 0.9395 | 1–100 GHz   | 49 dB/m       | 0.27  |
| glass                     | 6.31  | 0.0036 | 1.3394 | 0.1–100 GHz | 29 dB/m       | 0.89  |
| wood                      | 1.99  | 0.0047 | 1.0718 | 0.001–100   | 40 dB/m       | 0.13  |
| metal                     | 1     | 10⁷    | 0      | 1–100 GHz   | opaque        | —     |

(b = 0 for all of them.) Obstacles are solid polygons, so a 0.2 m drywall "wall" is 0.2 m of
gypsum: about 10 dB, more than a real stud partition of two 12.5 mm boards and a cavity (a
few dB at 6 GHz). That is pessimistic for drywall and is said so in ``docs/error_model.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """ITU-R P.2040-2 Table 3 row: εr' = a·f^b, σ = c·f^d (f in GHz, σ in S/m)."""

    name: str
    a: float
    b: float
    c: float
    d: float
    opaque: bool = False

    def permittivity(self, frequency_hz: float) -> float:
        return self.a * (frequency_hz / 1e9) ** self.b

    def conductivity_s_m(self, frequency_hz: float) -> float:
        return self.c * (frequency_hz / 1e9) ** self.d

    def attenuation_db_m(self, frequency_hz: float) -> float:
        """α = 1636·σ/√εr' dB/m (P.2040-2 eq. (27)); inf for metal."""
        if self.opaque:
            return math.inf
        eps = self.permittivity(frequency_hz)
        return 1636.0 * self.conductivity_s_m(frequency_hz) / math.sqrt(eps)

    def interface_loss_db(self, frequency_hz: float) -> float:
        """T = −10·log10(1 − Γ²), Γ = (1 − √εr')/(1 + √εr'): air→material, normal incidence."""
        if self.opaque:
            return math.inf
        n = math.sqrt(self.permittivity(frequency_hz))
        gamma = (1.0 - n) / (1.0 + n)
        return -10.0 * math.log10(1.0 - gamma**2)


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("concrete", 5.24, 0.0, 0.0462, 0.7822),
        Material("masonry", 3.91, 0.0, 0.0238, 0.16),
        Material("drywall", 2.73, 0.0, 0.0085, 0.9395),
        Material("glass", 6.31, 0.0, 0.0036, 1.3394),
        Material("wood", 1.99, 0.0, 0.0047, 1.0718),
        Material("metal", 1.0, 0.0, 1e7, 0.0, opaque=True),
    )
}
ALIASES = {"brick": "masonry", "plasterboard": "drywall"}
MATERIAL_NAMES: tuple[str, ...] = tuple(MATERIALS)  # index = the material's code
DEFAULT_MATERIAL = "concrete"


def allowed_names() -> str:
    """The names a scenario may use, for error messages."""
    return ", ".join([*MATERIALS, *(f"{k} (= {v})" for k, v in ALIASES.items())])


def canonical(name: str) -> str:
    """The table name of ``name`` (aliases resolved); ValueError naming the allowed ones."""
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in MATERIALS:
        raise ValueError(f"unknown material '{name}': allowed are {allowed_names()}")
    return key


def code(name: str) -> int:
    """Index of a material in ``MATERIAL_NAMES`` (the per-region code ``LinkGeometry`` holds)."""
    return MATERIAL_NAMES.index(canonical(name))


def table(frequency_hz: float) -> dict[str, np.ndarray]:
    """Per material code: εr', attenuation rate (dB/m) and interface loss (dB) at a frequency."""
    ms = [MATERIALS[n] for n in MATERIAL_NAMES]
    return {
        "permittivity": np.array([m.permittivity(frequency_hz) for m in ms]),
        "attenuation_db_m": np.array([m.attenuation_db_m(frequency_hz) for m in ms]),
        "interface_loss_db": np.array([m.interface_loss_db(frequency_hz) for m in ms]),
    }
