"""NMPC solvers: built once, called with numpy arrays, one interface (``solve``) for all.

``fatrop`` (structure-exploiting interior point for optimal control) solves the NLP to
convergence; ``ipopt`` solves the very same NLP as the reference; ``rti`` takes a few SQP steps
on a condensed QP per call, warm-started by the previous step (``agent.nmpc.rti``). With
``compile`` the problem's functions are JIT-compiled to C and kept in the disk cache
(``agent.nmpc.compiled``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import casadi as ca
import numpy as np

from agent.nmpc import rti
from agent.nmpc.compiled import cache_path, cached_function, jit_options, source_digest
from agent.nmpc.problem import Problem, ProblemShape, build_problem
from agent.nmpc.rti import RtiSolver
from agent.nmpc.settings import SolveResult, SolverSettings

SOURCE_DIGEST = source_digest(__file__)  # this module's solver options, as imported: part of the cache key


def _options(problem: Problem, settings: SolverSettings, compile: bool, jit_name: str = "jit_nmpc") -> dict:
    opts: dict = {"print_time": False, "expand": True, "error_on_fail": False}
    common = {"max_iter": settings.max_iter, "mu_init": 1e-2, "tol": settings.tol}
    if settings.kind == "fatrop":
        opts.update(structure_detection="auto", equality=problem.equality, fatrop={"print_level": 0, **common})
    else:
        opts.update(ipopt={"print_level": 0, "sb": "yes", "warm_start_init_point": "yes", **common})
    if compile:
        opts.update(jit_options(jit_name))
    return opts


def load_or_build(problem: Problem, settings: SolverSettings, compile: bool) -> ca.Function:
    """The solver of ``problem`` from the disk cache, building (and storing) it if absent."""
    kind = settings.kind
    if not compile:
        return ca.nlpsol("nmpc", kind, problem.nlp, _options(problem, settings, compile))

    def build(name: str) -> ca.Function:
        return ca.nlpsol("nmpc", kind, problem.nlp, _options(problem, settings, compile, name))

    def fits(solver: ca.Function) -> bool:
        return (solver.nnz_in("x0"), solver.nnz_in("p"), solver.nnz_in("lbg")) == (
            problem.n_w, problem.layout.size, len(problem.lbg))

    return cached_function(problem, settings, kind, build, fits, (SOURCE_DIGEST,))


class NlpSolver:
    """A built solver with its problem's bounds; ``solve`` is the only per-step call."""

    def __init__(self, problem: Problem, settings: SolverSettings = SolverSettings(), compile: bool = True) -> None:
        self.problem = problem
        self.kind = settings.kind
        self.function = load_or_build(problem, settings, compile)
        self.lbg, self.ubg = problem.lbg, problem.ubg

    def reset(self) -> None:
        """Nothing to forget: fatrop and IPOPT start from the guess they are given."""

    def solve(self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> SolveResult:
        start = time.perf_counter()
        if not (np.isfinite(params).all() and np.isfinite(w0).all()):
            # Never hand NaN to the solver: fatrop's line search then never returns.
            return SolveResult(w0, False, 0, 0.0, "refused: non-finite parameters or guess")
        try:
            out = self.function(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        except RuntimeError as exc:  # a solver crash must never take the drone down
            return SolveResult(w0, False, 0, time.perf_counter() - start, f"error: {exc}")
        elapsed = time.perf_counter() - start
        stats = self.function.stats()
        w = np.asarray(out["x"]).ravel()
        success = bool(stats.get("success", False)) and bool(np.isfinite(w).all())
        return SolveResult(w, success, int(stats.get("iter_count", 0)), elapsed,
                           str(stats.get("return_status", "")))


def make_solver(shape: ProblemShape, settings: SolverSettings, compile: bool | None = None) -> NlpSolver | RtiSolver:
    """Problem + solver for ``shape``.

    ``compile`` defaults to on for the local problem (JIT saves ~15 % there) and off for the
    centralized one, whose time goes to fatrop's Riccati recursion, not to function
    evaluations (measured: N = 5 no faster compiled, and N = 10 takes minutes to compile).
    ``SWARM_NMPC_COMPILE=0`` turns compilation off everywhere (the test suite does).
    """
    compile = compiles(shape, compile)
    if settings.kind == "rti":
        return RtiSolver(build_problem(shape), settings, compile)
    return NlpSolver(build_problem(shape), settings, compile)


def compiles(shape: ProblemShape, compile: bool | None = None) -> bool:
    """Whether ``make_solver`` compiles the solver of ``shape`` (``compile`` None: its default)."""
    if compile is None:
        return os.environ.get("SWARM_NMPC_COMPILE", "1") != "0" and shape.agents == 1
    return compile


def compiled_entry(shape: ProblemShape, settings: SolverSettings, compile: bool | None = None) -> Path | None:
    """The cache entry that ``make_solver`` loads, or compiles and stores (None: not compiled)."""
    if not compiles(shape, compile):
        return None
    if settings.kind == "rti":
        return rti.cache_entry(shape)
    return cache_path(settings.kind, shape, settings, (SOURCE_DIGEST,))
