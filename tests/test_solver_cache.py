"""Compiled solvers are cached on disk and reused by other processes without recompiling."""

import subprocess
import sys

import pytest

from agent.nmpc.problem import ProblemShape
from agent.nmpc.compiled import cache_dir, formulation_key
from agent.nmpc.settings import SolverSettings
from swarm_common.scenario import load_scenario

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

SCRIPT = """
import sys, numpy as np
from agent.nmpc.problem import ProblemShape
from agent.nmpc.settings import SolverSettings
from agent.nmpc.solver import make_solver
shape = ProblemShape(agents=1, external=1, horizon=4, control_horizon=4, obstacle_slots=1, dt=0.1)
solver = make_solver(shape, SolverSettings(sys.argv[1], 30), compile=True)
lay = solver.problem.layout
p = lay.pack(x0=[0, 0, 1, 0.5, 0, 0], ext_pos=np.tile([2.0, 0.0, 1.0], 4), ext_active=[1.0],
             sep_w=[0, 1.0], obs=[3.0, 0.5, 0.45, 1.0],
             scalars=[0.8, 0.5, 1, 0, 0, 5, 5, 0.4, 0.05, 0.2, 1000, 100])
lbx = np.full(solver.problem.n_w, -np.inf); ubx = -lbx
res = solver.solve(np.zeros(solver.problem.n_w), p, lbx, ubx)
print(repr(res.w.round(9).tolist()), res.success)
"""


def run(env, kind, cwd=None):
    return subprocess.run([sys.executable, "-c", SCRIPT, kind], capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=300, check=True)


@pytest.mark.parametrize("kind", ["fatrop", "rti"])
def test_second_process_loads_the_compiled_solver(kind, tmp_path, env_with_repo, monkeypatch):
    env = {**env_with_repo, "SWARM_CACHE_DIR": str(tmp_path)}
    user_folder = tmp_path / "user"
    user_folder.mkdir()
    first = run(env, kind, cwd=user_folder)
    assert f"compiling {kind} solver" in first.stderr
    assert list(user_folder.iterdir()) == []  # CasADi's generated C file does not stay where the user is
    monkeypatch.setenv("SWARM_CACHE_DIR", str(tmp_path))
    shape = ProblemShape(agents=1, external=1, horizon=4, control_horizon=4, obstacle_slots=1, dt=0.1)
    (cached,) = cache_dir().glob(f"{kind}-*.casadi")
    if kind == "fatrop":
        from agent.nmpc import solver as solver_module

        key = formulation_key(shape, SolverSettings("fatrop", 30), True, (solver_module.SOURCE_DIGEST,))
        assert cached.name == f"fatrop-{key}.casadi"
    stamp = cached.stat().st_mtime_ns
    second = run(env, kind)
    assert "compiling" not in second.stderr
    assert cached.stat().st_mtime_ns == stamp
    assert second.stdout == first.stdout and second.stdout.strip().endswith("True")


def test_formulation_key_changes_with_the_formulation():
    base = ProblemShape(agents=1, external=3, horizon=20, control_horizon=20, obstacle_slots=8, dt=0.1)
    other = ProblemShape(agents=1, external=3, horizon=40, control_horizon=40, obstacle_slots=8, dt=0.1)
    fatrop = SolverSettings("fatrop", 50)
    assert formulation_key(base, fatrop, True) == formulation_key(base, SolverSettings("fatrop", 50), True)
    assert formulation_key(base, fatrop, True) != formulation_key(other, fatrop, True)
    assert formulation_key(base, fatrop, True) != formulation_key(base, fatrop.with_kind("ipopt"), True)
    assert formulation_key(base, fatrop, True) != formulation_key(base, SolverSettings("fatrop", 50, 1e-8), True)
    # Settings a solver does not build in leave its key alone; a module's source changes it.
    assert formulation_key(base, fatrop, True) == formulation_key(base, SolverSettings("fatrop", 50, sqp_steps=4), True)
    rti = SolverSettings("rti")
    assert formulation_key(base, rti, True) == formulation_key(base, SolverSettings("rti", 7, 1e-9, 3), True)
    assert formulation_key(base, rti, True, ("a",)) != formulation_key(base, rti, True, ("b",))


