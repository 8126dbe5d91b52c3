"""One place that makes a drone's controller from a scenario: ``make_controller(kind, scenario)``.

``kind`` is ``pf``, ``nmpc``, or a plug-in: ``package.module:factory`` or
``path/to/file.py:factory``, where ``factory(scenario)`` returns an object with
``compute(Observation) -> ControlOutput`` (``agent/controller.py``; an example is
``examples/custom_controller.py``). The agent process, the in-process flight and the
benchmarks all ask here, so the choice of controller is made once.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path
from typing import Callable

import numpy as np

from agent.controller import ControlOutput, Controller, Observation
from swarm_common.scenario import Scenario

CONTROLLERS = ("pf", "nmpc")


def is_plugin(kind: str) -> bool:
    """Whether ``kind`` names a plug-in (``module:factory`` or ``file.py:factory``)."""
    return ":" in kind


def check_kind(kind: str) -> None:
    """A clear error for a controller that is neither built in nor shaped like a plug-in."""
    if kind not in CONTROLLERS and not is_plugin(kind):
        raise ValueError(f"unknown controller {kind!r}; choose one of {', '.join(CONTROLLERS)}, "
                         "or a plug-in as package.module:factory or path/to/file.py:factory")


def controller_label(kind: str) -> str:
    """A name for run folders: the kind itself, or ``plugin-<factory>`` for a plug-in."""
    if not is_plugin(kind):
        return kind
    return "plugin-" + re.sub(r"[^\w.-]", "-", kind.rpartition(":")[2])


def load_plugin(spec: str) -> Callable[[Scenario], Controller]:
    """The factory a plug-in spec names; ValueError / FileNotFoundError say what is wrong with it."""
    where, _, attr = spec.rpartition(":")
    if not where or not attr:
        raise ValueError(f"controller {spec!r}: expected package.module:factory or path/to/file.py:factory")
    if where.endswith(".py"):
        path = Path(where).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"controller {spec!r}: no file {path}")
        module_spec = importlib.util.spec_from_file_location(f"swarm_plugin_{path.stem}", path)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as exc:
            raise ValueError(f"controller {spec!r}: cannot import {where}: {exc}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"controller {spec!r}: {where} has no callable {attr!r}")
    return factory


class PluginController:
    """A plug-in's controller, held to the interface: its failures and bad outputs are clear errors."""

    def __init__(self, spec: str, inner: Controller) -> None:
        self.spec, self.inner = spec, inner

    def compute(self, obs: Observation) -> ControlOutput:
        try:
            out = self.inner.compute(obs)
        except Exception as exc:
            raise RuntimeError(f"controller {self.spec}: {type(exc).__name__}: {exc}") from exc
        if not isinstance(out, ControlOutput):
            raise RuntimeError(f"controller {self.spec}: compute returned {type(out).__name__}, "
                               "expected agent.controller.ControlOutput")
        acc = np.asarray(out.acc, dtype=float)
        if acc.shape != (3,):
            raise RuntimeError(f"controller {self.spec}: acc has shape {acc.shape}, expected (3,)")
        out.acc = acc
        return out


def make_controller(kind: str, scenario: Scenario, *, realtime: bool = False, solver: str | None = None,
                    compile: bool | None = None) -> Controller:
    """A new controller for one drone.

    ``realtime``: the NMPC rejects solves over its time budget (wall clock); ``solver`` and
    ``compile`` pick the NMPC's solver (fatrop, ipopt) and whether it is JIT-compiled (default:
    the scenario's choice and ``SWARM_NMPC_COMPILE``).
    """
    check_kind(kind)
    # Imported on demand: a PF agent never loads CasADi (start-up time of many agent processes).
    if kind == "pf":
        from agent.pf import PotentialFieldController

        return PotentialFieldController(scenario)
    if kind == "nmpc":
        from agent.nmpc.local import LocalNmpcController

        return LocalNmpcController(scenario, solver, compile, enforce_deadline=realtime)
    inner = load_plugin(kind)(scenario)
    if not callable(getattr(inner, "compute", None)):
        raise ValueError(f"controller {kind!r}: the factory returned {type(inner).__name__}, "
                         "which has no compute(observation)")
    return PluginController(kind, inner)
