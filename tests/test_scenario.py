from pathlib import Path

import numpy as np
import pytest

from swarm_common.scenario import list_scenarios, load_scenario, scenario_from_toml
from swarm_common.schema import ConfigError

GOOD = Path(__file__).resolve().parent.parent / "scenarios" / "forest-a.toml"


def test_every_shipped_scenario_loads():
    names = list_scenarios()
    for required in ("forest-a", "forest-b", "forest-c", "dref-0.5", "dref-1.5", "vref-1.5", "arena"):
        assert required in names
    densities = {n: load_scenario(n).obstacles.density for n in ("forest-a", "forest-b", "forest-c")}
    assert densities == {"forest-a": 0.06, "forest-b": 0.12, "forest-c": 0.20}
    arena, forest = load_scenario("arena"), load_scenario("forest-c")
    assert arena.obstacles.radius + arena.obstacle_clearance == pytest.approx(0.65)  # the paper's arena
    assert forest.obstacles.radius + forest.obstacle_clearance == pytest.approx(0.35 + 0.1 + 0.05)
    assert forest.d_agent == pytest.approx(0.25) and arena.d_agent == pytest.approx(0.25)


def write_variant(tmp_path, old: str, new: str) -> Path:
    text = GOOD.read_text()
    assert "\n" + old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("\n" + old, "\n" + new, 1))
    return path


@pytest.mark.parametrize(
    "old, new, expected",
    [
        ("v_ref = 0.5", "v_ref = -1.0", r"mission\.v_ref = -1\.0: out of range, allowed \(0, 20\]"),
        ("density = 0.06", "density = 5.0", r"obstacles\.density = 5\.0: out of range, allowed \[0, 2\]"),
        ("n_agents = 5", "n_agents = 2.5", r"swarm\.n_agents = 2\.5: expected a whole number"),
        ("dt = 0.1", 'dt = "fast"', r"mission\.dt = 'fast': expected a number"),
        ('kind = "generated"', 'kind = "random"', r"obstacles\.kind = 'random': must be one of generated"),
        ("u_ref = [1.0, 0.0, 0.0]", "u_ref = [1.0, 0.0]", r"mission\.u_ref: expected 3 values, got 2"),
        ("u_ref = [1.0, 0.0, 0.0]", "u_ref = [0.0, 0.0, 0.0]", r"mission\.u_ref .*non-zero"),
        ("z_max = 3.0", "z_max = 0.1", r"region\.z_max = 0\.1: must be above z_min"),
        ("d_ref = 0.8", "d_ref = 0.8\nspeed = 3", r"mission: unknown key\(s\) speed"),
        ("[limits]", "[limits]\na_max = nan", r"not valid TOML|must be finite"),
    ],
)
def test_invalid_fields_name_file_field_and_rule(tmp_path, old, new, expected):
    path = write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError, match=expected) as info:
        load_scenario(path)
    assert str(path) in str(info.value)


def test_control_horizon_longer_than_horizon_is_rejected():
    with pytest.raises(ConfigError, match=r"control_horizon = 30: must be <= horizon = 20"):
        scenario_from_toml("[nmpc]\nhorizon = 20\ncontrol_horizon = 30\n")


def test_explicit_lists_are_checked():
    with pytest.raises(ConfigError, match=r"obstacles\.list\[1\] = \[1\.0, 2\.0\]"):
        scenario_from_toml('[obstacles]\nkind = "explicit"\nlist = [[1.0, 2.0, 0.3], [1.0, 2.0]]\n')
    with pytest.raises(ConfigError, match=r"start\.positions: 1 positions for swarm\.n_agents = 5"):
        scenario_from_toml('[start]\nkind = "explicit"\npositions = [[0.0, 0.0, 1.0]]\n')


def test_unknown_scenario_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario 'forest-z'; known: arena"):
        load_scenario("forest-z")
    bad = tmp_path / "broken.toml"
    bad.write_text("[mission\nd_ref = 1")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        load_scenario(bad)


def test_overlay_merges_onto_scenario(tmp_path):
    overlay = tmp_path / "fast.toml"
    overlay.write_text("[mission]\nv_ref = 1.0\n[pf]\np_rep = 0.5\n")
    sc = load_scenario("forest-a", [overlay])
    assert sc.mission.v_ref == 1.0 and sc.pf.p_rep == 0.5 and sc.mission.d_ref == 0.8


ARENA = Path(__file__).resolve().parent.parent / "scenarios" / "arena.toml"


