"""The run record: one folder per run, readable by any tool (format in docs/run-record.md).

    runs/<id>/trajectory.npz   t (T,), pos (T,N,3), vel (T,N,3), acc_cmd (T,N,3); optional
                               solve_time (T,N) s, status (T,N) int, violation (T,N) m^2
    runs/<id>/scenario.toml    the resolved scenario (obstacles and start written out)
    runs/<id>/metrics.json     the metric summary (swarm_common.metrics.Summary)
    runs/<id>/run.json         controller, mode, seed, versions, timing stats, events
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import threading
import time
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from swarm_common.metrics import MetricParams, Summary, summarize
from swarm_common.scenario import Scenario, scenario_of_record
from swarm_common.wire import drone_ids

REQUIRED_ARRAYS = ("t", "pos", "vel", "acc_cmd")


@dataclass
class Trajectory:
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc_cmd: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def validate(self, where: str = "trajectory") -> None:
        steps = len(self.t)
        for name in ("pos", "vel", "acc_cmd"):
            arr = getattr(self, name)
            if arr.ndim != 3 or arr.shape[0] != steps or arr.shape[2] != 3:
                raise ValueError(f"{where}: {name} has shape {arr.shape}, expected ({steps}, N, 3)")


@lru_cache(maxsize=1)
def code_revision() -> str | None:
    """The git commit this code runs from (12 hex digits, ``+dirty`` when tracked files differ from
    it), or None outside a git checkout or without git. Once per process (a run's record is
    rewritten as it goes)."""
    top = Path(__file__).resolve().parent.parent
    if not (top / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(top), "rev-parse", "--short=12", "HEAD"],
                              capture_output=True, text=True, timeout=10)
        changed = subprocess.run(["git", "-C", str(top), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0 or changed.returncode != 0:
        return None
    return head.stdout.strip() + ("+dirty" if changed.stdout.strip() else "")


def versions() -> dict[str, str]:
    """What ran: Python, the packages, and the code's git commit (``code``, where there is one)."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("predictive-swarm", "numpy", "casadi", "eclipse-zenoh", "cflib", "rerun-sdk"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    code = code_revision()
    if code:
        out["code"] = code
    return out


def new_run_dir(root: Path | str, scenario: str, controller: str, mode: str, seed: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{scenario}-{controller}-{mode}-s{seed}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    path.mkdir(parents=True)
    return path


def _replace(path: Path, write) -> None:
    """Write through a temporary file, flushed to the disk, and rename it over ``path``: a reader,
    a kill or a power cut never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}-{threading.get_ident()}")  # one per writer
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_trajectory(run_dir: Path, traj: Trajectory, compressed: bool = True) -> None:
    """``trajectory.npz``, replaced whole (runs on the bus rewrite it every second while they fly, then
    ``compressed=False``: 50 drones over 27 s take 4 ms so, 50 ms compressed, in a process that records
    the flight as it goes; the final record is compressed). ``np.load`` reads either."""
    traj.validate()

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compressed else np.savez)(fh, t=traj.t, pos=traj.pos, vel=traj.vel,
                                                              acc_cmd=traj.acc_cmd, **traj.extra)

    _replace(run_dir / "trajectory.npz", save)


def write_info(run_dir: Path, info: dict[str, Any]) -> None:
    """``run.json``, replaced whole, with the versions of what ran."""
    text = to_json({"versions": versions(), **info})
    _replace(run_dir / "run.json", lambda tmp: tmp.write_text(text))


def write_run(
    run_dir: Path, scenario: Scenario, obstacles: np.ndarray, traj: Trajectory, info: dict[str, Any]
) -> Summary:
    """Write all four files of a run record and return its metric summary; ``RecordNotWritten``
    (with the summary) when the folder cannot take them (a full disk, no permission)."""
    summary = summarize(traj.t, traj.pos, traj.vel, obstacles, MetricParams.from_scenario(scenario),
                        lost=info.get("lost_drones", ()), drones=drone_ids(scenario.swarm.n_agents),
                        acc=traj.acc_cmd, dt=scenario.mission.dt)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_trajectory(run_dir, traj)
        (run_dir / "scenario.toml").write_text(scenario.to_toml())
        _replace(run_dir / "metrics.json", lambda tmp: tmp.write_text(to_json(summary.to_dict())))
        write_info(run_dir, info)
    except OSError as exc:
        raise RecordNotWritten(run_dir, exc, summary) from None
    return summary


class RecordNotWritten(OSError):
    """The run flew, but its record could not be written; ``summary`` holds its metrics."""

    def __init__(self, run_dir: Path, cause: OSError, summary: Summary) -> None:
        super().__init__(f"cannot write the run record in {run_dir}: {cause.strerror or cause} "
                         "(the metrics above are the flight's, from memory)")
        self.run_dir, self.summary = run_dir, summary


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def json_safe(value: Any) -> Any:
    """``value`` with numpy turned into Python and every non-finite float into None (JSON null)."""
    if isinstance(value, (np.generic, np.ndarray)):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def to_json(value: Any) -> str:
    """Strict JSON of a run record's file: null where a value is undefined (a T never reached), never NaN."""
    return json.dumps(json_safe(value), indent=2, allow_nan=False, default=json_default)


@dataclass
class RunRecord:
    path: Path
    scenario: Scenario
    obstacles: np.ndarray
    trajectory: Trajectory
    info: dict[str, Any]


def load_run(run_dir: Path | str) -> RunRecord:
    """Read a run record; errors name the file and what is missing."""
    run_dir = Path(run_dir)
    npz_path, toml_path = run_dir / "trajectory.npz", run_dir / "scenario.toml"
    for path in (npz_path, toml_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing; is {run_dir} a run record?")
    try:
        with np.load(npz_path) as data:
            missing = [name for name in REQUIRED_ARRAYS if name not in data]
            if missing:
                raise ValueError(f"{npz_path}: missing array(s) {', '.join(missing)}")
            arrays = {name: data[name] for name in data.files}
    except (OSError, EOFError, zipfile.BadZipFile, ValueError) as exc:
        if str(npz_path) in str(exc):
            raise
        raise ValueError(f"{npz_path}: not a readable trajectory file (truncated or corrupt: "
                         f"{type(exc).__name__})") from None
    traj = Trajectory(**{k: arrays.pop(k) for k in REQUIRED_ARRAYS}, extra=arrays)
    traj.validate(str(npz_path))
    scenario = scenario_of_record(toml_path.read_text(), str(toml_path))
    obstacles = np.array(scenario.obstacles.list, dtype=float).reshape(-1, 3)
    info_path = run_dir / "run.json"
    try:
        info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{info_path}: not valid JSON ({exc})") from None
    return RunRecord(run_dir, scenario, obstacles, traj, info)


def recompute_metrics(run_dir: Path | str) -> Summary:
    """Metrics of a recorded run from its files alone."""
    rec = load_run(run_dir)
    t = rec.trajectory
    return summarize(t.t, t.pos, t.vel, rec.obstacles, MetricParams.from_scenario(rec.scenario),
                     lost=rec.info.get("lost_drones", ()), drones=drone_ids(rec.scenario.swarm.n_agents),
                     acc=t.acc_cmd, dt=rec.scenario.mission.dt)
