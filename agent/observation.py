"""One rule for what a drone's controller sees: its K nearest neighbours, with their plans if fresh.

The bus agent (``agent/process.py``) and the in-process flight (``simulator/flight.py``) both
build every ``Observation`` here, from what each drone has heard of the others: so the two
runtimes cannot disagree on neighbour choice, plan staleness or who counts as cooperative.
"""

from __future__ import annotations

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


def choose_neighbours(own_pos: np.ndarray, others_pos: np.ndarray, k: int,
                      comm_radius: float | None = None) -> np.ndarray:
    """Indices into ``others_pos`` (M, 3) of the ``k`` nearest to ``own_pos``, nearest first;
    with a communication range, only those within ``comm_radius`` (m)."""
    if len(others_pos) == 0:
        return np.zeros(0, dtype=int)
    dist = np.linalg.norm(others_pos - own_pos, axis=1)
    order = np.argsort(dist, kind="stable")  # ties: the first listed (drone-id order) wins
    if comm_radius is not None:
        order = order[dist[order] <= comm_radius]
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
