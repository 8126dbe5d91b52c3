"""Build NMPC solvers once, cache them on disk, call them with numpy arrays.

``fatrop`` (structure-exploiting interior point for optimal control) is the fast solver;
``ipopt`` solves the very same NLP as the reference. With ``compile`` the problem's functions
are JIT-compiled to C and the binary is embedded in the serialized solver, which is stored
under ``$SWARM_CACHE_DIR`` (default ``~/.cache/predictive-swarm/solvers``) keyed by a hash
of the formulation (shape, options, the source of the term and problem builders, CasADi's
version). Concurrent processes take a file lock, so only one of them compiles.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from agent.nmpc import problem as problem_module
from agent.nmpc import terms as terms_module
from agent.nmpc.problem import Problem, ProblemShape, build_problem
from swarm_common.cache import cache_root

SOLVERS = ("fatrop", "ipopt")


@dataclass(frozen=True)
class SolverSettings:
    """Which NLP solver, and when it stops: iteration cap and convergence tolerance."""

    kind: str = "fatrop"
    max_iter: int = 50
    tol: float = 1e-4

    def __post_init__(self) -> None:
        if self.kind not in SOLVERS:
            raise ValueError(f"unknown solver {self.kind!r}; choose one of {', '.join(SOLVERS)}")

    def with_kind(self, kind: str) -> "SolverSettings":
        return SolverSettings(kind, self.max_iter, self.tol)


def cache_dir() -> Path:
    return cache_root() / "solvers"


def compile_notice() -> str | None:
    """For a user about to wait on agents: that they compile their solver first, if no compiled
    solver is cached yet (None: they load one; compilation off)."""
    if os.environ.get("SWARM_NMPC_COMPILE", "1") == "0" or any(cache_dir().glob("*.casadi")):
        return None
    return (f"the agents compile their NMPC solver first (once: about 30-40 s on a 2-core laptop; "
            f"cached afterwards in {cache_dir()})")


def _jit_name(key: str) -> str:
    """The generated C file's prefix, unique to this build: CasADi's nlpsol writes a copy of the file
    (``<prefix><random>.c``) to the current folder whatever ``jit_options.directory`` says, and
    leaves it there; ``load_or_build`` removes it."""
    return f"jit_nmpc_{key}_{os.getpid()}_"


def _options(problem: Problem, settings: SolverSettings, compile: bool, jit_name: str = "jit_nmpc") -> dict:
    opts: dict = {"print_time": False, "expand": True, "error_on_fail": False}
    common = {"max_iter": settings.max_iter, "mu_init": 1e-2, "tol": settings.tol}
    if settings.kind == "fatrop":
        opts.update(structure_detection="auto", equality=problem.equality, fatrop={"print_level": 0, **common})
    else:
        opts.update(ipopt={"print_level": 0, "sb": "yes", "warm_start_init_point": "yes", **common})
    if compile:
        scratch = cache_dir() / "build"  # the compiler's temporary files: here, not in the user's folder
        scratch.mkdir(parents=True, exist_ok=True)
        opts.update(jit=True, compiler="shell", jit_serialize="embed", jit_temp_suffix=True, jit_name=jit_name,
                    jit_options={"flags": ["-O1"], "verbose": False, "directory": f"{scratch}{os.sep}"})
    return opts


def formulation_key(shape: ProblemShape, settings: SolverSettings, compile: bool) -> str:
    """Hash of everything that determines the compiled solver."""
    sources = b"".join(Path(m.__file__).read_bytes() for m in (terms_module, problem_module))
    blob = json.dumps(
        {"shape": shape.to_dict(), "settings": asdict(settings), "compile": compile,
         "casadi": ca.__version__, "source": hashlib.sha256(sources).hexdigest()},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def load_or_build(problem: Problem, settings: SolverSettings, compile: bool) -> ca.Function:
    """The solver of ``problem`` from the disk cache, building (and storing) it if absent."""
    kind = settings.kind
    if not compile:
        return ca.nlpsol("nmpc", kind, problem.nlp, _options(problem, settings, compile))
    key = formulation_key(problem.shape, settings, compile)
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{kind}-{key}.casadi"
    with open(folder / f"{kind}-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            try:
                return ca.Function.load(str(path))
            except RuntimeError as exc:
                print(f"solver cache {path} unreadable ({exc}); rebuilding", file=sys.stderr)
        start = time.perf_counter()
        shape = problem.shape
        print(f"compiling {kind} solver (agents={shape.agents}, external={shape.external}, "
              f"P={shape.horizon}); cached afterwards in {folder} ...", file=sys.stderr, flush=True)
        name = _jit_name(key)
        try:
            solver = ca.nlpsol("nmpc", kind, problem.nlp, _options(problem, settings, compile, name))
        finally:
            for stray in Path.cwd().glob(f"{name}*.c"):  # not in the user's folder (see ``_jit_name``)
                stray.unlink(missing_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        solver.save(str(tmp))
        tmp.replace(path)
        print(f"compiled in {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
        return solver


@dataclass
class SolveResult:
    w: np.ndarray
    success: bool
    iterations: int
    solve_time: float
    status: str


class NlpSolver:
    """A built solver with its problem's bounds; ``solve`` is the only per-step call."""

    def __init__(self, problem: Problem, settings: SolverSettings = SolverSettings(), compile: bool = True) -> None:
        self.problem = problem
        self.kind = settings.kind
        self.function = load_or_build(problem, settings, compile)
        self.lbg, self.ubg = problem.lbg, problem.ubg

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


def make_solver(shape: ProblemShape, settings: SolverSettings, compile: bool | None = None) -> NlpSolver:
    """Problem + solver for ``shape``.

    ``compile`` defaults to on for the local problem (JIT saves ~15 % there) and off for the
    centralized one, whose time goes to fatrop's Riccati recursion, not to function
    evaluations (measured: N = 5 no faster compiled, and N = 10 takes minutes to compile).
    ``SWARM_NMPC_COMPILE=0`` turns compilation off everywhere (the test suite does).
    """
    if compile is None:
        compile = os.environ.get("SWARM_NMPC_COMPILE", "1") != "0" and shape.agents == 1
    return NlpSolver(build_problem(shape), settings, compile)
