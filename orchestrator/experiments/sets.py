"""The paper's experiment sets: which cases and models each flies, and the paper's values to compare.

``swarm experiment density|scalability|compare`` (``orchestrator/experiments/cli.py``) flies a
set through ``runner.py``, aggregates and writes the report (``report.py``, ``figures.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

from swarm_common.scenario import Scenario, load_scenario

MODEL_LABELS: dict[str, str] = {
    "pf": "PF",
    "nmpc-centralized": "NMPC centralized",
    "nmpc-decentralized": "NMPC decentralized",
}
# Rough relative cost of one run, to start the slow ones first (shorter tail on the pool).
PAPER_LABELS = {"pf": "paper PF", "nmpc-centralized": "paper NMPC (centralized)"}
MODEL_COST = {"nmpc-centralized": 3, "nmpc-decentralized": 2, "pf": 1}

# Every metric of swarm_common.metrics.Summary, as flattened by orchestrator.experiments.sweep.summary_row:
# (key, column title, decimals).
METRICS: tuple[tuple[str, str, int], ...] = (
    ("T", "T (s)", 2),
    ("E_d", "E_d", 3),
    ("R_d", "R_d", 3),
    ("E_v", "E_v", 3),
    ("R_v", "R_v", 3),
    ("order", "Phi_order", 3),
    ("agent_safety", "Phi_agent_safety", 4),
    ("obs_safety", "Phi_obs_safety", 4),
    ("agent_collisions", "agent collisions", 1),
    ("obstacle_collisions", "obstacle collisions", 1),
    ("min_agent", "min agent distance (m)", 3),
    ("min_obs", "min obstacle clearance (m)", 3),
)
FLIGHT_METRICS = ("T", "E_d", "R_d", "E_v", "R_v", "order")
SAFETY_METRICS = ("agent_safety", "obs_safety", "agent_collisions", "obstacle_collisions",
                  "min_agent", "min_obs")

GROUP_AXES = {"density": "obstacle density (1/m²)", "d_ref": "d_ref (m)", "v_ref": "v_ref (m/s)",
              "compare": "scenario"}

# A paper value: (mean, std), a mean alone, or a qualitative statement.
PaperValue = tuple[float, float] | float | str

# The paper's numbers, keyed by (experiment set, case, model). The paper's NMPC is centralized
# ("We formulated a centralized version of the model", Methods), so it is filed under
# nmpc-centralized; the paper has no decentralized NMPC. Sources:
# - density: ../shared/reference/model-notes.md, "Paper results to reproduce (simulation,
#   mean +- std)" (T, E_v, Phi_order, collisions); Phi_obs_safety of PF from the preprint,
#   section 2.2.
# - compare: model-notes.md, same section, "Single comparison run (density 0.20)" (one run);
#   Phi_order, the safeties and the minimum obstacle distance of that run from preprint section 2.1.
# - scalability: the notes give none; preprint section 2.3 (NMPC only; the PF results are in
#   Supplementary Tables 6 and 7, which the preprint text does not contain).
PAPER_VALUES: dict[tuple[str, str, str], dict[str, PaperValue]] = {
    ("density", "forest-a", "pf"): {"T": (21.56, 0.81), "E_v": (0.08, 0.07), "order": (0.98, 0.03),
                                    "obs_safety": (1.0, 0.0), "agent_collisions": "none",
                                    "obstacle_collisions": "none"},
    ("density", "forest-b", "pf"): {"T": (25.35, 2.46), "E_v": (0.21, 0.11), "order": (0.92, 0.08),
                                    "obs_safety": (0.9998, 0.0006), "obstacle_collisions": "few hits"},
    ("density", "forest-c", "pf"): {"T": (27.48, 2.43), "E_v": (0.25, 0.11), "order": (0.81, 0.08),
                                    "obs_safety": (0.9999, 0.0002), "obstacle_collisions": "few hits"},
    ("density", "forest-a", "nmpc-centralized"): {"T": (20.47, 0.22), "E_v": (0.01, 0.01),
                                                  "order": (0.99, 0.01), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("density", "forest-b", "nmpc-centralized"): {"T": (20.54, 0.21), "E_v": (0.01, 0.01),
                                                  "order": (0.98, 0.02), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("density", "forest-c", "nmpc-centralized"): {"T": (20.72, 0.28), "E_v": (0.01, 0.01),
                                                  "order": (0.98, 0.02), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("compare", "forest-c", "pf"): {"T": 34.1, "E_d": 0.27, "R_d": 0.90, "E_v": 0.39, "R_v": 0.47,
                                    "order": (0.78, 0.17), "agent_safety": (1.0, 0.0), "obs_safety": (1.0, 0.0),
                                    "min_obs": 0.14},
    ("compare", "forest-c", "nmpc-centralized"): {"T": 21.5, "E_d": 0.11, "R_d": 0.56, "E_v": 0.03,
                                                  "R_v": 0.08, "order": (0.98, 0.02), "agent_safety": (1.0, 0.0),
                                                  "obs_safety": (1.0, 0.0), "min_obs": 0.03},
    ("scalability", "dref-0.5", "nmpc-centralized"): {"T": 20.0, "E_d": (0.05, 0.06), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "dref-1.0", "nmpc-centralized"): {"T": 21.0, "E_d": (0.01, 0.02), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "dref-1.5", "nmpc-centralized"): {"T": 21.2, "E_d": (0.02, 0.03), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-0.5", "nmpc-centralized"): {"R_d": (0.13, 0.11), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-1.0", "nmpc-centralized"): {"R_d": (0.19, 0.03), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-1.5", "nmpc-centralized"): {"R_d": (0.46, 0.05), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
}

PAPER_SOURCES = {
    "density": "The team's reference notes (`model-notes.md`, kept with the preprint outside this repository), *Paper results to reproduce* (T, E_v, Phi_order, "
               "collisions; 10 runs per case); PF Phi_obs_safety: preprint section 2.2.",
    "compare": "The team's reference notes (`model-notes.md`, kept with the preprint outside this repository), *Single comparison run (density 0.20)*: one run on "
               "forest C, not an average over seeds (T, E_d, R_d, E_v, R_v); Phi_order (mean ± std over time), "
               "the safeties and the minimum obstacle distance of that run: preprint section 2.1.",
    "scalability": "Preprint section 2.3 (NMPC only; the notes give none, and the paper's PF numbers are in "
                   "its Supplementary Tables 6 and 7, which the preprint text does not contain).",
}


@dataclass(frozen=True)
class ExperimentCase:
    """One world of an experiment: ``group`` names the swept quantity, ``value`` its value."""

    name: str
    scenario: Scenario
    group: str
    value: float | None = None


@dataclass(frozen=True)
class ExperimentSet:
    """What an experiment flies: cases x models, with the paper's values looked up by ``name``."""

    name: str
    title: str
    cases: tuple[ExperimentCase, ...]
    models: tuple[str, ...]

    def groups(self) -> dict[str, list[ExperimentCase]]:
        out: dict[str, list[ExperimentCase]] = {}
        for case in self.cases:
            out.setdefault(case.group, []).append(case)
        return out

    def paper(self, case: str, model: str) -> dict[str, PaperValue]:
        return PAPER_VALUES.get((self.name, case, model), {})


