"""The paper's eight swarm metrics (Supplementary Table 1; definitions in docs/scenarios.md, "Metrics").

Everything here is computed from a trajectory alone (times, positions, velocities, cylinders),
so a simulated run and a real flight are scored the same way.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from swarm_common.geometry import axis_distances, nearest_neighbours, pairwise_distances

SERIES = ("E_d", "R_d", "E_v", "R_v", "order", "agent_safety", "obs_safety")


@dataclass(frozen=True)
class MetricParams:
    d_ref: float
    v_ref: float
    u_ref: tuple[float, float, float]
    arrival: float
    neighbours: int
    drone_radius: float
    transient: float

    @classmethod
    def from_scenario(cls, scenario) -> "MetricParams":
        return cls(
            d_ref=scenario.mission.d_ref,
            v_ref=scenario.mission.v_ref,
            u_ref=scenario.mission.direction,
            arrival=scenario.arrival,
            neighbours=scenario.swarm.neighbours,
            drone_radius=scenario.swarm.drone_radius,
            transient=scenario.mission.transient,
        )


@dataclass(frozen=True)
class Series:
    """Per-time-step values (arrays of shape (T,)) behind the summary and the paper's Fig. 2."""

    t: np.ndarray
    E_d: np.ndarray
    R_d: np.ndarray
    E_v: np.ndarray
    R_v: np.ndarray
    order: np.ndarray
    agent_safety: np.ndarray
    obs_safety: np.ndarray
    dist_mean: np.ndarray
    dist_min: np.ndarray
    dist_max: np.ndarray
    speed_mean: np.ndarray
    speed_min: np.ndarray
    speed_max: np.ndarray
    obstacle_clearance: np.ndarray


@dataclass(frozen=True)
class Summary:
    """Mean and std over the run (after the transient) of every metric, plus mission facts."""

    T: float
    completed: bool
    mean: dict[str, float]
    std: dict[str, float]
    agent_collisions: int
    obstacle_collisions: int
    min_agent_distance: float
    min_obstacle_clearance: float
    samples: int
    lost: list[str] = field(default_factory=list)  # drones that lost their controller: not in T nor the flock metrics
    # Plan vs flown (``tracking_errors``), m, over every drone and control period: the plant's
    # departure from the NMPC's model (0 for the model itself); NaN without the accelerations.
    tracking_median: float = float("nan")
    tracking_p99: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Summary":
        """From ``to_dict`` or a metrics.json, where undefined values are null: NaN again here."""
        def number(value):
            return float("nan") if value is None else value

        return cls(**{**data, "T": number(data["T"]),
                      "mean": {k: number(v) for k, v in data["mean"].items()},
                      "std": {k: number(v) for k, v in data["std"].items()},
                      "min_agent_distance": number(data["min_agent_distance"]),
                      "min_obstacle_clearance": number(data["min_obstacle_clearance"]),
                      "tracking_median": number(data.get("tracking_median")),
                      "tracking_p99": number(data.get("tracking_p99"))})


def tracking_errors(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt: float) -> np.ndarray:
    """How far each drone is, one control period on, from where the NMPC's model (the double
    integrator) put it under the acceleration it was sent: plan vs flown, a flat array. Only
    over rows one period apart whose drone was flown by its controller (a non-zero command: not
    taking off, braking, hovering or landing, which the record holds as zeros)."""
    if len(t) < 2:
        return np.zeros(0)
    predicted = pos[:-1] + vel[:-1] * dt + 0.5 * acc[:-1] * dt * dt
    errors = np.linalg.norm(pos[1:] - predicted, axis=-1)
    consecutive = np.isclose(np.diff(t), dt, rtol=0.0, atol=1e-6)[:, None]
    commanded = np.any(acc[:-1] != 0.0, axis=-1)
    return errors[consecutive & commanded]


def mission_time(t: np.ndarray, pos: np.ndarray, params: MetricParams) -> float:
    """First time at which every agent has crossed the arrival plane (NaN if never)."""
    progress = pos @ np.asarray(params.u_ref)
    crossed = (progress >= params.arrival).any(axis=0) if len(t) else np.array([False])
    if not crossed.all():
        return float("nan")
    first = np.argmax(progress >= params.arrival, axis=0)
    return float(t[first.max()])


def _episodes(contact: np.ndarray) -> int:
    """Number of contact episodes (rising edges over time) in a boolean (T, ...) array."""
    if contact.size == 0:
        return 0
    starts = contact[0].sum() + np.logical_and(contact[1:], ~contact[:-1]).sum()
    return int(starts)


