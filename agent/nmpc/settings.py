"""What every NMPC solver takes and gives back: its settings, and one solve's result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm_common.scenario import SOLVERS


@dataclass(frozen=True)
class SolverSettings:
    """Which NLP solver, and when it stops: iteration cap and convergence tolerance (fatrop, ipopt),
    SQP steps per call (rti)."""

    kind: str = "fatrop"
    max_iter: int = 50
    tol: float = 1e-4
    sqp_steps: int = 1

    def __post_init__(self) -> None:
        if self.kind not in SOLVERS:
            raise ValueError(f"unknown solver {self.kind!r}; choose one of {', '.join(SOLVERS)}")

    def compiled_fields(self) -> tuple[str, ...]:
        """The settings built into a compiled solver: the others change nothing in it."""
        return ("kind",) if self.kind == "rti" else ("kind", "max_iter", "tol")

    def with_kind(self, kind: str) -> "SolverSettings":
        return SolverSettings(kind, self.max_iter, self.tol, self.sqp_steps)


@dataclass
class SolveResult:
    w: np.ndarray
    success: bool
    iterations: int
    solve_time: float
    status: str