ALL_MODELS = ("pf", "nmpc-centralized", "nmpc-decentralized")
# ``swarm experiment swarm-size`` (orchestrator/experiments/swarm_size.py): its agent counts.
SWARM_SIZES = (5, 10, 20, 50)
# The paper ran its sweeps with PF and its (centralized) NMPC (section 2.3, Supplementary Fig. 2).
SCALABILITY_MODELS = ("pf", "nmpc-centralized")


def density_set(models: Sequence[str] = ALL_MODELS) -> ExperimentSet:
    """Paper section 2.2 / Fig. 3: forests A, B, C (0.06, 0.12, 0.20 cylinders per m²)."""
    cases = []
    for name in ("forest-a", "forest-b", "forest-c"):
        sc = load_scenario(name)
        cases.append(ExperimentCase(name, sc, "density", sc.obstacles.density))
    return ExperimentSet("density", "Obstacle density (paper section 2.2, Fig. 3)", tuple(cases), tuple(models))


def scalability_set(models: Sequence[str] = SCALABILITY_MODELS) -> ExperimentSet:
    """Paper section 2.3 / Fig. 4: d_ref in {0.5, 1.0, 1.5} m and v_ref in {0.5, 1.0, 1.5} m/s."""
    cases = []
    for value in ("0.5", "1.0", "1.5"):
        sc = load_scenario(f"dref-{value}")
        cases.append(ExperimentCase(sc.name, sc, "d_ref", sc.mission.d_ref))
    for value in ("0.5", "1.0", "1.5"):
        sc = load_scenario(f"vref-{value}")
        cases.append(ExperimentCase(sc.name, sc, "v_ref", sc.mission.v_ref))
    return ExperimentSet("scalability", "Scalability in d_ref and v_ref (paper section 2.3, Fig. 4)",
                         tuple(cases), tuple(models))


def compare_set(scenario: str = "forest-c", models: Sequence[str] = ALL_MODELS) -> ExperimentSet:
    """Paper section 2.1 / Fig. 2: PF vs NMPC (centralized and decentralized) on one scenario."""
    sc = load_scenario(scenario)
    return ExperimentSet("compare", f"PF vs NMPC on {sc.name} (paper section 2.1, Fig. 2)",
                         (ExperimentCase(sc.name, sc, "compare"),), tuple(models))


SETS: dict[str, Callable[..., ExperimentSet]] = {
    "density": density_set, "scalability": scalability_set, "compare": compare_set,
}