@pytest.mark.parametrize(
    "old, new, expected",
    [
        ("[1.5, 1.4, 0.30],", "[1.5, 9.4, 0.30],", r"obstacles\.list\[0\] = \[1\.5, 9\.4, 0\.3\]: its axis lies outside the region"),
        ("[-0.8, 1.6, 1.0],", "[-0.8, 1.6, 5.0],", r"start\.positions\[0\] = \[-0\.8, 1\.6, 5\]: z outside the region's band"),
        ("[-0.8, 1.6, 1.0],", "[-0.8, -1.0, 1.0],", r"start\.positions\[0\] = \[-0\.8, -1, 1\]: y outside"),
        ("[-0.8, 1.6, 1.0],", "[1.5, 1.5, 1.0],", r"start\.positions\[0\] = \[1\.5, 1\.5, 1\]: 0\.100 m from the axis of "
                                                  r"cylinder 0 .*inside its keep-out distance 0\.650 m"),
        ("[-0.8, 2.4, 1.0],", "[-0.8, 1.6, 1.0],", r"start\.positions\[1\] = \[-0\.8, 1\.6, 1\]: 0\.000 m from "
                                                   r"start\.positions\[0\].*closer than d_agent = 0\.25"),
        ("[-0.8, 1.6, 1.0],", "[6.0, 1.6, 1.0],", r"start\.positions\[0\] = \[6, 1\.6, 1\]: already at or beyond the arrival"),
        ("duration = 40.0", "duration = 40.0\n[nmpc]\ntime_budget = 0.12",
         r"nmpc\.time_budget = 0\.12: must be at most mission\.dt = 0\.1"),
        ("obstacle_margin = 0.25", "d_agent = 0.15", r"safety\.d_agent = 0\.15: must be at least 2 swarm\.drone_radius"),
        ("obstacle_margin = 0.25", "d_obs = 0.65", r"safety\.d_obs: replaced by safety\.obstacle_margin"),
    ],
)
def test_geometry_that_cannot_fly_is_refused_naming_file_field_and_rule(tmp_path, old, new, expected):
    text = ARENA.read_text()
    assert old in text
    path = tmp_path / "arena-bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=expected) as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    assert "np.float64" not in str(info.value)


def test_start_box_outside_the_band_and_a_crowded_box_are_refused():
    with pytest.raises(ConfigError, match=r"start: the box spans z 9\.5 to 10\.5 m, outside region z_min"):
        scenario_from_toml("[start]\ncenter = [-0.5, 5.0, 10.0]\n")
    with pytest.raises(ConfigError, match=r"cannot place 200 drones 0\.3 m apart .* in a start box of size "
                                          r"\[1\.0, 1\.0, 1\.0\]") as info:
        scenario_from_toml("[swarm]\nn_agents = 200\n", origin="crowd.toml")
    assert "crowd.toml" in str(info.value) and "np.float64" not in str(info.value)


def test_a_generated_start_box_in_the_forest_keeps_clear_of_every_cylinder():
    from swarm_common.world import make_world

    sc = scenario_from_toml("[start]\ncenter = [5.0, 5.0, 1.5]\nsize = [3.0, 3.0, 1.0]\n"
                            "[obstacles]\ndensity = 0.2\nx_min = 0.0\n")
    world = make_world(sc, seed=4)
    axis = np.hypot(world.start[:, None, 0] - world.obstacles[None, :, 0],
                    world.start[:, None, 1] - world.obstacles[None, :, 1])
    assert (axis >= world.obstacles[:, 2] + sc.obstacle_clearance).all()
    assert ((np.abs(world.start[:, :2] - 5.0) <= 1.5).all())  # still in the box


def test_an_offset_region_places_the_forest_start_and_arrival_in_its_frame():
    from swarm_common.world import make_world

    sc = scenario_from_toml("[region]\nx_min = -12.0\ny_min = -3.0\nlength = 8.0\nwidth = 6.0\n"
                            "[obstacles]\ndensity = 0.1\n")
    world = make_world(sc, seed=2)
    assert sc.arrival == -4.0 and sc.obstacle_field_x == (-11.0, -4.0)
    assert (world.obstacles[:, 0] >= -11.0).all() and (world.obstacles[:, 0] <= -4.0).all()
    assert (world.obstacles[:, 1] >= -3.0).all() and (world.obstacles[:, 1] <= 3.0).all()
    assert np.allclose(sc.start_center, (-12.5, 0.0, 1.65))
    assert (np.abs(world.start[:, 1]) <= 0.5).all() and (world.start[:, 0] <= -12.0).all()


