"""Test-only stand-in for ``sim_vehicle.uwb_model.UwbErrorModel`` until it lands on main.

Same contract (``measure(world, a, b, rng) -> RangeMeasurements``): Gaussian LOS noise, an
exponential positive bias per obstacle crossed, an RSSI pair whose rx − fp gap exceeds 6 dB
exactly on NLOS links, NaN beyond ``max_range_m`` or on a dropout. :func:`error_model` returns
the real model whenever it is importable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StandInMeasurements:
    dis_m: np.ndarray
    fp_rssi_dbm: np.ndarray
    rx_rssi_dbm: np.ndarray
    nlos: np.ndarray


@dataclass(frozen=True)
class StandInErrorModel:
    los_sigma_m: float = 0.1
    max_range_m: float = 40.0
    dropout_probability: float = 0.0
    nlos_bias_mean_m: float = 1.0

    def measure(self, world, a, b, rng: np.random.Generator) -> StandInMeasurements:
        a = np.asarray(a, dtype=float).reshape(-1, 3)
        b = np.asarray(b, dtype=float).reshape(-1, 3)
        d = np.linalg.norm(b - a, axis=1)
        crossed = world.obstacles_crossed(a[:, :2], b[:, :2])
        bias = np.array([rng.exponential(self.nlos_bias_mean_m, n).sum() for n in crossed])
        dis = np.maximum(d + rng.normal(0.0, self.los_sigma_m, len(d)) + bias, 0.0)
        rx = -14.3 - 48.7 - 20 * np.log10(np.maximum(d, 1.0)) - 10 * crossed
        fp = rx - np.where(crossed > 0, 8.0 + 4.0 * crossed, 2.5)
        lost = (d > self.max_range_m) | (rng.random(len(d)) < self.dropout_probability)
        for arr in (dis, rx, fp):
            arr[lost] = np.nan
        return StandInMeasurements(dis, fp, rx, crossed > 0)


def error_model(ideal: bool = False, **kwargs: float):
    """The real UwbErrorModel if it is on this branch, else the stand-in. ``ideal``: the
    model's ideal parameter set (the hint always right, no LOS bias), as the stand-in is."""
    try:
        from sim_vehicle.uwb_model import UwbErrorModel
    except ImportError:
        return StandInErrorModel(**kwargs)
    return UwbErrorModel.ideal(**kwargs) if ideal else UwbErrorModel(**kwargs)
