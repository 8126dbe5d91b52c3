"""The concrete world of one run: cylinders and start positions, generated reproducibly from a seed."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from swarm_common.scenario import Obstacles, Scenario, Start


class WorldGenerationError(ValueError):
    """The scenario asks for a world that cannot be generated (too dense, too small)."""


@dataclass(frozen=True)
class World:
    """Resolved scenario: ``obstacles`` is (M, 3) rows of (x, y, r); ``start`` is (N, 3)."""

    scenario: Scenario
    seed: int
    obstacles: np.ndarray
    start: np.ndarray

    def resolved_scenario(self) -> Scenario:
        """The scenario with the generated obstacles and start positions written out explicitly."""
        obstacles = replace(
            self.scenario.obstacles,
            kind="explicit" if len(self.obstacles) else "none",
            list=tuple(tuple(float(v) for v in row) for row in self.obstacles),
            seed=self.seed,
        )
        start = replace(
            self.scenario.start,
            kind="explicit",
            positions=tuple(tuple(float(v) for v in row) for row in self.start),
        )
        return replace(self.scenario, seed=self.seed, obstacles=obstacles, start=start)


def poisson_disk(
    rng: np.random.Generator, count: int, x_range: tuple[float, float], y_range: tuple[float, float],
    min_dist: float, max_tries: int = 20000,
) -> np.ndarray:
    """``count`` points uniform in a rectangle, no two closer than ``min_dist`` (dart throwing)."""
    points: list[np.ndarray] = []
    tries = 0
    while len(points) < count:
        tries += 1
        if tries > max_tries:
            raise WorldGenerationError(
                f"could place only {len(points)} of {count} points {min_dist:.2f} m apart in "
                f"x {x_range}, y {y_range}; lower the density or min_gap"
            )
        candidate = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
        if all(np.hypot(*(candidate - p)) >= min_dist for p in points):
            points.append(candidate)
    return np.array(points).reshape(-1, 2)


def generate_obstacles(obstacles: Obstacles, length: float, width: float, seed: int) -> np.ndarray:
    """Cylinders of the scenario: explicit, or ``density * length * width`` generated ones."""
    if obstacles.kind == "none":
        return np.zeros((0, 3))
    if obstacles.kind == "explicit":
        return np.array(obstacles.list, dtype=float).reshape(-1, 3)
    count = int(round(obstacles.density * length * width))
    x_max = length if obstacles.x_max is None else obstacles.x_max
    rng = np.random.default_rng([seed, 0x0B57])
    centres = poisson_disk(
        rng, count, (obstacles.x_min, x_max), (0.0, width), 2 * obstacles.radius + obstacles.min_gap
    )
    return np.column_stack([centres, np.full(count, obstacles.radius)])


def generate_start(start: Start, n_agents: int, seed: int) -> np.ndarray:
    """Start positions: explicit, or random in the start box at least ``min_separation`` apart."""
    if start.kind == "explicit":
        return np.array(start.positions, dtype=float).reshape(-1, 3)
    rng = np.random.default_rng([seed, 0x57A7])
    centre, size = np.array(start.center), np.array(start.size)
    points: list[np.ndarray] = []
    for _ in range(100000):
        candidate = centre + (rng.random(3) - 0.5) * size
        if all(np.linalg.norm(candidate - p) >= start.min_separation for p in points):
            points.append(candidate)
            if len(points) == n_agents:
                return np.array(points)
    raise WorldGenerationError(
        f"cannot place {n_agents} drones {start.min_separation} m apart in a start box of size "
        f"{list(size)}; enlarge start.size or lower start.min_separation"
    )


def make_world(scenario: Scenario, seed: int | None = None) -> World:
    """Resolve a scenario into a world. The same (scenario, seed) gives the same world, always."""
    seed = scenario.seed if seed is None else seed
    world_seed = scenario.obstacles.seed if scenario.obstacles.seed is not None else seed
    obstacles = generate_obstacles(
        scenario.obstacles, scenario.region.length, scenario.region.width, world_seed
    )
    start = generate_start(scenario.start, scenario.swarm.n_agents, seed)
    return World(scenario=scenario, seed=seed, obstacles=obstacles, start=start)
