"""Figures in the paper's style: deployment snapshots (Fig. 2) and the LOS cover map."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap

from sim_vehicle.world import World

from . import metrics


def _draw_floor(ax: plt.Axes, world: World) -> None:
    x, y = world.area.exterior.xy
    ax.plot(x, y, color="black", lw=1.5)
    for poly in world.obstacles:
        ox, oy = poly.exterior.xy
        ax.fill(ox, oy, color="black")
    for hazard in world.spec.hazards:  # drawn in every panel, labelled with when it is declared
        hx, hy = np.array([*hazard.vertices(), hazard.vertices()[0]]).T
        ax.fill(hx, hy, facecolor="none", edgecolor="tab:red", hatch="//", lw=1.0)
        ax.text(hx.min(), hy.max(), f"hazard {hazard.at_s:g} s", color="tab:red", fontsize=6)
    x0, y0, x1, y1 = world.bounds
    ax.set_xlim(x0 - 1, x1 + 1)
    ax.set_ylim(y0 - 1, y1 + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_deployment(
    ax: plt.Axes,
    world: World,
    uavs: np.ndarray,
    stations: np.ndarray,
    relay_distance: float,
    title: str,
) -> None:
    """Obstacles black, flying UAVs blue, base stations red, relay edges as red lines."""
    _draw_floor(ax, world)
    for a, b in metrics.relay_edges(world, stations, relay_distance):
        ax.plot(*np.array([stations[a], stations[b]]).T, color="red", lw=0.8)
    if len(uavs):
        ax.scatter(uavs[:, 0], uavs[:, 1], s=8, color="tab:blue", label="UAV", zorder=3)
    if len(stations):
        ax.scatter(
            stations[:, 0],
            stations[:, 1],
            s=22,
            color="red",
            marker="s",
            label="base station",
            zorder=4,
        )
    ax.set_title(title)


def snapshot_figure(
    world: World,
    snapshots: Sequence[tuple[float, np.ndarray, np.ndarray]],
    relay_distance: float,
    path: Path,
) -> Path:
    """One panel per (t, flying UAV positions, station positions), like the paper's Fig. 2."""
    cols = min(3, len(snapshots))
    rows = -(-len(snapshots) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    for ax, (t, uavs, stations) in zip(axes.ravel(), snapshots, strict=False):
        draw_deployment(ax, world, uavs, stations, relay_distance, f"t = {t:.0f} s")
    for ax in axes.ravel()[len(snapshots) :]:
        ax.axis("off")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cover_map_figure(world: World, stations: np.ndarray, path: Path) -> Path:
    """How many LOS base stations within r_uwb each free cell sees (0, 1, 2, ≥3)."""
    counts = metrics.los_counts(world, stations, world.spec.uwb.los_range_m)
    shown = np.where(counts < 0, np.nan, np.minimum(counts, 6)).astype(float)
    fig, ax = plt.subplots(figsize=(7, 6))
    grid = world.grid()
    x0, y0 = grid.origin
    ny, nx = grid.shape
    extent = (x0, x0 + nx * grid.resolution, y0, y0 + ny * grid.resolution)
    colours = ["#7f0000", "#d7301f", "#fc8d59", "#c7e9c0", "#74c476", "#31a354", "#006d2c"]
    cmap = ListedColormap(colours)
    image = ax.imshow(
        shown,
        origin="lower",
        extent=extent,
        cmap=cmap,
        norm=BoundaryNorm(np.arange(-0.5, 7.5), cmap.N),
        interpolation="nearest",
    )
    _draw_floor(ax, world)
    if len(stations):
        ax.scatter(stations[:, 0], stations[:, 1], s=18, color="red", marker="s", zorder=4)
    bar = fig.colorbar(image, ax=ax, ticks=range(7))
    bar.ax.set_yticklabels(["0", "1", "2", "3", "4", "5", "≥6"])
    bar.set_label("LOS base stations within r_uwb")
    free = counts >= 0
    share = (counts[free] >= 3).mean() if free.any() else 0.0
    ax.set_title(f"LOS cover: {share:.1%} of free cells see ≥ 3 stations")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
