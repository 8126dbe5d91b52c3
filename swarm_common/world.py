"""The concrete world of one run: cylinders and start positions, generated reproducibly from a seed."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from swarm_common.schema import ConfigError

if TYPE_CHECKING:  # the scenario module checks its worlds with this one
    from swarm_common.scenario import Scenario


class WorldGenerationError(ConfigError):
    """The scenario asks for a world that cannot be generated (too dense, too small) or that
    cannot be flown (a start inside a cylinder, two drones at one point, a cylinder outside the region)."""


@dataclass(frozen=True)
class World:
    """Resolved scenario: ``obstacles`` is (M, 3) rows of (x, y, r); ``start`` is (N, 3)."""

    scenario: Scenario
    seed: int
    obstacles: np.ndarray
    start: np.ndarray

    def fingerprint(self) -> str:
        """12 hex digits that change with anything the agents' flight depends on: every scenario
        setting (not its name, description, seed or realism) and the cylinders and starts as generated; the same
        for a world and its written-out (resolved) scenario."""
        import hashlib
        import json
        from dataclasses import asdict

        # (the obstacles and start sections only say how the arrays below were made; realism is
        # the simulator's own business)
        settings = {k: v for k, v in asdict(self.scenario).items()
                    if k not in ("name", "description", "seed", "obstacles", "start", "realism")}
        body = json.dumps({"settings": settings, "obstacles": np.round(self.obstacles, 9).tolist(),
                           "start": np.round(self.start, 9).tolist()}, sort_keys=True, default=str)
        return hashlib.sha256(body.encode()).hexdigest()[:12]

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
                f"x {x_range[0]:g} to {x_range[1]:g}, y {y_range[0]:g} to {y_range[1]:g}; lower the density or min_gap"
            )
        candidate = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
        if all(np.hypot(*(candidate - p)) >= min_dist for p in points):
            points.append(candidate)
    return np.array(points).reshape(-1, 2)


def generate_obstacles(scenario: Scenario, seed: int) -> np.ndarray:
    """Cylinders of the scenario: explicit, or ``density * length * width`` generated ones in the
    obstacle field (``Scenario.obstacle_field_x`` by the region's width)."""
    obstacles, region = scenario.obstacles, scenario.region
    if obstacles.kind == "none":
        return np.zeros((0, 3))
    if obstacles.kind == "explicit":
        return np.array(obstacles.list, dtype=float).reshape(-1, 3)
    count = int(round(obstacles.density * region.length * region.width))
    rng = np.random.default_rng([seed, 0x0B57])
    try:
        centres = poisson_disk(rng, count, scenario.obstacle_field_x, (region.y_min, region.y_max),
                               2 * obstacles.radius + obstacles.min_gap)
    except WorldGenerationError as exc:
        raise WorldGenerationError(f"scenario {scenario.name!r}, obstacles: {exc}") from None
    return np.column_stack([centres, np.full(count, obstacles.radius)])


def keep_out(scenario: Scenario, obstacles: np.ndarray) -> np.ndarray:
    """(M,) distance from each cylinder's axis that a drone's centre keeps: its radius + r + margin."""
    return obstacles[:, 2] + scenario.obstacle_clearance


def generate_start(scenario: Scenario, obstacles: np.ndarray, seed: int) -> np.ndarray:
    """Start positions: explicit, or random in the start box, at least ``min_separation`` (and
    ``d_agent``) apart and outside every cylinder's keep-out distance."""
    start, n_agents = scenario.start, scenario.swarm.n_agents
    if start.kind == "explicit":
        return np.array(start.positions, dtype=float).reshape(-1, 3)
    rng = np.random.default_rng([seed, 0x57A7])
    centre, size = np.array(scenario.start_center), np.array(start.size)
    separation = max(start.min_separation, scenario.d_agent)
    reach = keep_out(scenario, obstacles)
    points = np.zeros((n_agents, 3))
    placed = 0
    # Spheres of diameter `separation` around the starts, in the box grown by their radius, packed
    # at most as densely as spheres can be (0.74): beyond that no draw can succeed.
    grown = np.prod(np.asarray(size) + separation)
    feasible = n_agents * np.pi / 6 * separation**3 <= 0.74 * grown
    for _ in range(100000 if feasible else 0):
        candidate = centre + (rng.random(3) - 0.5) * size
        if len(obstacles) and (np.hypot(*(obstacles[:, :2] - candidate[:2]).T) < reach).any():
            continue
        if placed == 0 or np.min(np.linalg.norm(points[:placed] - candidate, axis=1)) >= separation:
            points[placed] = candidate
            placed += 1
            if placed == n_agents:
                return points
    raise WorldGenerationError(
        f"scenario {scenario.name!r}: cannot place {n_agents} drones {separation:g} m apart (and clear of "
        f"the cylinders) in a start box of size {[float(v) for v in size]}; enlarge start.size, move "
        f"start.center or lower start.min_separation"
    )


def _point(row: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in row) + "]"


def check_world(scenario: Scenario, obstacles: np.ndarray, start: np.ndarray) -> None:
    """WorldGenerationError, naming the field and the rule, for a world that cannot be flown as
    written: a cylinder outside the region, a start outside the region's width or altitude band,
    beyond the arrival plane, inside a cylinder's keep-out distance, or closer than d_agent to another."""
    region, name = scenario.region, scenario.name
    explicit_obstacles = scenario.obstacles.kind == "explicit"
    where_start = "start.positions" if scenario.start.kind == "explicit" else "start (generated)"

    def fail(text: str) -> None:
        raise WorldGenerationError(f"scenario {name!r}: {text}")

    for k, (x, y, _) in enumerate(obstacles):
        if not (region.x_min <= x <= region.x_max and region.y_min <= y <= region.y_max):
            what = f"obstacles.list[{k}]" if explicit_obstacles else f"generated cylinder {k}"
            fail(f"{what} = {_point(obstacles[k])}: its axis lies outside the region x {region.x_min:g} to "
                 f"{region.x_max:g}, y {region.y_min:g} to {region.y_max:g} m")
    u_ref = np.asarray(scenario.mission.direction)
    reach = keep_out(scenario, obstacles)
    for i, p in enumerate(start):
        here = f"{where_start}[{i}] = {_point(p)}"
        if not region.z_min <= p[2] <= region.z_max:
            fail(f"{here}: z outside the region's band z_min = {region.z_min:g} to z_max = {region.z_max:g}")
        if not region.y_min <= p[1] <= region.y_max:
            fail(f"{here}: y outside the region's {region.y_min:g} to {region.y_max:g} m")
        if p @ u_ref >= scenario.arrival:
            fail(f"{here}: already at or beyond the arrival plane ({scenario.arrival:g} m along u_ref)")
        if len(obstacles):
            axis = np.hypot(*(obstacles[:, :2] - p[:2]).T)
            inside = np.flatnonzero(axis < reach)
            if len(inside):
                m = inside[0]
                fail(f"{here}: {axis[m]:.3f} m from the axis of cylinder {m} {_point(obstacles[m])}, inside its "
                     f"keep-out distance {reach[m]:.3f} m (radius + drone radius + margin)")
        for j in range(i):
            gap = float(np.linalg.norm(p - start[j]))
            if gap < scenario.d_agent:
                fail(f"{here}: {gap:.3f} m from {where_start}[{j}] = {_point(start[j])}, closer than "
                     f"d_agent = {scenario.d_agent:g} m")


def make_world(scenario: Scenario, seed: int | None = None) -> World:
    """Resolve a scenario into a world, checked (``check_world``). The same (scenario, seed) gives
    the same world, always."""
    seed = scenario.seed if seed is None else seed
    world_seed = scenario.obstacles.seed if scenario.obstacles.seed is not None else seed
    obstacles = generate_obstacles(scenario, world_seed)
    start = generate_start(scenario, obstacles, seed)
    check_world(scenario, obstacles, start)
    return World(scenario=scenario, seed=seed, obstacles=obstacles, start=start)
