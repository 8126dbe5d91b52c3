import numpy as np
import pytest

from swarm_common.scenario import load_scenario, scenario_from_toml
from swarm_common.schema import ConfigError
from swarm_common.world import make_world


@pytest.mark.parametrize("name, density", [("forest-a", 0.06), ("forest-b", 0.12), ("forest-c", 0.20)])
def test_density_spacing_and_reproducibility(name, density):
    sc = load_scenario(name)
    world = make_world(sc, seed=7)
    area = sc.region.length * sc.region.width
    assert abs(len(world.obstacles) / area - density) <= 0.5 / area
    centres = world.obstacles[:, :2]
    gaps = np.hypot(*(centres[:, None] - centres[None]).transpose(2, 0, 1)) - 2 * sc.obstacles.radius
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() >= sc.obstacles.min_gap - 1e-12
    assert (centres[:, 0] >= sc.obstacle_field_x[0]).all() and (centres[:, 0] <= sc.region.x_max).all()
    again = make_world(sc, seed=7)
    np.testing.assert_array_equal(world.obstacles, again.obstacles)
    np.testing.assert_array_equal(world.start, again.start)
    other = make_world(sc, seed=8)
    assert not np.array_equal(world.obstacles, other.obstacles)


def test_start_positions_are_in_box_and_separated():
    sc = load_scenario("forest-c")
    world = make_world(sc, seed=3)
    centre, half = np.array(sc.start_center), np.array(sc.start.size) / 2
    assert np.all(np.abs(world.start - centre) <= half)
    d = np.linalg.norm(world.start[:, None] - world.start[None], axis=-1) + np.eye(len(world.start)) * 9
    assert d.min() >= sc.start.min_separation


def test_resolved_scenario_reproduces_the_world():
    world = make_world(load_scenario("forest-b"), seed=11)
    resolved = scenario_from_toml(world.resolved_scenario().to_toml())
    again = make_world(resolved)
    np.testing.assert_allclose(again.obstacles, world.obstacles)
    np.testing.assert_allclose(again.start, world.start)
    assert again.seed == 11


def test_impossible_density_is_a_clear_error():
    with pytest.raises(ConfigError, match="lower the density or min_gap"):
        scenario_from_toml("[obstacles]\ndensity = 1.5\nmin_gap = 1.0\n")
