"""One rule for what a drone's controller sees: its K nearest neighbours, with their plans if fresh.

The bus agent (``agent/process.py``) and the in-process flight (``simulator/flight.py``) both
build every ``Observation`` here, from what each drone has heard of the others: so the two
runtimes cannot disagree on neighbour choice, plan staleness or who counts as cooperative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent.controller import Neighbour, Observation, Plan

AGE_TOLERANCE = 1e-9  # s: a plan exactly plan_timeout old (t - t0 in floating point) is still fresh


@dataclass(frozen=True)
class Heard:
    """What a drone has heard of another: its last state (at ``t``) and its newest plan, if any."""

    drone: str
    t: float
    pos: np.ndarray
    vel: np.ndarray
    plan: Plan | None = None
    alive: bool = True  # its controller's liveliness token has not been seen to go


def distances(own_pos: Sequence[float], others_pos: Sequence[Sequence[float]]) -> list[float]:
    """The distances (m) from ``own_pos`` to each of ``others_pos`` (rows of x, y, z), in plain Python:
    bit for bit ``np.linalg.norm(others_pos - own_pos, axis=1)`` (the same differences, squares, sum
    in the same order and a correctly rounded root), and the relay's (``swarm_common/nearby.py``). An
    agent works out a few per step after an idle gap, where each numpy call costs it microseconds."""
    x, y, z = own_pos
    sqrt = math.sqrt
    return [sqrt((px - x) * (px - x) + (py - y) * (py - y) + (pz - z) * (pz - z)) for px, py, pz in others_pos]


def choose_neighbours(own_pos: np.ndarray | Sequence[float], others_pos: np.ndarray | Sequence[Sequence[float]],
                      k: int, comm_radius: float | None = None) -> list[int]:
    """Indices into ``others_pos`` ((M, 3), or M positions: arrays or lists) of the ``k`` nearest to
    ``own_pos``, nearest first (ties: the first listed, i.e. drone-id order); with a communication
    range, only those within ``comm_radius`` (m)."""
    rows = others_pos.tolist() if isinstance(others_pos, np.ndarray) else \
        [p.tolist() if isinstance(p, np.ndarray) else p for p in others_pos]
    if not rows:
        return []
    dist = distances(own_pos.tolist() if isinstance(own_pos, np.ndarray) else own_pos, rows)
    if not all(map(math.isfinite, dist)):  # (NaN: numpy's order puts it last; Python's sort would not)
        order = np.argsort(np.array(dist), kind="stable").tolist()
    else:
        order = sorted(range(len(dist)), key=dist.__getitem__)  # (stable)
    if comm_radius is not None:
        order = [j for j in order if dist[j] <= comm_radius]
    return order[:k]


def build_observation(t: float, pos: np.ndarray, vel: np.ndarray, neighbours: Sequence[Heard],
                      obstacles: np.ndarray, plan_timeout: float, first_step: bool) -> tuple[Observation, int]:
    """The observation at ``t`` from the chosen neighbours, and how many of them had no fresh plan.

    A plan is used while its controller is alive and it is at most ``plan_timeout`` old (from its
    ``t0``, to a nanosecond, so that ``plan_timeout = dt`` keeps last step's plans); otherwise the neighbour is predicted at constant velocity. A neighbour is cooperative
    (a flockmate, not only an obstacle) while alive and planning; at the first step nobody has
    published a plan yet, so everyone alive counts as cooperative and nobody as stale.
    """
    out = []
    stale = 0
    for h in neighbours:
        plan = h.plan if h.plan is not None and h.alive and t - h.plan.t0 <= plan_timeout + AGE_TOLERANCE else None
        if plan is None and not first_step:
            stale += 1
        cooperative = h.alive and (plan is not None or first_step)
        out.append(Neighbour(h.drone, h.t, h.pos, h.vel, plan, cooperative))
    return Observation(t, pos, vel, out, obstacles), stale