def test_the_cache_key_covers_the_dynamics_and_the_compiler_flags_as_imported():
    from agent.nmpc import compiled
    from swarm_common import dynamics

    assert compiled.source_digest(dynamics.__file__) in compiled.BUILDER_DIGESTS
    assert compiled.source_digest(compiled.__file__) in compiled.BUILDER_DIGESTS


def test_a_user_is_told_when_the_agents_will_compile_their_solver_first(tmp_path, monkeypatch):
    import dataclasses

    from agent.nmpc.local import compile_notice, local_shape
    from agent.nmpc.core import solver_settings
    from agent.nmpc.solver import compiled_entry

    monkeypatch.setenv("SWARM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("SWARM_NMPC_COMPILE", "1")
    scenario = load_scenario("forest-c")
    notice = compile_notice(scenario)
    assert "compile their NMPC solver first" in notice and str(tmp_path) in notice
    cache_dir().mkdir(parents=True)
    (cache_dir() / "rti-0123.casadi").write_bytes(b"")  # another problem's solver is cached: not this one's
    assert compile_notice(scenario) is not None
    entry = compiled_entry(local_shape(scenario), solver_settings(scenario))
    entry.write_bytes(b"")  # this one's is cached: they load it
    assert compile_notice(scenario) is None
    longer = dataclasses.replace(scenario, nmpc=dataclasses.replace(scenario.nmpc, horizon=scenario.nmpc.horizon + 5))
    assert compile_notice(longer) is not None  # another horizon: another solver
    entry.unlink()
    monkeypatch.setenv("SWARM_NMPC_COMPILE", "0")  # compilation off: nothing to wait for
    assert compile_notice(scenario) is None


def test_the_cache_entry_named_is_the_one_the_agents_write(tmp_path, monkeypatch):
    from agent.nmpc.local import LocalNmpcController, compile_notice, local_shape
    from agent.nmpc.core import solver_settings
    from agent.nmpc.solver import compiled_entry

    monkeypatch.setenv("SWARM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("SWARM_NMPC_COMPILE", "1")
    scenario = load_scenario("forest-c").with_overrides(nmpc={"horizon": 4, "control_horizon": 4})
    LocalNmpcController(scenario)  # compiles (a short horizon: seconds) and stores it
    assert compiled_entry(local_shape(scenario), solver_settings(scenario)).is_file()
    assert compile_notice(scenario) is None


def test_a_cached_function_that_does_not_fit_the_problem_is_built_again(tmp_path, monkeypatch, capfd):
    """A cache entry of other code (another version, a foreign file) under this key is not used:
    its sizes are checked, and it is rebuilt rather than crashing the agent."""
    import casadi as ca

    from agent.nmpc import rti
    from agent.nmpc.problem import build_problem
    from agent.nmpc.rti import RtiSolver

    monkeypatch.setenv("SWARM_CACHE_DIR", str(tmp_path))
    shape = ProblemShape(agents=1, external=1, horizon=4, control_horizon=4, obstacle_slots=1, dt=0.1)
    key = formulation_key(shape, SolverSettings("rti"), True, (rti.SOURCE_DIGEST,))
    cache_dir().mkdir(parents=True)
    x = ca.SX.sym("x", 2)
    ca.Function("other", [x], [2 * x]).save(str(cache_dir() / f"rti-{key}.casadi"))
    solver = RtiSolver(build_problem(shape), compile=True)
    assert "does not fit this problem; rebuilding" in capfd.readouterr().err
    assert solver.derivatives.n_out() == 6
    assert ca.Function.load(str(cache_dir() / f"rti-{key}.casadi")).n_out() == 6
