"""Compiled CasADi functions, cached on disk and shared between processes.

A JIT-compiled function embeds its binary and is stored under ``$SWARM_CACHE_DIR`` (default
``~/.cache/predictive-swarm/solvers``), keyed by a hash of the formulation (shape, settings, the
source of the term and problem builders, CasADi's version). Concurrent processes take a file
lock, so only one of them compiles.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import casadi as ca

from agent.nmpc import problem as problem_module
from agent.nmpc import terms as terms_module
from agent.nmpc.problem import Problem, ProblemShape
from agent.nmpc.settings import SolverSettings
from swarm_common import dynamics as dynamics_module
from swarm_common.cache import cache_root


def source_digest(path: str) -> str:
    """SHA-256 of a module's source. Taken when the module is imported: the code that runs is the
    code that was read then, whatever the file holds later (an edit while a run goes on must not
    file the old code's solver under the new code's key)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# What every cached function is built from, as this process loaded it: the cost terms, the
# problem, the dynamics inside it, and this module (the compiler's flags).
BUILDER_DIGESTS = tuple(source_digest(m.__file__) for m in (terms_module, problem_module, dynamics_module)) + (
    source_digest(__file__),)


def cache_dir() -> Path:
    return cache_root() / "solvers"


def compile_notice(entry: Path | None) -> str | None:
    """For a user about to wait on agents: that they compile their solver first, if its cache
    ``entry`` (``cache_path``; None: not compiled) is not there yet (None: they load it)."""
    if entry is None or entry.is_file():
        return None
    return (f"the agents compile their NMPC solver first (once for this problem: about 20 s on a 2-core "
            f"laptop; cached afterwards in {entry.parent})")


def _jit_name(key: str) -> str:
    """The generated C file's prefix, unique to this build: CasADi's nlpsol writes a copy of the file
    (``<prefix><random>.c``) to the current folder whatever ``jit_options.directory`` says, and
    leaves it there; ``load_or_build`` removes it."""
    return f"jit_nmpc_{key}_{os.getpid()}_"


def jit_options(jit_name: str, flags: tuple[str, ...] = ("-O1",)) -> dict:
    """CasADi options that JIT-compile a function and embed its binary (so it can be saved)."""
    scratch = cache_dir() / "build"  # the compiler's temporary files: here, not in the user's folder
    scratch.mkdir(parents=True, exist_ok=True)
    return {"jit": True, "compiler": "shell", "jit_serialize": "embed", "jit_temp_suffix": True, "jit_name": jit_name,
            "jit_options": {"flags": list(flags), "verbose": False, "directory": f"{scratch}{os.sep}"}}


def formulation_key(shape: ProblemShape, settings: SolverSettings, compile: bool, extra_digests: tuple = ()) -> str:
    """Hash of everything that determines the compiled solver: the shape, the settings that enter it
    (``settings.compiled_fields``), CasADi's version, the builders' sources and ``extra_digests``
    (``source_digest`` of more modules whose code shapes it, e.g. the solver's options)."""
    used = {name: value for name, value in asdict(settings).items() if name in settings.compiled_fields()}
    blob = json.dumps(
        {"shape": shape.to_dict(), "settings": used, "compile": compile,
         "casadi": ca.__version__, "source": hashlib.sha256("".join(BUILDER_DIGESTS + extra_digests).encode()).hexdigest()},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def cache_path(kind: str, shape: ProblemShape, settings: SolverSettings, extra_digests: tuple = ()) -> Path:
    """Where the compiled function of this formulation is cached (``cached_function``)."""
    return cache_dir() / f"{kind}-{formulation_key(shape, settings, True, extra_digests)}.casadi"


def cached_function(problem: Problem, settings: SolverSettings, kind: str, build: Callable[[str], ca.Function],
                    fits: Callable[[ca.Function], bool], extra_digests: tuple = ()) -> ca.Function:
    """A compiled function of ``problem`` from the disk cache; ``build(jit_name)`` makes it (JIT,
    binary embedded) when absent, and it is stored for the next process. A cached one that does
    not ``fits`` (its inputs' and outputs' sizes) is built again."""
    key = formulation_key(problem.shape, settings, True, extra_digests)
    path = cache_path(kind, problem.shape, settings, extra_digests)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            try:
                cached = ca.Function.load(str(path))
                if fits(cached):
                    return cached
                print(f"solver cache {path} does not fit this problem; rebuilding", file=sys.stderr)
            except RuntimeError as exc:
                print(f"solver cache {path} unreadable ({exc}); rebuilding", file=sys.stderr)
        start = time.perf_counter()
        shape = problem.shape
        print(f"compiling {kind} solver (agents={shape.agents}, external={shape.external}, "
              f"P={shape.horizon}); cached afterwards in {folder} ...", file=sys.stderr, flush=True)
        name = _jit_name(key)
        try:
            solver = build(name)
        finally:
            for stray in Path.cwd().glob(f"{name}*.c"):  # not in the user's folder (see ``_jit_name``)
                stray.unlink(missing_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        solver.save(str(tmp))
        tmp.replace(path)
        print(f"compiled in {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
        return solver