def test_an_obstacle_field_outside_the_region_is_refused_whatever_the_seed():
    with pytest.raises(ConfigError, match=r"obstacles: the field x_min = -0\.5 to x_max = 10 .* must be a non-empty "
                                          r"part of the region's x 0 to 10"):
        scenario_from_toml("[obstacles]\nx_min = -0.5\n")
    with pytest.raises(ConfigError, match=r"x_max = 12"):
        scenario_from_toml("[obstacles]\nx_max = 12.0\n")


def test_a_short_region_without_generated_cylinders_loads():
    sc = scenario_from_toml('[region]\nlength = 0.8\n[obstacles]\nkind = "none"\n[start]\nsize = [0.5, 0.5, 0.5]\n'
                            "min_separation = 0.25\n[swarm]\nn_agents = 3\n")
    assert sc.arrival == 0.8


def test_with_agents_keeps_a_ranged_swarms_density_and_leaves_others_box_alone():
    swarm = load_scenario("swarm-50")  # a 1.5 m range: ten drones in its box would not hear each other
    ten = swarm.with_agents(10)
    assert ten.swarm.n_agents == 10 and ten.swarm.comm_radius == swarm.swarm.comm_radius
    assert ten.start.size[1] == pytest.approx(swarm.start.size[1] / 5) and ten.start.size[0] == swarm.start.size[0]
    forest = load_scenario("forest-c")  # no range: the box is the scenario's
    assert forest.with_agents(8).start.size == forest.start.size and forest.with_agents(8).swarm.n_agents == 8


def test_slots_of_the_period_need_a_range_and_the_plain_plant_in_real_time_only():
    """mission.phases: a slot's agents step on their Nearby messages (a range), and the simulator moves
    the plant slot by slot (the double integrator without latency or lag). Lockstep steps every drone
    at once whatever phases says: nothing refused there."""
    base = load_scenario("swarm-50")
    assert base.mission.phases == 5 and base.slots_refused(realtime=True) is None
    assert load_scenario("forest-b").mission.phases == 1  # (every drone at once)
    no_range = base.with_overrides(swarm={"comm_radius": None})
    assert "needs swarm.comm_radius" in no_range.slots_refused(realtime=True)
    for realism in ({"latency_steps": 1}, {"acc_lag_tau": 0.05}, {"plant": "crazyflow"}):
        other = base.with_overrides(realism=realism)
        assert "slot by slot only as the double integrator" in other.slots_refused(realtime=True)
        assert "phases = 1" in other.slots_refused(realtime=True)  # (what to do about it)
        assert other.slots_refused(realtime=False) is None
        assert other.with_overrides(mission={"phases": 1}).slots_refused(realtime=True) is None
    assert no_range.slots_refused(realtime=False) is None
    # A neighbour in an earlier slot has planned up to dt (2 - 1/P) before a step: 0.18 s with 5 slots.
    assert "over nmpc.plan_timeout = 0.1 s" in base.with_overrides(nmpc={"plan_timeout": 0.1}).slots_refused(True)
    assert base.with_overrides(nmpc={"plan_timeout": 0.18}).slots_refused(realtime=True) is None
    for bad in (0, 21, 2.5):
        with pytest.raises(ConfigError, match="mission.phases"):
            base.with_overrides(mission={"phases": bad})


def test_a_range_whose_neighbours_plans_cannot_fit_one_nearby_message_is_refused():
    """With swarm.comm_radius every agent hears one Nearby message per step (docs/wire.md): its K
    nearest plans and the states in range must fit the 64 KiB every receiver takes."""
    base = load_scenario("swarm-50")
    assert base.with_overrides(swarm={"neighbours": 50}).swarm.neighbours == 50  # 50 plans of 21 states: fit
    with pytest.raises(ConfigError, match=r"swarm.neighbours = 50 plans of nmpc.horizon = 60 steps .* over the 65536"):
        base.with_overrides(swarm={"neighbours": 50}, nmpc={"horizon": 60})
    assert base.with_overrides(swarm={"neighbours": 50, "comm_radius": None}, nmpc={"horizon": 60})  # no range
    # 5 drones: at most 4 plans, whatever K says (4 of 200 steps fit)
    assert base.with_overrides(swarm={"n_agents": 5, "neighbours": 10}, nmpc={"horizon": 200}, start={"size": [3, 3, 1]})
