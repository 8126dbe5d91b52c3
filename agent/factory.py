"""One place that makes a drone's controller from a scenario: ``make_controller(kind, scenario)``.

``kind`` is ``pf``, ``nmpc``, or a plug-in: ``package.module:factory`` or
``path/to/file.py:factory``, where ``factory(scenario)`` returns an object with
``compute(Observation) -> ControlOutput`` (``agent/controller.py``; an example is
``examples/custom_controller.py``). The agent process, the in-process flight and the
benchmarks all ask here, so the choice of controller is made once.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import re
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from agent.controller import STATUS_NAMES, ControlOutput, Controller, Observation, Plan, SolveStats
from swarm_common.scenario import Scenario

CONTROLLERS = ("pf", "nmpc")


def is_plugin(kind: str) -> bool:
    """Whether ``kind`` names a plug-in (``module:factory`` or ``file.py:factory``)."""
    return ":" in kind


def check_kind(kind: str) -> None:
    """A clear error for a controller that is neither built in nor shaped like a plug-in."""
    if kind.endswith(".py") and not is_plugin(kind):
        raise ValueError(f"controller {kind!r}: name the factory too, e.g. {kind}:make")
    if kind not in CONTROLLERS and not is_plugin(kind):
        raise ValueError(f"unknown controller {kind!r}; choose one of {', '.join(CONTROLLERS)}, "
                         "or a plug-in as package.module:factory or path/to/file.py:factory")


def absolute_kind(kind: str) -> str:
    """The same controller for a process started in another folder: a plug-in file's path made absolute."""
    where, sep, attr = kind.rpartition(":")
    if sep and where.endswith(".py"):
        return f"{Path(where).expanduser().resolve()}:{attr}"
    return kind


def controller_label(kind: str) -> str:
    """A name for run folders: the kind itself, or ``plugin-<factory>`` for a plug-in."""
    if not is_plugin(kind):
        return kind
    return "plugin-" + re.sub(r"[^\w.-]", "-", kind.rpartition(":")[2])


@functools.lru_cache(maxsize=None)
def load_plugin(spec: str) -> Callable[[Scenario], Controller]:
    """The factory a plug-in spec names, its module loaded once; ValueError / FileNotFoundError say what is wrong."""
    where, _, attr = spec.rpartition(":")
    if not where or not attr:
        raise ValueError(f"controller {spec!r}: expected package.module:factory or path/to/file.py:factory")
    try:
        if where.endswith(".py"):
            path = Path(where).expanduser()
            if not path.is_file():
                raise FileNotFoundError(f"controller {spec!r}: no file {path}")
            name = f"swarm_plugin_{path.stem}"
            module_spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[name] = module  # dataclasses and pickling look their module up here
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except FileNotFoundError:
        raise
    except (Exception, SystemExit) as exc:  # whatever the plug-in's own code raises while loading
        raise ValueError(f"controller {spec!r}: cannot load {where}: {type(exc).__name__}: {exc}") from None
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
        except (Exception, SystemExit) as exc:
            raise RuntimeError(f"controller {self.spec}: {type(exc).__name__}: {exc}") from None
        return self.checked(out)

    def checked(self, out: object) -> ControlOutput:
        """``out`` if it keeps the interface: a ControlOutput, a finite acceleration (3,), a Plan or None."""
        if not isinstance(out, ControlOutput):
            raise RuntimeError(f"controller {self.spec}: compute returned {type(out).__name__}, "
                               "expected agent.controller.ControlOutput")
        acc = np.asarray(out.acc, dtype=float)
        if acc.shape != (3,) or not np.isfinite(acc).all():
            raise RuntimeError(f"controller {self.spec}: acc must be 3 finite numbers, got {out.acc!r}")
        if out.plan is not None:
            states = np.asarray(getattr(out.plan, "states", None), dtype=float) if isinstance(out.plan, Plan) else None
            if states is None or states.ndim != 2 or states.shape[1] != 6 or len(states) < 1 \
                    or not np.isfinite(states).all():
                raise RuntimeError(f"controller {self.spec}: plan must be an agent.controller.Plan with finite "
                                   "states of shape (P+1, 6), or None")
        if not isinstance(out.stats, SolveStats) or out.stats.status not in STATUS_NAMES:
            raise RuntimeError(f"controller {self.spec}: stats must be an agent.controller.SolveStats "
                               f"with a status among {sorted(STATUS_NAMES)}")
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
    factory = load_plugin(kind)
    try:
        inner = factory(scenario)
    except (Exception, SystemExit) as exc:
        raise ValueError(f"controller {kind!r}: the factory failed: {type(exc).__name__}: {exc}") from None
    if not callable(getattr(inner, "compute", None)):
        raise ValueError(f"controller {kind!r}: the factory returned {type(inner).__name__}, "
                         "which has no compute(observation)")
    return PluginController(kind, inner)
