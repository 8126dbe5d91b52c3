"""The Rerun view of a flight: world, drones, plans and the paper's Fig. 2 series (docs/view.md).

A ``RerunSink`` is fed what crosses the bus (states, plans, telemetry, events), from any number of
callback threads, and logs it on the simulation-time timeline ``sim_time``. ``log_trajectory``
feeds a recorded run through the same methods, so in-process flights and replays look the same
as live ones. ``swarm view runs/<id>`` opens a run's ``run.rrd`` (building it first if needed).

``rerun`` is imported lazily: the ``swarm`` CLI imports this module for every command.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence, TextIO
from urllib.parse import quote

import numpy as np

from swarm_common.bus import free_port
from swarm_common.cli import port_number
from swarm_common.metrics import MetricParams, series

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

    from swarm_common.runrecord import RunRecord
    from swarm_common.scenario import Region, Scenario

VIEW_MODES = ("live", "web", "file", "none")
TIMELINE = "sim_time"
# m: a drone's name hangs this far above it until the first complete tick lays the names out
# (``label_layout``): about a label's height above a drone seen from 10 m
LABEL_LIFT = 0.5
# Rerun 0.41's labels and 3D view in a 1600 x 860 page (measured in headless Chromium): a label is a
# box 6 px a character + 12 px wide and 23 px tall, hung 1 px below its point; the 3D view's
# camera has 480 px per unit of tangent (a 55 degree field of view over the view's 500 px height).
_LABEL_CHAR_PX, _LABEL_PAD_PX, _LABEL_HEIGHT_PX, _LABEL_DROP_PX = 6.0, 12.0, 23.0, 1.0
_FOCAL_PX = 480.0
_LABEL_GAP_PX = 3.0  # between two labels, and between a label and the drone it names
_LAYOUT_MAX_DRONES = 12  # beyond, a row of names would outgrow the view: each stays above its drone
# The plots' time axes start this fraction of the expected flight time before the flight: the
# strip where the solve-time legend sits, clear of the data (no series has any before t = 0).
_LEGEND_LEAD = 0.3
RRD_NAME = "run.rrd"
ARRIVAL_LABEL = "arrival plane"
APP_ID = "predictive_swarm"

# Solve status codes (agent/controller.py) worth an event-log line when a drone enters or leaves them.
_ALARMING_STATUS = {2: "fallback-plan", 3: "fallback-brake"}
_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
], dtype=np.uint8)
_PENDING_TICKS = 64  # incomplete ticks kept while waiting for the last drone's state
_WARN_EVENTS = ("fault", "lost", "stale", "collision")
# m^2 of slack on a squared distance: below it a keep-out of 0.25 m or more loses under 0.2 mm,
# solver round-off (2e-8 m^2 showed as a "violation" at every start), not a violation
_VIOLATION_EPS = 1e-4


def has_display() -> bool:
    """Whether a native window can be opened (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_view_mode() -> str:
    """``live`` with a display, ``file`` without (e.g. over SSH, in CI)."""
    return "live" if has_display() else "file"


def add_view_arg(parser: argparse.ArgumentParser, choices: Sequence[str] = VIEW_MODES) -> None:
    """Add ``--view live|web|file|none`` (default None: live with a display, else file) and ``--web-port``."""
    parser.add_argument(
        "--view", choices=tuple(choices), default=None,
        help="Rerun view: live (native viewer), web (browser viewer on localhost), file (run.rrd only)"
             + (", none" if "none" in choices else "") + "; default: live with a display, file without",
    )
    parser.add_argument("--web-port", type=port_number, default=None, help="--view web: HTTP port (default: a free one)")


def view_blueprint(replay: bool = False, region: Region | None = None, lead: float = 3.0) -> rrb.Blueprint:
    """3D view and event log on the left; the Fig. 2 panels and the solve times on the right.

    ``replay``: a finished run, played from its start in a loop (a live run follows its newest
    data instead; a recording's complete data would otherwise open on its last frame).
    ``region``: the camera frames the forest from behind the start, above its near corner, and
    stays there (fitted to the data, a drone lost far away would shrink the forest to a dot).
    ``lead``: s of time axis before the flight starts, where the solve-time legend goes
    (``legend_lead`` of the scenario; the default serves until ``RerunSink.world`` knows it)."""
    import rerun.blueprint as rrb
    from rerun.encodings import TimeRange, TimeRangeBoundary

    # Every plot's time axis starts ``lead`` before t = 0, so that they stay aligned under one
    # another and the one legend sits in that strip, which no series reaches; inside the plots
    # any corner covered data (lower right: the solve times' bulk and the end of the flight).
    axis_x = rrb.TimeAxis(view_range=TimeRange(start=TimeRangeBoundary.absolute(seconds=-lead),
                                               end=TimeRangeBoundary.infinite()))

    def plot(name: str, origin: str, y: tuple[float, float] | None = None, legend: bool = False) -> rrb.TimeSeriesView:
        # Without a legend the title names the series (a 4-line legend filled the 90 px high plots);
        # fixed y ranges only where the quantity has natural bounds.
        return rrb.TimeSeriesView(name=name, origin=origin, axis_x=axis_x,
                                  plot_legend=rrb.PlotLegend(corner="LeftTop", visible=legend),
                                  axis_y=rrb.ScalarAxis(range=y) if y else None)

    plots = [
        plot("Inter-agent distance (m): mean, min/max, d_ref", "/metrics/distance"),
        plot("Speed (m/s): mean, min/max, v_ref", "/metrics/speed"),
        plot("Order", "/metrics/order", (0.0, 1.05)),
        plot("Min distance to obstacle surfaces (m)", "/metrics/obstacle_clearance"),
        plot("Solve time (ms)", "/solve_time", legend=True),
    ]
    timing = [rrb.TimePanel(timeline=TIMELINE, play_state="playing", loop_mode="all")] if replay else []
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Swarm", origin="/", contents=["+ /world/**", "+ /drones/**"],
                                  eye_controls=_camera(region) if region is not None else None),
                rrb.TextLogView(name="Events", origin="/events"),
                row_shares=[4, 1],
            ),
            # The solve times carry one legend entry per drone: the tallest panel, so that the
            # legend shows every drone; order and clearance have one entry and bounded shapes.
            rrb.Vertical(*plots, row_shares=[1.0, 1.0, 0.8, 0.8, 1.6]),
            column_shares=[3, 2],
        ),
        *timing,
        collapse_panels=False,
    )


def framed(scenario: Scenario) -> Region:
    """The region widened to take in the start area too (upstream of it, as the paper's start cube
    is), so that the camera shows every drone at the start, not only the forest."""
    from dataclasses import replace

    region, start = scenario.region, scenario.start
    if start.kind == "box":
        centre, half = np.array(scenario.start_center), np.array(start.size) / 2
        low, high = centre - half, centre + half
    elif start.positions:
        low, high = np.min(start.positions, axis=0), np.max(start.positions, axis=0)
    else:
        return region
    x_min, y_min = min(region.x_min, float(low[0])), min(region.y_min, float(low[1]))
    x_max, y_max = max(region.x_max, float(high[0])), max(region.y_max, float(high[1]))
    return replace(region, x_min=x_min, y_min=y_min, length=x_max - x_min, width=y_max - y_min)


def legend_lead(scenario: Scenario) -> float:
    """The ``lead`` of ``view_blueprint``: 0.3 of the expected flight time (from the start to the
    arrival plane at v_ref, within the mission's duration), whatever the scenario a strip of some
    80 px of a plot's 430 at 1600 x 860 px: the y axis's numbers take 20, the legend 50 (0.2 had
    put its edge on t = 0 in a forest-b flight 6 % longer than expected)."""
    start = scenario.start
    centre = np.mean(start.positions, axis=0) if start.kind == "explicit" and start.positions \
        else np.asarray(scenario.start_center)
    span = scenario.arrival - float(centre @ np.asarray(scenario.mission.direction))
    return _LEGEND_LEAD * float(np.clip(span / scenario.mission.v_ref, 1.0, scenario.mission.duration))


def _eye(region: Region) -> tuple[np.ndarray, np.ndarray]:
    """The camera's position and look target: looking along the migration at a point 40 % of the
    way through the region, from behind its near edge and outside its right side, from above."""
    span = max(region.length, region.width)
    target = [region.x_min + 0.4 * region.length, region.y_min + region.width / 2, (region.z_min + region.z_max) / 2]
    eye = [region.x_min - 0.25 * span, region.y_min - 0.35 * span, region.z_max + 0.45 * span]
    return np.array(eye), np.array(target)


def _camera(region: Region) -> rrb.EyeControls3D:
    """The 3D view's camera (``_eye``): the start in the foreground, the forest beyond."""
    import rerun.blueprint as rrb

    eye, target = _eye(region)
    return rrb.EyeControls3D(position=eye.tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, 1.0])


class LabelView:
    """The 3D view's opening camera (``_eye``) as a pinhole: world points to px in the view as it
    opens in a 1600 x 860 page (x right, y up, from the view's centre), and back."""

    def __init__(self, region: Region) -> None:
        self.eye, target = _eye(region)
        self.forward = (target - self.eye) / np.linalg.norm(target - self.eye)
        right = np.cross(self.forward, [0.0, 0.0, 1.0])
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.forward)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) px and (n,) depths (m along the view, at least 1 cm) of (n, 3) world points."""
        rel = np.asarray(points, dtype=float).reshape(-1, 3) - self.eye
        depth = np.maximum(rel @ self.forward, 0.01)
        return _FOCAL_PX * np.column_stack([rel @ self.right, rel @ self.up]) / depth[:, None], depth

    def unproject(self, px: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(n, 3) world points at ``depth`` that project to ``px``."""
        px = np.asarray(px, dtype=float).reshape(-1, 2) / _FOCAL_PX
        return self.eye + depth[:, None] * (self.forward + px[:, :1] * self.right + px[:, 1:] * self.up)


def label_width(text: str) -> float:
    """px: the width of rerun's box around a label."""
    return _LABEL_CHAR_PX * len(text) + _LABEL_PAD_PX


def _spread(want: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Centres of boxes in a row, in the order given, as near ``want`` as they can be without
    overlapping (least squares: pool adjacent violators on the centres less their spacing)."""
    shift = np.concatenate([[0.0], np.cumsum((width[:-1] + width[1:]) / 2 + _LABEL_GAP_PX)])
    blocks: list[list[float]] = []  # [sum, count] of runs pooled to one shift-free centre
    for value in want - shift:
        blocks.append([value, 1.0])
        while len(blocks) > 1 and blocks[-2][0] / blocks[-2][1] > blocks[-1][0] / blocks[-1][1]:
            total, count = blocks.pop()
            blocks[-1][0] += total
            blocks[-1][1] += count
    return np.concatenate([np.full(int(count), total / count) for total, count in blocks]) + shift


def label_layout(view: LabelView, positions: np.ndarray, names: Sequence[str], radius: float,
                 fixed: Sequence[tuple[np.ndarray, str]] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Where each drone's label hangs (the point rerun draws it under) and the top of its leader
    (the label's lower edge), both (n, 3) in the world, laid out on the view's screen.

    A label sits just above its drone unless it would overlap another label, a drone, or a
    ``fixed`` label ((point, text) pairs, e.g. the arrival plane's): then the overlapping ones
    share a row above the highest of them (and above what they would cover), side by side in the
    left-to-right order of their drones, each as near above its own as the row allows. At the
    start, where a 1 m cube of drones is some 50 px wide on screen, that is one row of names.
    Above ``_LAYOUT_MAX_DRONES`` drones every label stays above its own (and the cost linear)."""
    px, depth = view.project(positions)
    n = len(px)
    width = np.array([label_width(name) for name in names])
    dot = _FOCAL_PX * radius / depth
    want = px[:, 1] + dot + _LABEL_GAP_PX  # a label's lower edge: just above its drone
    x, y = px[:, 0].copy(), want.copy()  # the labels' centres and lower edges
    group, floor = np.arange(n), np.full(n, -np.inf)  # labels sharing a row; the row's lowest edge
    # What labels must not cover: the drones, then the fixed labels (x, lower and upper edge, width)
    fixed_px = view.project(np.array([point for point, _ in fixed]))[0] if fixed else np.zeros((0, 2))
    ox = np.concatenate([px[:, 0], fixed_px[:, 0]])
    otop = np.concatenate([px[:, 1] + dot, fixed_px[:, 1] - _LABEL_DROP_PX])
    obottom = np.concatenate([px[:, 1] - dot, otop[n:] - _LABEL_HEIGHT_PX])
    owidth = np.concatenate([2 * dot, [label_width(text) for _, text in fixed]])
    own = np.eye(n, len(ox), dtype=bool)  # a label stays clear of its own drone by construction

    def place(g: int) -> None:
        members = np.flatnonzero(group == g)
        members = members[np.lexsort((members, px[members, 0]))]
        x[members] = _spread(px[members, 0], width[members])
        y[members] = max(float(want[members].max()), floor[g])

    turns = n * (len(ox) + 1) if n <= _LAYOUT_MAX_DRONES else 0
    for _ in range(turns):  # each turn joins two rows or lifts one: a bound, seldom reached
        near = np.abs(x[:, None] - x[None]) < (width[:, None] + width[None]) / 2 + _LABEL_GAP_PX
        near &= np.abs(y[:, None] - y[None]) < _LABEL_HEIGHT_PX + _LABEL_GAP_PX
        clash = np.argwhere(near & (group[:, None] != group[None]))
        if len(clash):
            keep, gone = sorted((group[clash[0, 0]], group[clash[0, 1]]))
            group[group == gone] = keep
            floor[keep] = max(floor[keep], floor[gone])
            place(keep)
            continue
        covers = np.abs(x[:, None] - ox[None]) < (width[:, None] + owidth[None]) / 2 + _LABEL_GAP_PX
        covers &= y[:, None] < otop[None] + _LABEL_GAP_PX
        covers &= y[:, None] + _LABEL_HEIGHT_PX > obottom[None] - _LABEL_GAP_PX
        clash = np.argwhere(covers & ~own)
        if not len(clash):
            break
        g = group[clash[0, 0]]
        floor[g] = otop[clash[0, 1]] + _LABEL_GAP_PX
        place(g)
    anchors = view.unproject(np.column_stack([x, y + _LABEL_HEIGHT_PX + _LABEL_DROP_PX]), depth)
    return anchors, view.unproject(np.column_stack([x, y]), depth)


class _Trail:
    """The newest ``length`` positions of one drone as one contiguous slice, without copying.

    Every point is written twice, at ``i`` and ``i + length``, so the window is always
    ``buf[start:start + length]``.
    """

    def __init__(self, length: int) -> None:
        self.length = max(2, int(length))
        self.buf = np.zeros((2 * self.length, 3), dtype=np.float32)
        self.count = 0

    def push(self, pos: np.ndarray) -> np.ndarray:
        i = self.count % self.length
        self.buf[i] = pos
        self.buf[i + self.length] = pos
        self.count += 1
        if self.count <= self.length:
            return self.buf[: self.count]
        start = self.count % self.length
        return self.buf[start: start + self.length]


class _Drone:
    def __init__(self, name: str, index: int, trail_points: int) -> None:
        self.name = name
        self.index = index
        self.color = _PALETTE[index % len(_PALETTE)]
        self.path = f"drones/{name}"
        # from the drone to the point its name hangs from, and to the top of the name's leader
        # (``label_layout``, once per complete tick; the states in between keep them)
        self.label_offset = np.array([0.0, 0.0, LABEL_LIFT])
        self.leader_offset = np.zeros(3)
        self.trail = _Trail(trail_points)
        self.last_pos = np.zeros(3)
        self.violating = False
        self.status = 0


class RerunSink:
    """Logs one flight into its own ``rr.RecordingStream``; every method is safe from any thread.

    Build it with ``open_view``. Times are simulation seconds on the ``sim_time`` timeline; the
    recording has no wall-clock timeline. Per-drone colours, labels and radii are logged once
    (static), so a state costs three small log calls. Calls after ``close`` are ignored.
    """

    def __init__(
        self, recording: rr.RecordingStream, mode: str, rrd_path: Path | None = None,
        address: str | None = None, trail_seconds: float = 10.0, server: subprocess.Popen | None = None,
        replay: bool = False,
    ) -> None:
        self.recording = recording
        self.replay = replay  # a finished run replayed (``view_blueprint``)
        self.server = server  # web mode: the process serving the viewer (stopped by ``close``)
        self.mode = mode
        self.rrd_path = rrd_path
        self.address = address
        self.trail_seconds = trail_seconds
        self._lock = threading.Lock()
        self._drones: dict[str, _Drone] = {}
        self._order: list[str] = []
        self._dt = 0.1
        self._drone_radius = 0.1
        self._params: MetricParams | None = None
        self._obstacles = np.zeros((0, 3))
        self._view: LabelView | None = None  # the camera the drones' names are laid out for
        self._fixed_labels: list[tuple[np.ndarray, str]] = []
        self._pending: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._last_tick = -1
        self._file_finalized = False
        self._closed = False
        self._viewer_lost = False

    def world(self, scenario: Scenario, obstacles: np.ndarray, drones: Sequence[str] | None = None) -> None:
        """Log the static world and fix the drone ids; enables the per-tick Fig. 2 series.

        ``scenario`` is the resolved scenario, ``obstacles`` (M, 3) rows of (x, y, r), ``drones``
        the ids in run order (default cf1..cfN): cylinders over z_min..z_max, the region as a box
        outline, the arrival plane as a rectangle.
        """
        import rerun as rr

        from swarm_common.wire import drone_ids

        region, rec = scenario.region, self.recording
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        height = region.z_max - region.z_min
        with self._lock:
            self._dt = scenario.mission.dt
            self._drone_radius = scenario.swarm.drone_radius
            self._params = MetricParams.from_scenario(scenario)
            self._obstacles = obstacles
            self._order = list(drones) if drones is not None else drone_ids(scenario.swarm.n_agents)
            self._drones = {}
            self._pending.clear()
            for name in self._order:
                self._drone(name)
            rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            frame = framed(scenario)
            self._view = LabelView(frame)
            # now the camera can frame the flight, and the time axes make room for the legend
            rec.send_blueprint(view_blueprint(self.replay, frame, legend_lead(scenario)))
            rec.log("world/region", rr.Boxes3D(
                mins=[[region.x_min, region.y_min, region.z_min]], sizes=[[region.length, region.width, height]],
                colors=[(150, 150, 150)], fill_mode="majorwireframe",
            ), static=True)
            if len(obstacles):
                centers = np.column_stack([obstacles[:, :2], np.full(len(obstacles), region.z_min + height / 2)])
                rec.log("world/obstacles", rr.Cylinders3D(
                    centers=centers, lengths=np.full(len(obstacles), height), radii=obstacles[:, 2],
                    colors=[(120, 95, 70)], fill_mode="solid",
                ), static=True)
            outline = _arrival_rectangle(scenario)
            rec.log("world/arrival", rr.LineStrips3D([outline], colors=[(40, 180, 90)], radii=[0.02]), static=True)
            top = arrival_label_point(scenario)
            rec.log("world/arrival/label", rr.Points3D([top], radii=[0.0], labels=[ARRIVAL_LABEL],
                                                       show_labels=True, colors=[(40, 180, 90)]), static=True)
            self._fixed_labels = [(top, ARRIVAL_LABEL)]  # the drones' names keep clear of it
            range_colors, range_widths = [(31, 119, 180), (160, 160, 160), (160, 160, 160), (60, 60, 60)], [2, 1, 1, 1]
            rec.log("metrics/distance", rr.SeriesLines(
                colors=range_colors, widths=range_widths,
                names=["distance mean", "distance min", "distance max", "d_ref"]), static=True)
            rec.log("metrics/speed", rr.SeriesLines(
                colors=range_colors, widths=range_widths,
                names=["speed mean", "speed min", "speed max", "v_ref"]), static=True)
            rec.log("metrics/order", rr.SeriesLines(colors=[(44, 160, 44)], names=["order"]), static=True)
            rec.log("metrics/obstacle_clearance", rr.SeriesLines(
                colors=[(214, 39, 40)], names=["min distance to obstacles"]), static=True)

    def _drone(self, name: str) -> _Drone:
        """The drone's record; its static styling is logged the first time it is seen."""
        d = self._drones.get(name)
        if d is not None:
            return d
        import rerun as rr

        if name not in self._order:
            self._order.append(name)
        d = self._drones[name] = _Drone(name, self._order.index(name), round(self.trail_seconds / self._dt))
        plan_color = (0.6 * d.color + 0.4 * 255).astype(np.uint8)
        rec = self.recording
        rec.log(d.path, rr.Points3D.from_fields(radii=[self._drone_radius], colors=[d.color]), static=True)
        rec.log(f"{d.path}/label", rr.Points3D.from_fields(
            radii=[0.0], colors=[d.color], labels=[name], show_labels=True),
            rr.LineStrips3D.from_fields(colors=[d.color], radii=[rr.Radius.ui_points(1.0)]), static=True)
        rec.log(f"{d.path}/trail", rr.LineStrips3D.from_fields(colors=[d.color], radii=[0.015]), static=True)
        rec.log(f"{d.path}/plan", rr.LineStrips3D.from_fields(colors=[plan_color], radii=[0.01]), static=True)
        rec.log(f"solve_time/{name}", rr.SeriesLines(colors=[d.color], names=[name]), static=True)
        return d

    def state(self, drone: str, t: float, pos: np.ndarray, vel: np.ndarray) -> None:
        """One drone's state: its point and trail; completes the tick's Fig. 2 series once all are in."""
        import rerun as rr

        rec = self.recording
        with self._lock:
            if self._closed:
                return
            d = self._drone(drone)
            d.last_pos[:] = pos
            rec.set_time(TIMELINE, duration=t)
            rec.log(d.path, rr.Points3D.from_fields(positions=[pos]))
            self._log_label(d, pos)
            rec.log(f"{d.path}/trail", rr.LineStrips3D.from_fields(strips=[d.trail.push(pos)]))
            if d.violating:
                self._log_violation_marker(d)
            if self._params is not None:
                self._collect(d.index, t, pos, vel)

    def plan(self, drone: str, t0: float, dt: float, states: np.ndarray) -> None:
        """A drone's predicted horizon, (P+1, 6) rows (p, v) every ``dt`` from ``t0``, as a line strip."""
        import rerun as rr

        positions = np.asarray(states, dtype=float).reshape(-1, 6)[:, :3]
        with self._lock:
            if self._closed:
                return
            d = self._drone(drone)
            self.recording.set_time(TIMELINE, duration=t0)
            self.recording.log(f"{d.path}/plan", rr.LineStrips3D.from_fields(strips=[positions]))

    def telemetry(self, drone: str, t: float, solve_time: float, status: int, violation: float) -> None:
        """Solve time (s; plotted in ms). A safety violation (slack > 1e-4 m^2) is marked in 3D and logged as text."""
        import rerun as rr

        rec = self.recording
        with self._lock:
            if self._closed:
                return
            d = self._drone(drone)
            rec.set_time(TIMELINE, duration=t)
            rec.log(f"solve_time/{drone}", rr.Scalars(1e3 * solve_time))
            violating = violation > _VIOLATION_EPS
            if violating and not d.violating:
                rec.log("events", rr.TextLog(f"{drone}: safety violation {violation:.3g} m^2", level="WARN"))
            if violating:
                self._log_violation_marker(d)
            elif d.violating:
                rec.log(f"{d.path}/violation", rr.Clear(recursive=False))
            d.violating = violating
            if status != d.status and (status in _ALARMING_STATUS or d.status in _ALARMING_STATUS):
                alarming = status in _ALARMING_STATUS
                text = f"{drone}: {_ALARMING_STATUS[status]}" if alarming else f"{drone}: solving again"
                rec.log("events", rr.TextLog(text, level="WARN" if alarming else "INFO"))
            d.status = status

    def event(self, t: float, source: str, what: str, drone: str = "") -> None:
        """An event of the run (fault, lost or stale controller, ...) as a text log entry."""
        import rerun as rr

        text = f"{source}: {what}" + (f" {drone}" if drone else "")
        level = "WARN" if any(word in what for word in _WARN_EVENTS) else "INFO"
        with self._lock:
            if self._closed:
                return
            self.recording.set_time(TIMELINE, duration=t)
            self.recording.log("events", rr.TextLog(text, level=level))

    def _log_label(self, d: _Drone, pos: np.ndarray) -> None:
        """The drone's name where its offset puts it, with a leader from the drone to it."""
        import rerun as rr

        self.recording.log(f"{d.path}/label", rr.Points3D.from_fields(positions=[pos + d.label_offset]),
                           rr.LineStrips3D.from_fields(strips=[[pos, pos + d.leader_offset]]))

    def _lay_out_labels(self, pos: np.ndarray) -> None:
        """Lay the names out for one complete tick (``label_layout``) and log them again at its time."""
        if self._view is None:
            return
        anchors, feet = label_layout(self._view, pos, self._order, self._drone_radius, self._fixed_labels)
        for i, name in enumerate(self._order):
            d = self._drones[name]
            d.label_offset, d.leader_offset = anchors[i] - pos[i], feet[i] - pos[i]
            self._log_label(d, pos[i])

    def _log_violation_marker(self, d: _Drone) -> None:
        import rerun as rr

        self.recording.log(f"{d.path}/violation", rr.Points3D(
            [d.last_pos], radii=[2.5 * self._drone_radius], colors=[(255, 0, 0, 110)]))  # (no label: it hid the drone's)

    def _collect(self, index: int, t: float, pos: np.ndarray, vel: np.ndarray) -> None:
        """Gather one tick's states; log the Fig. 2 series when every drone's state is in."""
        tick = int(round(t / self._dt))
        if tick <= self._last_tick - _PENDING_TICKS:
            return
        n = len(self._order)
        row = self._pending.get(tick)
        if row is None or len(row[2]) != n:
            row = self._pending[tick] = (np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=bool))
            if len(self._pending) > _PENDING_TICKS:
                del self._pending[min(self._pending)]
        row[0][index], row[1][index], row[2][index] = pos, vel, True
        if row[2].all():
            del self._pending[tick]
            self._last_tick = max(self._last_tick, tick)
            self._log_series(t, row[0], row[1])
            self._lay_out_labels(row[0])

    def _log_series(self, t: float, pos: np.ndarray, vel: np.ndarray) -> None:
        """One tick of swarm_common.metrics.series: distances (K nearest), speeds, order, clearance."""
        import rerun as rr

        params, rec = self._params, self.recording
        s = series(np.array([t]), pos[None], vel[None], self._obstacles, params)
        if np.isfinite(s.dist_mean[0]):
            rec.log("metrics/distance", rr.Scalars([s.dist_mean[0], s.dist_min[0], s.dist_max[0], params.d_ref]))
        rec.log("metrics/speed", rr.Scalars([s.speed_mean[0], s.speed_min[0], s.speed_max[0], params.v_ref]))
        rec.log("metrics/order", rr.Scalars(s.order[0]))
        if np.isfinite(s.obstacle_clearance[0]):
            rec.log("metrics/obstacle_clearance", rr.Scalars(s.obstacle_clearance[0]))

    def finalize_file(self) -> None:
        """Flush and complete ``run.rrd`` (footer written); a live or web stream goes on."""
        import rerun as rr

        with self._lock:
            if self._file_finalized or self._closed:
                return
            self._file_finalized = True
            self._flush()
            rr.bindings.finalize_deferred_sinks(recording=self.recording.to_native())

    def _flush(self) -> None:
        """Flush every sink; a viewer that went away (closed window, no GPU) costs a message, not the run."""
        try:
            self.recording.flush()
        except RuntimeError as exc:
            if not self._viewer_lost:
                self._viewer_lost = True
                kept = f"; {self.rrd_path} is still written" if self.rrd_path else ""
                print(f"rerun: lost the viewer ({exc}){kept}", file=sys.stderr, flush=True)

    def serve_until_interrupted(self, stop: threading.Event | None = None, stream: TextIO | None = None,
                                done: str = "") -> None:
        """Web mode: complete ``run.rrd``, then keep serving until Ctrl-C or ``stop``. Other modes: return.
        ``done``: what is over (said before the address), e.g. "the flight is over"."""
        if self.mode != "web":
            return
        self.finalize_file()
        stream = stream or sys.stderr
        lead = f"{done}; " if done else ""
        print(f"{lead}rerun web viewer at {self.address} keeps serving (Ctrl-C stops)", file=stream, flush=True)
        stop = stop or threading.Event()
        # A kill or a closed terminal ends the serving as Ctrl-C does, so that the caller's ``close``
        # stops the viewer's server too (it runs in a session of its own: nothing else would).
        handled = (signal.SIGTERM, signal.SIGHUP) if threading.current_thread() is threading.main_thread() else ()
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in handled}
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def close(self) -> None:
        """Flush, complete ``run.rrd`` and disconnect (stops the web stream; a native viewer keeps its data).

        One locked section: nothing logged from another thread can land after the file's footer.
        """
        import rerun as rr

        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._flush()
            if not self._file_finalized:
                self._file_finalized = True
                rr.bindings.finalize_deferred_sinks(recording=self.recording.to_native())
            self.recording.disconnect()
            if self.server is not None:
                _stop_group(self.server)


def _arrival_rectangle(scenario: Scenario) -> np.ndarray:
    """Closed outline of the arrival plane p . u_ref = arrival, spanning the flight region."""
    region = scenario.region
    u = np.asarray(scenario.mission.direction, dtype=float)
    extent = np.array([region.length, region.width, region.z_max - region.z_min])
    centre = np.array([region.x_min, region.y_min, region.z_min]) + extent / 2
    centre = centre + (scenario.arrival - centre @ u) * u
    e1 = np.cross([0.0, 0.0, 1.0], u)
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(u, e1)
    a1, a2 = 0.5 * np.abs(e1) @ extent, 0.5 * np.abs(e2) @ extent
    signs = ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))
    return np.array([centre + s1 * a1 * e1 + s2 * a2 * e2 for s1, s2 in signs])


def arrival_label_point(scenario: Scenario) -> np.ndarray:
    """Where the arrival plane's label hangs: a top corner of it, away from the drones (at its
    centre it sat on the drones' names)."""
    outline = _arrival_rectangle(scenario)
    return outline[np.argmax(outline[:-1, 2] + 1e-6 * outline[:-1, 1])]


def _stop_group(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """End ``proc``'s process group (``rerun`` is a launcher: the viewer is its child): SIGTERM,
    then SIGKILL what is left after ``grace`` s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + grace
    while True:
        proc.poll()  # reap the launcher, so that only live members keep the group
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        if time.monotonic() > deadline:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
            return
        time.sleep(0.05)


def _rerun_executable() -> str | None:
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else shutil.which("rerun")


def _spawn_native_viewer(port: int, log_path: Path | None, files: Sequence[Path] = ()) -> subprocess.Popen | None:
    """Start the native viewer (its gRPC server on 127.0.0.1:``port``), detached; None if it cannot run.

    Without ``files`` it waits until the viewer accepts connections, so data is not sent into the void.
    """
    exe = _rerun_executable()
    if exe is None or not has_display():
        return None
    args = [exe, "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen", *map(str, files)]
    if not files:
        args.append("--expect-data-soon")
    log: Any = subprocess.DEVNULL
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")
    try:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
    except OSError:
        return None
    finally:
        if log is not subprocess.DEVNULL:
            log.close()
    if files:
        return proc
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc
        except OSError:
            time.sleep(0.1)
    if proc.poll() is None:
        proc.terminate()
    return None


# Runs the viewer's server (the arguments) in a process group of its own, and ends that group when
# the pipe on its stdin closes: when this process ends, however it ends (a SIGKILL too), the
# server goes with it. The shell itself waits for the server, so a server that fails ends it.
_SERVE_UNTIL_PARENT_GOES = 'exec 3<&0; "$@" </dev/null 3<&- & server=$!; (read -r _ <&3; kill 0) & wait "$server"'


def _serve_web(rec: rr.RecordingStream, file_sinks: list[Any], web_port: int | None,
               log_path: Path | None = None, replay: bool = False) -> tuple[str, subprocess.Popen]:
    """Serve ``rec`` over gRPC on 127.0.0.1, and the web viewer over HTTP on 127.0.0.1 too; the
    viewer's URL and the process serving it. (The SDK's ``serve_web_viewer`` binds every
    interface; the ``rerun`` program beside it takes ``--bind``.)"""
    import rerun as rr

    exe = _rerun_executable()
    if exe is None:
        raise RuntimeError("--view web needs the `rerun` program of rerun-sdk (not found beside Python or on PATH)")
    grpc_port, web_port = free_port(), web_port or free_port()
    rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port), *file_sinks,
                  default_blueprint=view_blueprint(replay))
    uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    log: Any = subprocess.DEVNULL
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")
    try:
        proc = subprocess.Popen(["sh", "-c", _SERVE_UNTIL_PARENT_GOES, "sh", exe, "--serve-web", "--bind", "127.0.0.1",
                                 "--web-viewer-port", str(web_port), uri],
                                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.PIPE, start_new_session=True)
    finally:
        if log is not subprocess.DEVNULL:
            log.close()
    deadline = time.monotonic() + 15.0
    while proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", web_port), timeout=0.5):
                return f"http://127.0.0.1:{web_port}/?url={quote(uri, safe='')}", proc
        except OSError:
            if time.monotonic() > deadline:
                break
            time.sleep(0.1)
    _stop_group(proc)
    raise RuntimeError(f"the rerun web viewer did not start on 127.0.0.1:{web_port} (port taken?)")


def _new_recording(app_id: str, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream of its own (not the global one), timed by ``sim_time`` only."""
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def open_view(
    mode: str | None,
    run_dir: Path | str | None,
    app_id: str = APP_ID,
    *,
    recording_name: str | None = None,
    web_port: int | None = None,
    trail_seconds: float = 10.0,
    stream: TextIO | None = None,
    replay: bool = False,
) -> RerunSink | None:
    """Open the view of one run; None for ``none``.

    ``replay``: the run is over (a record replayed): the viewer plays it from its start.
    ``mode`` None picks ``default_view_mode()``. ``live`` spawns the native viewer (falls back to
    ``file``, with a message, when it cannot start), ``web`` serves the web viewer on 127.0.0.1 and
    prints its address, ``file`` only writes. Every mode but ``none`` also writes
    ``run_dir/run.rrd`` when ``run_dir`` is given (``file`` requires it).
    """
    import rerun as rr

    stream = stream or sys.stderr
    mode = mode or default_view_mode()
    if mode not in VIEW_MODES:
        raise ValueError(f"unknown view {mode!r}; choose one of {', '.join(VIEW_MODES)}")
    if mode == "none":
        return None
    rrd_path = None
    if run_dir is not None:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        rrd_path = Path(run_dir) / RRD_NAME
    elif mode == "file":
        raise ValueError("--view file needs a run folder to write run.rrd into")
    rec = _new_recording(app_id)
    file_sinks = [rr.FileSink(rrd_path)] if rrd_path is not None else []
    address = None
    if mode == "live":
        port = free_port()
        log_path = Path(run_dir) / "logs" / "rerun-viewer.log" if run_dir is not None else None
        if _spawn_native_viewer(port, log_path) is not None:
            address = f"rerun+http://127.0.0.1:{port}/proxy"
            rec.set_sinks(rr.GrpcSink(address), *file_sinks, default_blueprint=view_blueprint(replay))
        else:
            reason = "no display (DISPLAY/WAYLAND_DISPLAY unset)" if not has_display() else "the viewer did not start"
            if rrd_path is None:
                print(f"rerun: cannot open the native viewer ({reason}) and there is no run folder: no view",
                      file=stream, flush=True)
                return None
            print(f"rerun: cannot open the native viewer ({reason}); writing {rrd_path} instead",
                  file=stream, flush=True)
            mode = "file"
    server = None
    if mode == "web":
        log_path = Path(run_dir) / "logs" / "rerun-web.log" if run_dir is not None else None
        address, server = _serve_web(rec, file_sinks, web_port, log_path, replay)
        print(f"rerun web viewer: {address}", file=stream, flush=True)
    if mode == "file":
        rec.set_sinks(*file_sinks, default_blueprint=view_blueprint(replay))
    if recording_name or run_dir is not None:
        rec.send_recording_name(recording_name or Path(run_dir).name)
    return RerunSink(rec, mode, rrd_path, address, trail_seconds, server, replay)


def log_trajectory(sink: RerunSink, run: RunRecord) -> None:
    """Log a recorded run (``load_run``) step by step through the sink's bus methods, world first.

    Per row: the run's events up to that time, every drone's state, then its telemetry (rows
    with status -1, no telemetry, are skipped; so is the last row, which carries no command).
    Run records hold no plans, so a replay has none.
    """
    from swarm_common.wire import drone_ids

    traj = run.trajectory
    steps, n = traj.pos.shape[:2]
    drones = list(run.info.get("drones") or drone_ids(n))
    sink.world(run.scenario, run.obstacles, drones)
    solve, status, violation = (traj.extra.get(k) for k in ("solve_time", "status", "violation"))
    events = sorted(run.info.get("events", []), key=lambda e: e.get("t", 0.0))

    def log_event(e: dict) -> None:
        sink.event(float(e.get("t", 0.0)), str(e.get("source", "")), str(e.get("what", "")), str(e.get("drone", "")))

    next_event = 0
    for k in range(steps):
        t = float(traj.t[k])
        while next_event < len(events) and events[next_event].get("t", 0.0) <= t:
            log_event(events[next_event])
            next_event += 1
        for i, d in enumerate(drones):
            sink.state(d, t, traj.pos[k, i], traj.vel[k, i])
        if solve is None or k == steps - 1:
            continue
        for i, d in enumerate(drones):
            code = int(status[k, i]) if status is not None else 0
            if code >= 0:
                sink.telemetry(d, t, float(solve[k, i]), code, float(violation[k, i]) if violation is not None else 0.0)
    for e in events[next_event:]:
        log_event(e)


def open_recording(rrd_path: Path, mode: str, web_port: int | None = None,
                   stream: TextIO | None = None) -> RerunSink | None:
    """Show an existing ``.rrd``: the native viewer on the file (``live``), or serve it (``web``).

    ``web`` returns the serving sink (keep it, then ``close``); the other modes return None, and
    print the file's path when no native viewer can open it.
    """
    stream = stream or sys.stderr
    if mode == "live":
        if _spawn_native_viewer(free_port(), rrd_path.parent / "logs" / "rerun-viewer.log", [rrd_path]):
            print(f"rerun: opened {rrd_path} in the native viewer", file=stream, flush=True)
            return None
        print(f"rerun: cannot open the native viewer (no display or no `rerun` executable); "
              f"the recording is {rrd_path} (open it elsewhere with `rerun {rrd_path}`)", file=stream, flush=True)
        return None
    if mode != "web":
        print(f"rerun: recording at {rrd_path} (open it with `rerun {rrd_path}`)", file=stream, flush=True)
        return None
    import rerun as rr
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd_path)
    stores = reader.recordings()
    if not stores:
        raise ValueError(f"{rrd_path}: no recording in this file")
    rec = _new_recording(stores[0].application_id, stores[0].recording_id)
    address, server = _serve_web(rec, [], web_port, replay=True)
    blueprint = _run_blueprint(rrd_path.parent / "scenario.toml")
    if blueprint is not None:  # the file's own blueprint stays in it: only its recording is forwarded
        rec.send_blueprint(blueprint)
    rr.send_chunks(reader.stream(store=stores[0]), recording=rec)
    rec.flush()
    print(f"rerun web viewer: {address}", file=stream, flush=True)
    return RerunSink(rec, "web", None, address, server=server)


def _run_blueprint(scenario_toml: Path) -> rrb.Blueprint | None:
    """The replay's blueprint for the run whose scenario is ``scenario_toml``, as ``world`` sends
    it (camera, time axes); None without a readable one (the default blueprint stays)."""
    from swarm_common.scenario import scenario_of_record
    from swarm_common.schema import ConfigError

    try:
        scenario = scenario_of_record(scenario_toml.read_text(), str(scenario_toml))
    except (OSError, ConfigError):
        return None
    return view_blueprint(True, framed(scenario), legend_lead(scenario))


def build_recording(run_dir: Path | str, mode: str = "file", web_port: int | None = None,
                    stream: TextIO | None = None) -> RerunSink | None:
    """Log a run record's trajectory into ``run_dir/run.rrd`` (and the chosen viewer); the sink, run.rrd complete."""
    from swarm_common.runrecord import load_run

    run = load_run(run_dir)
    sink = open_view(mode, run_dir, recording_name=Path(run_dir).name, web_port=web_port, stream=stream,
                     replay=True)
    if sink is not None:
        log_trajectory(sink, run)
        sink.finalize_file()
    return sink


def open_world_view(mode: str, run_dir: Path, scenario: Scenario, obstacles: np.ndarray, drones: Sequence[str],
                    web_port: int | None = None) -> RerunSink | None:
    """The sink a live run logs into, the world already in it; None for ``none``."""
    if mode == "none":
        return None
    sink = open_view(mode, run_dir, recording_name=Path(run_dir).name, web_port=web_port)
    if sink is not None:
        sink.world(scenario, obstacles, drones)
    return sink


def finish_view(sink: RerunSink | None, done: str = "") -> None:
    """Complete run.rrd and close; in web mode keep serving until Ctrl-C first (``done``: what is
    over, said with the address)."""
    if sink is not None:
        try:
            sink.serve_until_interrupted(done=done)
        finally:
            sink.close()


def end_view(sink: RerunSink | None) -> RerunSink | None:
    """At the end of a run: complete run.rrd; a web viewer is returned still serving (its command
    prints the results, then ``finish_view``), any other sink is closed (None)."""
    if sink is None:
        return None
    if sink.mode == "web":
        sink.finalize_file()
        return sink
    sink.close()
    return None


def cmd_view(args: argparse.Namespace) -> int:
    """``swarm view``: open run.rrd if present (and not ``--rebuild``), else build it from the run record."""
    run_dir = Path(args.run)
    mode = args.view or default_view_mode()
    rrd_path = run_dir / RRD_NAME
    if rrd_path.is_file() and not args.rebuild:
        sink = open_recording(rrd_path, mode, args.web_port)
    else:
        sink = build_recording(run_dir, mode, args.web_port)
        if sink is not None and sink.mode == "file":
            print(f"rerun: wrote {rrd_path} (open it with `rerun {rrd_path}`)", file=sys.stderr, flush=True)
    finish_view(sink)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm view runs/<id> [--view live|web|file] [--web-port P] [--rebuild]``."""
    p = sub.add_parser("view", help="show a recorded run in Rerun (run.rrd; built from trajectory.npz if absent)")
    p.add_argument("run", type=Path, help="run record folder, e.g. runs/<id>")
    add_view_arg(p, choices=("live", "web", "file"))
    p.add_argument("--rebuild", action="store_true", help="rebuild run.rrd from trajectory.npz first")
    p.set_defaults(func=cmd_view)
