"""Where compiled artefacts live between runs: ``$SWARM_CACHE_DIR``, default ``~/.cache/predictive-swarm``
(NMPC solvers under ``solvers/``, crazyflow's compiled XLA steps under ``jax/``)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    return Path(os.environ.get("SWARM_CACHE_DIR") or Path.home() / ".cache" / "predictive-swarm")