def series(
    t: np.ndarray, pos: np.ndarray, vel: np.ndarray, obstacles: np.ndarray, params: MetricParams
) -> Series:
    """Compute every per-step metric for a trajectory (T,), (T, N, 3), (T, N, 3), cylinders (M, 3)."""
    return _scan(t, pos, vel, obstacles, params)[0]


def _scan(
    t: np.ndarray, pos: np.ndarray, vel: np.ndarray, obstacles: np.ndarray, params: MetricParams
) -> tuple[Series, np.ndarray, np.ndarray, float]:
    """One pass over the trajectory: the series, agent and obstacle contact flags, min distance."""
    steps, n = pos.shape[:2]
    m = len(obstacles)
    out = {name: np.empty(steps) for name in Series.__dataclass_fields__ if name != "t"}
    pairs = n * (n - 1) / 2
    upper = np.triu_indices(n, 1)
    agent_contact = np.zeros((steps, len(upper[0])), dtype=bool)
    obstacle_contact = np.zeros((steps, n, m), dtype=bool)
    min_agent = np.inf
    for k in range(steps):
        dist = pairwise_distances(pos[k])
        if n > 1:
            agent_contact[k] = dist[upper] < 2 * params.drone_radius
            min_agent = min(min_agent, float(dist[upper].min()))
        speed = np.linalg.norm(vel[k], axis=1)
        if n > 1:
            nbr = nearest_neighbours(dist, params.neighbours)
            d_nbr = np.take_along_axis(dist, nbr, axis=1)
            unit = vel[k] / np.maximum(speed, 1e-9)[:, None]
            cos = np.einsum("ik,ijk->ij", unit, unit[nbr])
            out["E_d"][k] = np.mean(np.abs(d_nbr - params.d_ref)) / params.d_ref
            out["R_d"][k] = (d_nbr.max() - d_nbr.min()) / params.d_ref
            out["order"][k] = cos.mean()
            out["agent_safety"][k] = 1 - np.count_nonzero(agent_contact[k]) / pairs
            out["dist_mean"][k] = d_nbr.mean()
            out["dist_min"][k] = d_nbr.min()
            out["dist_max"][k] = d_nbr.max()
        else:
            for name in ("E_d", "R_d", "dist_mean", "dist_min", "dist_max"):
                out[name][k] = np.nan
            out["order"][k] = 1.0
            out["agent_safety"][k] = 1.0
        out["E_v"][k] = np.mean(np.abs(speed - params.v_ref)) / params.v_ref
        out["R_v"][k] = (speed.max() - speed.min()) / params.v_ref
        out["speed_mean"][k], out["speed_min"][k], out["speed_max"][k] = speed.mean(), speed.min(), speed.max()
        if m:
            axis = axis_distances(pos[k], obstacles)
            obstacle_contact[k] = axis < obstacles[:, 2] + params.drone_radius  # the body touches the surface
            out["obs_safety"][k] = 1 - np.count_nonzero(obstacle_contact[k]) / (n * m)
            out["obstacle_clearance"][k] = (axis - obstacles[:, 2]).min()
        else:
            out["obs_safety"][k] = 1.0
            out["obstacle_clearance"][k] = np.inf
    return Series(t=t, **out), agent_contact, obstacle_contact, min_agent


SAFETY_SERIES = ("agent_safety", "obs_safety")  # over every drone, lost ones too: they are still in the way


def summarize(
    t: np.ndarray, pos: np.ndarray, vel: np.ndarray, obstacles: np.ndarray, params: MetricParams,
    lost: Sequence[str] = (), drones: Sequence[str] = (), acc: np.ndarray | None = None, dt: float | None = None,
) -> Summary:
    """Mission time, collisions, and mean/std of each metric over [transient, T].

    ``lost`` (names among ``drones``, the trajectory's order) lost their controller during the run:
    T and the flock metrics are over the others; collisions and safety over every drone. With the
    commanded accelerations ``acc`` and the control period ``dt``: the tracking error too, over
    the drones still controlled."""
    s, agent_contact, obstacle_contact, min_agent = _scan(t, pos, vel, obstacles, params)
    lost = [d for d in drones if d in set(lost)]
    flock = s
    if lost:
        keep = [i for i, d in enumerate(drones) if d not in lost]
        if not keep:
            return _summary_without_flock(s, agent_contact, obstacle_contact, min_agent, lost, params.transient)
        pos, vel = pos[:, keep], vel[:, keep]
        flock = _scan(t, pos, vel, obstacles, params)[0]
    tracking = (float("nan"),) * 2
    if acc is not None and dt is not None and len(t) > 1:  # (pos and vel hold the controlled drones now)
        controlled = [i for i, d in enumerate(drones) if d not in lost] if lost else slice(None)
        errors = tracking_errors(t, pos, vel, np.asarray(acc)[:, controlled], dt)
        if len(errors):
            tracking = (float(np.median(errors)), float(np.percentile(errors, 99)))
    T = mission_time(t, pos, params)
    end = T if np.isfinite(T) else t[-1]
    window = (t >= params.transient) & (t <= end)
    if not window.any():
        window = np.ones_like(t, dtype=bool)
    chosen = {name: getattr(s if name in SAFETY_SERIES else flock, name)[window] for name in SERIES}
    mean, std = _mean_std(chosen)
    return Summary(
        T=T,
        completed=bool(np.isfinite(T)),
        mean=mean,
        std=std,
        agent_collisions=_episodes(agent_contact),
        obstacle_collisions=_episodes(obstacle_contact),
        min_agent_distance=min_agent,
        min_obstacle_clearance=float(np.min(s.obstacle_clearance)),
        samples=int(window.sum()),
        lost=lost,
        tracking_median=tracking[0],
        tracking_p99=tracking[1],
    )


