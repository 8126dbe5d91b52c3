import pytest

from swarm_common.scenario import load_scenario
from orchestrator.experiments.tune_pf import tune_pf

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them


def test_tune_pf_writes_a_loadable_overlay_and_resumes(tmp_path, capsys):
    sc = load_scenario("forest-a").with_overrides(mission={"duration": 8.0})
    state, out = tmp_path / "state.pkl", tmp_path / "pf.toml"
    params, best = tune_pf(sc, generations=1, population=4, seeds=1, state_path=state, output=out, workers=1)
    assert state.is_file() and out.is_file()
    tuned = load_scenario("forest-a", [out])
    assert tuned.pf.p_rep == params.p_rep
    _, best_again = tune_pf(sc, generations=2, population=4, seeds=1, state_path=state, output=out, workers=1)
    assert "resuming" in capsys.readouterr().err
    assert best_again >= best
