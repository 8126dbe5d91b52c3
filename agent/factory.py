"""One place that makes a drone's controller from a scenario: ``make_controller("pf" | "nmpc", ...)``.

The agent process, the in-process flight and the benchmarks all ask here, so the choice of
controller (and its options) is made once.
"""

from __future__ import annotations

from agent.controller import Controller
from swarm_common.scenario import Scenario

CONTROLLERS = ("pf", "nmpc")


def make_controller(kind: str, scenario: Scenario, *, realtime: bool = False, solver: str | None = None,
                    compile: bool | None = None) -> Controller:
    """A new controller for one drone.

    ``realtime``: the NMPC rejects solves over its time budget (wall clock); ``solver`` and
    ``compile`` pick the NMPC's solver (fatrop, ipopt) and whether it is JIT-compiled (default:
    the scenario's choice and ``SWARM_NMPC_COMPILE``).
    """
    # Imported on demand: a PF agent never loads CasADi (start-up time of many agent processes).
    if kind == "pf":
        from agent.pf import PotentialFieldController

        return PotentialFieldController(scenario)
    if kind == "nmpc":
        from agent.nmpc.local import LocalNmpcController

        return LocalNmpcController(scenario, solver, compile, enforce_deadline=realtime)
    raise ValueError(f"unknown controller {kind!r}; choose one of {', '.join(CONTROLLERS)}")
