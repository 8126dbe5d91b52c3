"""The small interface every per-drone controller implements (PF and local NMPC alike).

An agent process, the in-process simulator and the tests all drive a controller the same way:
build an ``Observation`` (own state, K nearest neighbours with their plans, the obstacle map;
``agent/observation.py`` builds it), call ``compute``, and use the ``ControlOutput``
(acceleration, predicted plan, solve stats). ``agent/factory.py`` makes one from a scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from swarm_common.dynamics import constant_velocity

# Solve status codes, recorded per step and per agent (run record, telemetry).
STATUS_OK = 0
STATUS_SUBOPTIMAL = 1  # solver stopped early (iteration cap) but returned a usable plan
STATUS_FALLBACK_PLAN = 2  # solve failed or overran its budget: shifted previous plan used
STATUS_FALLBACK_BRAKE = 3  # no usable plan: braking within the acceleration limit
STATUS_NAMES = {0: "ok", 1: "suboptimal", 2: "fallback-plan", 3: "fallback-brake"}


@dataclass(frozen=True)
class Plan:
    """A predicted trajectory: ``states`` (P+1, 6) of [p, v], the first one at time ``t0``."""

    t0: float
    dt: float
    states: np.ndarray

    def positions_at(self, t: float, steps: int) -> np.ndarray:
        """Positions (steps+1, 3) at t, t+dt, ...: the plan shifted to ``t``, extrapolated at its end."""
        return plans_positions_at(self.states[None], np.array([self.t0]), self.dt, t, steps)[0]


def plans_positions_at(states: np.ndarray, t0: np.ndarray, dt: float, t: float, steps: int) -> np.ndarray:
    """``Plan.positions_at`` for n plans of one length and step at once: ``states`` (n, L, 6)
    starting at ``t0`` (n,); positions (n, steps+1, 3), linear between a plan's stages and at
    constant velocity past its last."""
    idx = np.arange(steps + 1)[None, :] + ((t - t0) / dt)[:, None]  # (n, steps+1), in stages
    last = states.shape[1] - 1
    base = np.minimum(np.maximum(np.floor(idx).astype(int), 0), last)  # (np.clip is slower)
    frac = np.maximum(idx - base, 0.0)[..., None]
    rows = np.arange(len(states))[:, None]
    here = states[rows, base, :3]
    p = here + frac * (states[rows, np.minimum(base + 1, last), :3] - here)
    beyond = idx > last
    if beyond.any():
        tail = states[:, last]
        coast = tail[:, None, :3] + ((idx - last) * dt)[..., None] * tail[:, None, 3:]
        p = np.where(beyond[..., None], coast, p)
    return p


def plan_rows_at(plan: Plan, t: float, steps: int) -> list[tuple[float, float, float]]:
    """``plan.positions_at(t, steps)`` in plain Python, bit for bit (the same operations, one
    number at a time), for a finite shift ``(t - t0) / dt``. An agent steps every 100 ms, and
    after such a gap numpy's two dozen calls on three plans cost it 0.3 ms, this 0.2 (docs/nmpc.md,
    "One agent's control step"); back to back numpy is the quicker."""
    states, dt = plan.states, plan.dt
    rows = states[:, :3].tolist()
    last = len(rows) - 1
    shift = (t - plan.t0) / dt
    px, py, pz, vx, vy, vz = states[last].tolist()
    out = []
    append, floor = out.append, math.floor
    for j in range(steps + 1):
        idx = j + shift
        if idx > last:  # past the plan's end: at its last velocity
            c = (idx - last) * dt
            append((px + c * vx, py + c * vy, pz + c * vz))
            continue
        base = min(max(floor(idx), 0), last)
        frac = max(idx - base, 0.0)
        a, b = rows[base], rows[min(base + 1, last)]
        append((a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1]), a[2] + frac * (b[2] - a[2])))
    return out


def predicted_rows(nbr: Neighbour, t: float, steps: int, dt: float) -> list:
    """``nbr.predicted_positions(t, steps, dt)`` as steps+1 rows of Python floats, bit for bit: a
    plan's in plain Python (``plan_rows_at``), unless its shift in time is not finite (or its step 0:
    numpy's division, which gives inf, not Python's, which raises)."""
    plan = nbr.plan
    if plan is not None and plan.dt != 0 and math.isfinite((t - plan.t0) / plan.dt):
        return plan_rows_at(plan, t, steps)
    return nbr.predicted_positions(t, steps, dt).tolist()


@dataclass(frozen=True)
class Neighbour:
    """What an agent knows of another drone: its last state and, if fresh, its last plan.

    A non-cooperative neighbour (its controller lost or stale) is an obstacle to avoid, not a
    flockmate: it stays in the collision constraints and leaves the separation/cohesion terms.
    """

    drone: str
    t: float
    pos: np.ndarray
    vel: np.ndarray
    plan: Plan | None = None
    cooperative: bool = True

    def predicted_positions(self, t: float, steps: int, dt: float) -> np.ndarray:
        """(steps+1, 3) positions from ``t``: its plan if it has one, else constant velocity."""
        if self.plan is not None:
            return self.plan.positions_at(t, steps)
        pos = self.pos + (t - self.t) * self.vel
        return constant_velocity(pos, self.vel, steps, dt)[:, :3]


@dataclass(frozen=True)
class Observation:
    """Everything a controller may use at one control step."""

    t: float
    pos: np.ndarray
    vel: np.ndarray
    neighbours: Sequence[Neighbour]
    obstacles: np.ndarray  # (M, 3) cylinders x, y, r: the map the agent knows


@dataclass
class SolveStats:
    solve_time: float = 0.0
    iterations: int = 0
    status: int = STATUS_OK
    violation: float = 0.0  # largest safety-constraint violation of the plan, m^2 (slack)
    detail: str = ""


@dataclass
class ControlOutput:
    """What a controller decides at one step: the acceleration to apply, its predicted plan, solve stats."""

    acc: np.ndarray
    plan: Plan | None = None
    stats: SolveStats = field(default_factory=SolveStats)


class Controller(Protocol):
    """One drone's brain: an observation in, a command out. A controller that carries state
    between steps (a warm start) may also have ``reset()``: the agent calls it when it comes back
    after the simulator wrote it off (a frozen process), so that what it does next does not
    depend on what it computed while catching up."""

    def compute(self, obs: Observation) -> ControlOutput: ...
