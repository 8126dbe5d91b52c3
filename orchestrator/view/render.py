"""Top-view pictures of a world (and, optionally, trajectories) with matplotlib."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarm_common.world import World  # noqa: E402


def draw_world(ax, world: World, trajectories: np.ndarray | None = None) -> None:
    """Cylinders, safety rings, region, start and arrival plane; trajectories (T, N, 3) on top."""
    sc = world.scenario
    region = sc.region
    ax.add_patch(plt.Rectangle((region.x_min, region.y_min), region.length, region.width, fill=False, ls="--",
                               color="0.5", label="flight region"))
    for k, (x, y, r) in enumerate(world.obstacles):  # (each kind of mark labelled once, for the legend)
        ax.add_patch(plt.Circle((x, y), r, color="0.35", label="cylinder" if k == 0 else None))
        ax.add_patch(plt.Circle((x, y), r + sc.obstacle_clearance, fill=False, color="0.6", lw=0.5, ls=":",
                                label="keep-out of a drone's centre" if k == 0 else None))
    ax.axvline(sc.arrival, color="tab:orange", lw=2, label="arrival plane")
    ax.scatter(world.start[:, 0], world.start[:, 1], marker="o", color="tab:red", s=18, label="start", zorder=3)
    if trajectories is not None:
        for i in range(trajectories.shape[1]):
            ax.plot(trajectories[:, i, 0], trajectories[:, i, 1], lw=1.2, label=f"cf{i + 1}")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_xlim(min(region.x_min - 1.5, world.start[:, 0].min() - 0.5), max(region.x_max, sc.arrival) + 0.5)
    ax.set_ylim(min(region.y_min, world.start[:, 1].min()) - 0.5, max(region.y_max, world.start[:, 1].max()) + 0.5)


def render_world(world: World, out: Path | str, trajectories: np.ndarray | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(8.5, 6.5))
    draw_world(ax, world, trajectories)
    ax.set_title(f"{world.scenario.name}, seed {world.seed}: {len(world.obstacles)} cylinders")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # beside the map, not on it
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120, bbox_inches="tight")  # (the legend beside the map)
    plt.close(fig)
    return out
