"""A communication range (``swarm.comm_radius``): cell keys, whom an agent hears, a 20-drone flight."""

import math

import numpy as np
import pytest

from agent.observation import choose_neighbours
from agent.process import Hearing
from orchestrator.distributed import run_distributed
from orchestrator.inprocess import run_inprocess
from swarm_common.runrecord import load_run
from swarm_common.scenario import scenario_from_toml
from swarm_common.wire import CELL_SIZE, Keys, State, cell_of, cells_within, drone_ids, key_mismatch

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

WIDE = """
name = "wide"
[region]
length = 2.0
width = 12.0
[swarm]
n_agents = 20
neighbours = 3
comm_radius = 1.0
[obstacles]
density = 0.06
x_min = 0.5
[start]
center = [-0.5, 6.0, 1.5]
size = [1.0, 11.0, 0.6]
min_separation = 0.45
[mission]
duration = 20.0
"""


def cell_distance(pos: np.ndarray, cell: str) -> float:
    """Horizontal distance from ``pos`` to the nearest point of ``cell``."""
    ix, iy = (int(v) for v in cell[1:].split("_"))
    dx = max(ix * CELL_SIZE - pos[0], 0.0, pos[0] - (ix + 1) * CELL_SIZE)
    dy = max(iy * CELL_SIZE - pos[1], 0.0, pos[1] - (iy + 1) * CELL_SIZE)
    return math.hypot(dx, dy)


def test_cells_within_are_exactly_the_cells_that_reach_into_the_disc():
    rng = np.random.default_rng(0)
    for _ in range(200):
        pos, radius = rng.uniform(-20, 20, 3), rng.uniform(0.1, 4.0)
        cells = cells_within(pos, radius)
        assert all(cell_distance(pos, c) <= radius + 1e-12 for c in cells)
        angle, r = rng.uniform(0, 2 * np.pi, 500), radius * np.sqrt(rng.uniform(0, 1, 500))
        inside = pos[:2] + np.stack([r * np.cos(angle), r * np.sin(angle)], axis=1)
        assert {cell_of(p) for p in inside} <= cells  # every point of the disc lies in a listed cell
        ring = cells_within(pos, radius + 2 * CELL_SIZE) - cells
        assert all(cell_distance(pos, c) > radius for c in ring)  # and no cell beyond it is listed


def test_a_range_too_wide_for_cells_gives_none_not_millions_of_cells():
    assert cells_within([0.0, 0.0], 1000.0, limit=400) is None
    assert len(cells_within([0.3, 0.4], 2.7, limit=400)) < 400


def test_a_state_travels_only_on_its_own_cells_key():
    keys = Keys("t")
    st = State(drone="cf1", pos=np.array([0.5, -2.5, 1.0]), vel=np.zeros(3))
    assert cell_of(st.pos) == "c0_-3" and keys.state_of(st) == "swarm/t/state/c0_-3/cf1"
    assert key_mismatch(st, keys.state("cf1", "c0_-3")) is None
    assert key_mismatch(st, keys.state("cf1", "c0_-2")) is not None  # another cell
    assert key_mismatch(st, keys.state("cf2", "c0_-3")) is not None  # another drone


def test_in_range_must_name_known_drones():
    import msgpack

    from swarm_common.wire import WireError, decode, encode

    known = {"cf1", "cf2"}
    good = encode(State(drone="cf1", pos=np.zeros(3), vel=np.zeros(3), in_range=["cf2"]))
    assert decode(good, State, known).in_range == ["cf2"]
    for bad in (["cf9"], "cf2", [3], ["cf2"] * 300, ["cf2", "cf2"], ["cf1"]):
        payload = msgpack.packb({**msgpack.unpackb(good), "in_range": bad})
        with pytest.raises(WireError, match="in_range"):
            decode(payload, State, known)


def test_only_drones_within_the_range_are_chosen():
    own = np.zeros(3)
    others = np.array([[1.6, 0, 0], [0.5, 0, 0], [0, 3.0, 0], [0, 0, 1.0]])
    assert choose_neighbours(own, others, 3).tolist() == [1, 3, 0]
    assert choose_neighbours(own, others, 3, comm_radius=1.5).tolist() == [1, 3]
    assert choose_neighbours(own, others, 3, comm_radius=0.2).tolist() == []


@pytest.mark.slow
def test_twenty_drones_with_a_range_fly_as_in_process_and_use_only_drones_in_range(tmp_path):
    """Lockstep over Zenoh, 20 agents each hearing its cells: the same flight as in-process (so
    deterministic), no collision, and every observation made of exactly the K nearest in range."""
    scenario = scenario_from_toml(WIDE)
    out = run_distributed(scenario, seed=2, runs_root=tmp_path / "bus", progress=False)
    rec = load_run(out.run_dir)
    assert out.summary.completed
    assert out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    ref = load_run(run_inprocess(scenario, "nmpc", seed=2, runs_root=tmp_path / "ref").run_dir)
    np.testing.assert_array_equal(rec.trajectory.pos, ref.trajectory.pos)

    pos = rec.trajectory.pos[:-1]  # the last tick is the end of the run: no step taken
    gap = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    n, k, radius = scenario.swarm.n_agents, scenario.swarm.neighbours, scenario.swarm.comm_radius
    in_range = (gap <= radius).sum(axis=-1) - 1
    used = rec.trajectory.extra["neighbours"][:-1]
    np.testing.assert_array_equal(used, np.minimum(k, in_range))
    assert (in_range < k).any() and (in_range < n - 1).all()  # the range did cut, and always did

    # Each agent took in every state of the drones in range, and nothing from beyond its
    # hearing (range + margin, judged on its own latest state, hence one step of slack): states
    # of every tick including the last (the end of the run), plans of every tick but the last.
    hearing = Hearing.from_scenario(scenario, lockstep=True)
    slack = 2 * scenario.limits.v_max * scenario.mission.dt
    every = rec.trajectory.pos
    gap_all = np.linalg.norm(every[:, :, None] - every[:, None, :], axis=-1)
    steps = len(pos)
    received = []
    for i, drone in enumerate(drone_ids(n)):
        intake = rec.info["intake"][drone]["received"]
        near = np.delete(gap_all[:, i], i, axis=1) <= hearing.heard + slack  # (T, N-1)
        states_in_range = in_range[:, i].sum()
        assert states_in_range + steps <= intake <= near.sum() + near[:-1].sum() + len(every), drone
        received.append(intake)
    assert sum(received) < n * (2 * (n - 1) + 1) * steps / 2  # under half of what hearing everyone takes
