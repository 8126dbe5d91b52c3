"""Read a run record with numpy and the standard library alone (format: docs/run-record.md).

    python examples/read_run.py runs/<id>

Prints what was flown, how long, the closest two drones came, each drone's mean speed, and the
metrics the run recorded, recomputing the minimum distance from the raw trajectory as a check.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def read_run(run_dir: Path) -> dict:
    """The trajectory arrays and the two JSON files of one run record."""
    with np.load(run_dir / "trajectory.npz", allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    return {"trajectory": arrays,
            "run": json.loads((run_dir / "run.json").read_text()),
            "metrics": json.loads((run_dir / "metrics.json").read_text())}


def closest_approach(pos: np.ndarray) -> float:
    """The smallest distance between any two drones over the whole flight, m (pos: T, N, 3)."""
    if pos.shape[1] < 2:
        return float("inf")
    gaps = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.linalg.norm(gaps, axis=-1)
    dist[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    return float(dist.min())


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    record = read_run(Path(argv[0]))
    traj, run, metrics = record["trajectory"], record["run"], record["metrics"]
    t, pos, vel = traj["t"], traj["pos"], traj["vel"]
    print(f"{run['scenario']}: {run['controller']} ({run['mode']}, {run['runtime']}), seed {run['seed']}")
    print(f"drones {pos.shape[1]}, steps {len(t)}, flown {t[-1]:.1f} s")
    print(f"closest approach {closest_approach(pos):.3f} m (recorded: {metrics['min_agent_distance']:.3f} m)")
    speeds = np.linalg.norm(vel, axis=-1).mean(axis=0)
    print("mean speed " + "  ".join(f"cf{i + 1} {s:.2f}" for i, s in enumerate(speeds)) + " m/s")
    reached = "never (not every drone crossed)" if metrics["T"] is None else f"{metrics['T']} s"  # JSON null
    order = metrics["mean"]["order"]
    print(f"T {reached}, order {'n/a' if order is None else f'{order:.3f}'}, "
          f"collisions {metrics['agent_collisions']} agent, {metrics['obstacle_collisions']} obstacle")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
