"""A communication range (``swarm.comm_radius``): state keys, whom an agent chooses, a 20-drone flight."""

import numpy as np
import pytest

from agent.observation import choose_neighbours
from orchestrator.distributed import run_distributed
from orchestrator.inprocess import run_inprocess
from swarm_common.runrecord import load_run
from swarm_common.scenario import scenario_from_toml
from swarm_common.wire import Keys, State, cell_of, drone_ids, key_mismatch
from conftest import wait_until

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


def test_a_state_travels_only_on_its_own_cells_key():
    keys = Keys("t")
    st = State(drone="cf1", pos=np.array([0.5, -2.5, 1.0]), vel=np.zeros(3))
    assert cell_of(st.pos) == "c0_-3" and keys.state_of(st) == "swarm/t/state/c0_-3/cf1"
    assert key_mismatch(st, keys.state("cf1", "c0_-3")) is None
    assert key_mismatch(st, keys.state("cf1", "c0_-2")) is not None  # another cell
    assert key_mismatch(st, keys.state("cf2", "c0_-3")) is not None  # another drone


def test_only_drones_within_the_range_are_chosen():
    own = np.zeros(3)
    others = np.array([[1.6, 0, 0], [0.5, 0, 0], [0, 3.0, 0], [0, 0, 1.0]])
    assert choose_neighbours(own, others, 3) == [1, 3, 0]
    assert choose_neighbours(own, others, 3, comm_radius=1.5) == [1, 3]
    assert choose_neighbours(own, others, 3, comm_radius=0.2) == []


@pytest.mark.slow
def test_twenty_drones_with_a_range_fly_as_in_process_and_use_only_drones_in_range(tmp_path):
    """Lockstep over Zenoh, 20 agents each hearing its Nearby messages: the same flight as in-process (so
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

    # Each agent took in, per step, its own state and those of the drones in range, and (from tick 1)
    # their plans of the tick before: exactly, nothing from beyond its range. The count is its last
    # telemetry's, sent at the last step taken (before the end of the run).
    received = []
    for i, drone in enumerate(drone_ids(n)):
        intake = rec.info["intake"][drone]
        assert intake["overheard"] == 0, drone
        assert intake["received"] == len(pos) + in_range[:, i].sum() + in_range[1:, i].sum(), drone
        received.append(intake["received"])
    assert sum(received) < n * (2 * (n - 1) + 1) * len(pos) / 2  # under half of what hearing everyone takes


def test_in_real_time_slots_spread_the_agents_steps_over_the_period(tmp_path):
    """mission.phases = 3, real time, processes: each drone's Nearby comes once per tick, at its slot's
    time (drone i's at tick * dt + (i mod 3) * dt / 3, its neighbours' states of that moment), each slot
    with its clock; the flight ends without collision and the loop's latency counts every step."""
    import socket
    import threading

    from swarm_common.bus import BusConfig, free_port, on_zenoh_thread, open_session
    from swarm_common.nearby import slots
    from swarm_common.wire import Clock, Nearby, decode

    scenario = scenario_from_toml(WIDE).with_overrides(swarm={"n_agents": 6}, mission={"phases": 3, "duration": 15.0})
    port, keys, dt = free_port(), Keys("slots"), scenario.mission.dt
    drones = drone_ids(6)
    heard: list[Nearby] = []
    clocks: list[Clock] = []
    done: dict = {}
    flight = threading.Thread(target=lambda: done.update(out=run_distributed(
        scenario, seed=2, lockstep=False, runs_root=tmp_path, progress=False, bus=BusConfig(hub_port=port),
        swarm_id="slots")))
    flight.start()

    def hub_up() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    listener = None
    try:
        assert wait_until(hub_up, 60.0)
        listener = open_session(BusConfig(hub_port=port))
        subs = [listener.declare_subscriber(keys.nearby(), on_zenoh_thread(
                    lambda s: heard.append(decode(s.payload.to_bytes(), Nearby, set(drones))))),
                listener.declare_subscriber(keys.clock(), on_zenoh_thread(
                    lambda s: clocks.append(decode(s.payload.to_bytes(), Clock))))]
        flight.join(180.0)
    finally:
        flight.join(180.0)
        if listener is not None:
            for sub in subs:
                sub.undeclare()
            listener.close()
    out = done["out"]
    assert out.summary.completed and out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    slot_of = slots(drones, 3)
    seen = [(m.tick, m.drone) for m in heard]
    assert len(set(seen)) == len(seen) > 6 * 20  # one message per drone and tick, for 20 ticks and more
    for msg in heard:  # its own state and its neighbours' at its slot's time
        slot_time = msg.tick * dt + slot_of[msg.drone] * dt / 3
        assert all(st.t == pytest.approx(slot_time, abs=1e-9) for st in msg.states), (msg.drone, msg.tick)
    ticks = {c.tick for c in clocks if not c.done}
    assert len(ticks) > 20
    for c in clocks:
        assert c.t == pytest.approx(c.tick * dt + c.slot * dt / 3, abs=1e-9)
    assert all({c.slot for c in clocks if c.tick == k} == {0, 1, 2} for k in sorted(ticks)[1:-1])
    loop = load_run(out.run_dir).info["loop_latency"]
    assert loop["steps"] > 6 * 20 and "median_ms" in loop