def _mean_std(values: dict[str, np.ndarray]) -> tuple[dict[str, float], dict[str, float]]:
    """Mean and std of each series, ignoring NaN (a series that is all NaN, e.g. E_d of one drone: NaN)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return ({name: float(np.nanmean(v)) for name, v in values.items()},
                {name: float(np.nanstd(v)) for name, v in values.items()})


def _summary_without_flock(s: Series, agent_contact: np.ndarray, obstacle_contact: np.ndarray, min_agent: float,
                           lost: list[str], transient: float) -> Summary:
    """Every drone lost its controller: no mission time, no flock; the safety record still holds."""
    nan = float("nan")
    window = s.t >= transient if (s.t >= transient).any() else np.ones_like(s.t, dtype=bool)
    mean, std = _mean_std({name: getattr(s, name)[window] for name in SAFETY_SERIES})
    return Summary(T=nan, completed=False, mean={name: mean.get(name, nan) for name in SERIES},
                   std={name: std.get(name, nan) for name in SERIES},
                   agent_collisions=_episodes(agent_contact), obstacle_collisions=_episodes(obstacle_contact),
                   min_agent_distance=min_agent, min_obstacle_clearance=float(np.min(s.obstacle_clearance)),
                   samples=int(window.sum()), lost=lost)


SERIES_MEANING = {  # format_summary's words for each series (the paper's Fig. 2; model-notes' definitions)
    "E_d": "spacing error: mean |d - d_ref| / d_ref to the nearest neighbours",
    "R_d": "spacing spread: (max - min) of those distances / d_ref",
    "E_v": "speed error: mean |v - v_ref| / v_ref",
    "R_v": "speed spread: (max - min) speed / v_ref",
    "order": "alignment: mean cosine between neighbours' headings (1: all parallel)",
    "agent_safety": "share of drone pairs not in contact",
    "obs_safety": "share of drone-cylinder pairs not in contact",
}


def format_summary(summary: Summary, title: str = "") -> str:
    """A plain-text table of one run's metrics."""
    lines = [title] if title else []
    status = ("completed: every drone crossed the arrival plane" if summary.completed
              else "NOT completed (the time cap, or the run ended early)")
    if summary.lost:
        status += f"; over the drones still controlled, lost: {', '.join(summary.lost)}"
    lines.append(f"  T                {summary.T:8.2f} s   ({status})")
    lines.append("  over time, from the transient (scenario mission.transient) to T: mean +- std")
    for name in SERIES:
        lines.append(f"  {name:<16} {summary.mean[name]:8.3f} +- {summary.std[name]:.3f}   {SERIES_MEANING[name]}")
    lines.append(f"  collisions       agent-agent {summary.agent_collisions}, "
                 f"agent-obstacle {summary.obstacle_collisions}")
    lines.append(f"  min distance     agents {summary.min_agent_distance:.3f} m (centre to centre: bodies touch below "
                 f"2 drone radii), obstacle surface {summary.min_obstacle_clearance:.3f} m (centre to the cylinder's "
                 "surface: touching below 1 drone radius)")
    if np.isfinite(summary.tracking_median):
        exact = "  (the point-mass plant flies the plan exactly)" if summary.tracking_p99 == 0.0 else ""
        lines.append(f"  tracking         plan vs flown after one period: median {summary.tracking_median * 100:.1f} cm, "
                     f"p99 {summary.tracking_p99 * 100:.1f} cm{exact}")
    return "\n".join(lines)
