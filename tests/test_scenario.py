from pathlib import Path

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
    assert load_scenario("arena").d_obs == 0.65
    assert load_scenario("forest-c").d_obs == pytest.approx(0.45)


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
