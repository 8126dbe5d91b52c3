"""The Rerun view: run.rrd written through the sink and read back with rerun's own reader, the
sink fed from several threads, `swarm view`, and the web viewer loading a recording in Chromium."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest

from conftest import SWARM
from orchestrator.inprocess import run_inprocess
from orchestrator.view.rerun_view import (
    _FOCAL_PX, _LABEL_DROP_PX, _LABEL_GAP_PX, _LABEL_HEIGHT_PX, _LAYOUT_MAX_DRONES, ARRIVAL_LABEL, RRD_NAME, TIMELINE,
    LabelView, arrival_label_point, framed, free_port, label_layout, label_width, legend_lead, log_trajectory,
    open_recording, open_view,
)
from swarm_common.runrecord import load_run
from swarm_common.scenario import load_scenario, scenario_from_toml
from swarm_common.world import make_world

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

# Long enough (> 10 s of flight) for the 100-point trails to wrap, with a few cylinders.
SCENARIO = """
name = "view"
[region]
length = 6.0
width = 4.0
[swarm]
n_agents = 4
[obstacles]
density = 0.15
x_min = 1.5
[start]
center = [-0.5, 2.0, 1.5]
[mission]
duration = 30.0
"""
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """A PF flight's run record (no run.rrd yet)."""
    out = run_inprocess(scenario_from_toml(SCENARIO), "pf", seed=2, runs_root=tmp_path_factory.mktemp("runs"))
    return out.run_dir


def copy_run(run_dir: Path, dest: Path) -> Path:
    dest.mkdir(parents=True)
    for name in ("trajectory.npz", "scenario.toml", "run.json", "metrics.json"):
        shutil.copy(run_dir / name, dest / name)
    return dest


def read_rrd(path: Path) -> dict[str, list]:
    """Entity path -> record batches of its chunks, via rerun's RrdReader."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def temporal(batches: list, column: str) -> tuple[np.ndarray, list]:
    """(sim_time in s, values) of one component over the temporal chunks, sorted by time."""
    times, values = [], []
    for rb in batches:
        if TIMELINE in rb.schema.names and column in rb.schema.names:
            times += rb.column(TIMELINE).cast("int64").to_pylist()
            values += rb.column(column).to_pylist()
    order = np.argsort(times, kind="stable")
    return np.asarray(times, dtype=float)[order] * 1e-9, [values[i] for i in order]


def shown(batches: list, column: str) -> dict[float, object]:
    """sim_time in s -> the value of one component the viewer shows then: of the rows logged at
    that time, the last (the greatest row id)."""
    rows: dict[int, tuple[bytes, object]] = {}
    for rb in batches:
        if TIMELINE in rb.schema.names and column in rb.schema.names:
            for t, row, value in zip(rb.column(TIMELINE).cast("int64").to_pylist(),
                                     rb.column("rerun.controls.RowId").to_pylist(), rb.column(column).to_pylist()):
                if t not in rows or row > rows[t][0]:
                    rows[t] = (row, value)
    return {t * 1e-9: value for t, (_, value) in sorted(rows.items())}


def label_boxes(view: LabelView, anchors: np.ndarray, names: list[str]) -> np.ndarray:
    """(n, 4) boxes (left, right, bottom, top; px on the view's screen, y up) of rerun's labels
    hung from ``anchors``."""
    px, _ = view.project(anchors)
    half = np.array([label_width(name) for name in names]) / 2
    top = px[:, 1] - _LABEL_DROP_PX
    return np.column_stack([px[:, 0] - half, px[:, 0] + half, top - _LABEL_HEIGHT_PX, top])


def overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3])


def assert_names_readable(view: LabelView, positions: np.ndarray, anchors: np.ndarray, names: list[str],
                          radius: float, arrival: np.ndarray, when: str = "") -> None:
    """No two names overlap on the view's screen, and none covers a drone or the arrival label."""
    boxes = label_boxes(view, anchors, names)
    px, depth = view.project(positions)
    dot = _FOCAL_PX * radius / depth
    dots = np.column_stack([px[:, 0] - dot, px[:, 0] + dot, px[:, 1] - dot, px[:, 1] + dot])
    (arrival_box,) = label_boxes(view, arrival[None], [ARRIVAL_LABEL])
    for i, box in enumerate(boxes):
        assert not overlap(box, arrival_box), f"{when}: {names[i]} on the arrival plane's label"
        for j in range(len(boxes)):
            assert j == i or not overlap(box, dots[j]), f"{when}: {names[i]} covers {names[j]}"
            assert j <= i or not overlap(box, boxes[j]), f"{when}: {names[i]} and {names[j]} overlap"


def static(batches: list, column: str):
    for rb in batches:
        if TIMELINE not in rb.schema.names and column in rb.schema.names:
            return rb.column(column).to_pylist()[-1]
    raise KeyError(column)


def order_at(pos: np.ndarray, vel: np.ndarray, k: int) -> float:
    """Phi_order straight from the definition: mean cosine between each drone and its k nearest."""
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    unit = vel / np.linalg.norm(vel, axis=1, keepdims=True)
    nearest = np.argsort(dist, axis=1)[:, :min(k, len(pos) - 1)]
    return float(np.mean([[unit[i] @ unit[j] for j in row] for i, row in enumerate(nearest)]))


def test_run_rrd_has_world_drones_trails_and_fig2_series(flown, tmp_path):
    run_dir = copy_run(flown, tmp_path / "run")
    run = load_run(run_dir)
    sink = open_view("file", run_dir)
    try:
        log_trajectory(sink, run)
    finally:
        sink.close()
    data = read_rrd(run_dir / RRD_NAME)
    traj, sc = run.trajectory, run.scenario
    drones = [f"cf{i + 1}" for i in range(traj.pos.shape[1])]
    expected = {"/world/region", "/world/obstacles", "/world/arrival", "/metrics/distance", "/metrics/speed",
                "/metrics/order", "/metrics/obstacle_clearance"}
    for d in drones:
        expected |= {f"/drones/{d}", f"/drones/{d}/trail", f"/solve_time/{d}"}
    assert expected - set(data) == set(), f"missing entities; present: {sorted(data)}"

    # Obstacles: one cylinder per recorded row, spanning the altitude band.
    assert len(run.obstacles) >= 2
    centers = np.array(static(data["/world/obstacles"], "Cylinders3D:centers"))
    np.testing.assert_allclose(centers[:, :2], run.obstacles[:, :2], atol=1e-5)
    np.testing.assert_allclose(static(data["/world/obstacles"], "Cylinders3D:radii"), run.obstacles[:, 2], atol=1e-6)
    np.testing.assert_allclose(static(data["/world/obstacles"], "Cylinders3D:lengths"),
                               sc.region.z_max - sc.region.z_min, atol=1e-6)

    # Simulation time is the only timeline, and every recorded step is on it.
    for path, batches in data.items():
        for rb in batches:
            extra = {"rerun.controls.RowId"} | {n for n in rb.schema.names if ":" in n}
            assert set(rb.schema.names) - extra <= {TIMELINE}, f"{path}: {rb.schema.names}"
    t_order, order = temporal(data["/metrics/order"], "Scalars:scalars")
    np.testing.assert_allclose(t_order, traj.t, atol=1e-9)

    # Drone points and trails: the last position, and a trail of the newest 100 positions.
    t_pos, positions = temporal(data["/drones/cf2"], "Points3D:positions")
    np.testing.assert_allclose(t_pos, traj.t, atol=1e-9)
    np.testing.assert_allclose(positions[-1][0], traj.pos[-1, 1], atol=1e-5)
    assert len(traj.t) > 100
    _, strips = temporal(data["/drones/cf2/trail"], "LineStrips3D:strips")
    np.testing.assert_allclose(np.array(strips[-1][0]), traj.pos[-100:, 1], atol=1e-5)
    np.testing.assert_allclose(np.array(strips[5][0]), traj.pos[:6, 1], atol=1e-5)

    # Names where label_layout puts them for each tick, each with a leader from its drone up to its
    # lower edge: at every tick, the start's 1 m cube included, they are apart, and clear of the
    # drones and of the arrival plane's label on the screen of the view as it opens (the names had
    # been lifted straight up by 0.12 to 0.48 m by index, and overlapped there).
    view, arrival = LabelView(framed(sc)), arrival_label_point(sc)
    anchors, leaders = [], []
    for d in drones:
        assert static(data[f"/drones/{d}/label"], "Points3D:labels") == [d]
        at, strips = shown(data[f"/drones/{d}/label"], "Points3D:positions"), shown(data[f"/drones/{d}/label"],
                                                                                     "LineStrips3D:strips")
        assert list(at) == pytest.approx(list(traj.t)) and list(strips) == list(at)
        anchors.append([p[0] for p in at.values()])
        leaders.append([strip[0] for strip in strips.values()])
    anchors, leaders = np.array(anchors).transpose(1, 0, 2), np.array(leaders).transpose(1, 0, 2, 3)
    assert "Points3D:labels" not in {n for rb in data["/drones/cf1"] for n in rb.schema.names}
    np.testing.assert_allclose(leaders[:, :, 0], traj.pos, atol=1e-5)
    for k in range(len(traj.t)):
        assert_names_readable(view, traj.pos[k], anchors[k], drones, sc.swarm.drone_radius, arrival, f"t = {traj.t[k]}")
    expected, feet = label_layout(view, traj.pos[-1], drones, sc.swarm.drone_radius, [(arrival, ARRIVAL_LABEL)])
    np.testing.assert_allclose(anchors[-1], expected, atol=1e-4)
    np.testing.assert_allclose(leaders[-1, :, 1], feet, atol=1e-4)

    # Fig. 2 series against values computed directly from the trajectory.
    k = len(traj.t) // 2
    assert order[k][0] == pytest.approx(order_at(traj.pos[k], traj.vel[k], sc.swarm.neighbours), abs=1e-9)
    _, speed = temporal(data["/metrics/speed"], "Scalars:scalars")
    s = np.linalg.norm(traj.vel[k], axis=1)
    np.testing.assert_allclose(speed[k], [s.mean(), s.min(), s.max(), sc.mission.v_ref], atol=1e-9)
    _, distance = temporal(data["/metrics/distance"], "Scalars:scalars")
    dist = np.linalg.norm(traj.pos[k][:, None] - traj.pos[k][None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nearest = np.sort(dist, axis=1)[:, :min(sc.swarm.neighbours, len(dist) - 1)]
    np.testing.assert_allclose(distance[k], [nearest.mean(), nearest.min(), nearest.max(), sc.mission.d_ref],
                               atol=1e-9)
    _, clearance = temporal(data["/metrics/obstacle_clearance"], "Scalars:scalars")
    axis = np.linalg.norm(traj.pos[k][:, None, :2] - run.obstacles[None, :, :2], axis=-1)
    assert clearance[k][0] == pytest.approx((axis - run.obstacles[:, 2]).min(), abs=1e-9)

    # Solve times in ms, one value per commanded step.
    t_solve, solve = temporal(data["/solve_time/cf3"], "Scalars:scalars")
    np.testing.assert_allclose(t_solve, traj.t[:-1], atol=1e-9)
    np.testing.assert_allclose(np.ravel(solve), 1e3 * traj.extra["solve_time"][:-1, 2], rtol=1e-9)


def test_plans_violations_and_events_from_several_threads(flown, tmp_path):
    """One thread per drone, as Zenoh callbacks would call it; every tick's series still appears once.

    A barrier per tick keeps the threads within one tick of each other, as on the bus (the bridge
    publishes every state of tick k before it steps); within a tick the calls race freely.
    """
    run = load_run(flown)
    traj = run.trajectory
    steps, n = traj.pos.shape[:2]
    drones = [f"cf{i + 1}" for i in range(n)]
    sink = open_view("file", tmp_path)
    sink.world(run.scenario, run.obstacles, drones)

    tick = threading.Barrier(n)

    def feed(i: int) -> None:
        for k in range(steps):
            tick.wait(30)
            sink.state(drones[i], float(traj.t[k]), traj.pos[k, i], traj.vel[k, i])
            horizon = np.hstack([traj.pos[k:k + 11, i], traj.vel[k:k + 11, i]])
            sink.plan(drones[i], float(traj.t[k]), 0.1, horizon)
            violation = 0.02 if (i == 0 and 30 <= k < 35) else 0.0
            sink.telemetry(drones[i], float(traj.t[k]), 1e-3, 0, violation)

    threads = [threading.Thread(target=feed, args=(i,)) for i in range(n)]
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        sink.event(2.0, "orchestrator", "fault-kill", "cf2")
    finally:
        sink.close()
    data = read_rrd(tmp_path / RRD_NAME)
    t_order, order = temporal(data["/metrics/order"], "Scalars:scalars")
    np.testing.assert_allclose(t_order, traj.t, atol=1e-9)
    k = steps // 3
    assert order[k][0] == pytest.approx(order_at(traj.pos[k], traj.vel[k], run.scenario.swarm.neighbours), abs=1e-9)
    t_plan, plans = temporal(data["/drones/cf4/plan"], "LineStrips3D:strips")
    assert len(t_plan) == steps
    np.testing.assert_allclose(np.array(plans[k][0]), traj.pos[k:k + 11, 3], atol=1e-5)
    t_marker, markers = temporal(data["/drones/cf1/violation"], "Points3D:positions")
    marked = t_marker[[m is not None for m in markers]]
    assert len(marked) >= 5 and marked.min() == pytest.approx(traj.t[30]) and marked.max() <= traj.t[35] + 1e-9
    _, texts = temporal(data["/events"], "TextLog:text")
    texts = [t[0] if isinstance(t, list) else t for t in texts]
    assert sum("cf1: safety violation" in t for t in texts) == 1
    assert "orchestrator: fault-kill cf2" in texts


def test_live_without_display_falls_back_to_file(flown, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    sink = open_view("live", tmp_path)
    try:
        assert sink.mode == "file"
    finally:
        sink.close()
    assert "cannot open the native viewer" in capsys.readouterr().err
    assert (tmp_path / RRD_NAME).is_file()
    assert open_view("none", tmp_path) is None


def test_cli_view_builds_run_rrd_from_the_record(flown, tmp_path, env_with_repo):
    run_dir = copy_run(flown, tmp_path / "run")
    env = {k: v for k, v in env_with_repo.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([*SWARM, "view", str(run_dir)], capture_output=True, text=True, env=env,
                         timeout=60, check=True)
    assert f"wrote {run_dir / RRD_NAME}" in out.stderr
    data = read_rrd(run_dir / RRD_NAME)
    assert {"/drones/cf1/trail", "/metrics/order", "/world/obstacles"} <= set(data)
    again = subprocess.run([*SWARM, "view", str(run_dir), "--view", "live"], capture_output=True, text=True,
                           env=env, timeout=60, check=True)
    assert "cannot open the native viewer" in again.stderr and str(run_dir / RRD_NAME) in again.stderr


class _Relay:
    """A TCP relay to a local port that keeps every byte it forwards, in both directions."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.to_server, self.to_client = bytearray(), bytearray()
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
                upstream = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                return
            threading.Thread(target=self._pipe, args=(client, upstream, self.to_server), daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, client, self.to_client), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket, kept: bytearray) -> None:
        with src, dst:
            while True:
                try:
                    data = src.recv(65536)
                    if not data:
                        return
                    with self.lock:
                        kept.extend(data)
                    dst.sendall(data)
                except OSError:
                    return

    def seen(self) -> tuple[bytes, bytes]:
        with self.lock:
            return bytes(self.to_server), bytes(self.to_client)

    def close(self) -> None:
        self.server.close()


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install -y chromium) "
                                              "for the headless web-viewer check")
@pytest.mark.parametrize("source", ["bus-sink", "run.rrd"])
def test_web_viewer_page_loads_the_recording_in_headless_chromium(flown, tmp_path, source):
    """Serve a run with ``--view web`` and open the printed page in headless Chromium.

    ``bus-sink``: the sink the recorder feeds, here fed by ``log_trajectory``; ``run.rrd``: an
    existing recording served again, as ``swarm view runs/<id> --view web`` does.

    What is checked, and why it is honest: the page's wasm viewer runs only in the browser, so we
    watch what it fetches. A relay sits in front of the sink's gRPC port (the page's ``url``
    parameter is pointed at the relay; otherwise the printed address is used as is) and keeps every
    byte. We require that (1) the viewer, loaded from the sink's web port (the request's ``Origin``
    header), called the ``ReadMessages`` gRPC-web method, and (2) the bytes it received contain
    this recording's id and entity paths, the last-logged ones included: the page loaded, started
    the viewer, and streamed this recording. Rendering itself is not judged (Chromium falls back to
    software WebGL here). Both servers listen on loopback only, and both stop with ``close``.
    """
    run = load_run(flown)
    web_port = free_port()
    if source == "bus-sink":
        sink = open_view("web", None, web_port=web_port)
        log_trajectory(sink, run)
        sink.recording.flush()
    else:
        writer = open_view("file", tmp_path / "run")
        log_trajectory(writer, run)
        writer.close()
        sink = open_recording(tmp_path / "run" / RRD_NAME, "web", web_port)
    relay = browser = None
    try:
        assert sink.address.startswith(f"http://127.0.0.1:{web_port}/?url=")
        grpc_port = int(sink.address.split("%3A")[-1].split("%2F")[0])
        assert listening_addresses(web_port) == {"127.0.0.1"}  # nobody else on the network sees the run
        assert listening_addresses(grpc_port) == {"127.0.0.1"}
        relay = _Relay(grpc_port)
        page = sink.address.replace(quote(f":{grpc_port}/", safe=""), quote(f":{relay.port}/", safe=""))
        assert page != sink.address
        browser = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
             "--no-first-run", "--disable-extensions", "--window-size=1280,800",
             f"--user-data-dir={tmp_path / 'chromium'}", page],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        wanted = [sink.recording.get_recording_id().encode(), b"predictive_swarm", b"drones/cf1/trail",
                  b"world/obstacles", b"metrics/order", b"metrics/obstacle_clearance", b"solve_time/cf4"]
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and browser.poll() is None:
            request, received = relay.seen()
            if all(w in received for w in wanted):
                break
            time.sleep(0.25)
        request, received = relay.seen()
        assert b"/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages" in request
        assert f"Origin: http://127.0.0.1:{web_port}".encode() in request
        missing = [w.decode() for w in wanted if w not in received]
        assert not missing, f"the viewer received {len(received)} bytes without {missing}"
    finally:
        if browser is not None:
            os.killpg(browser.pid, signal.SIGTERM)
            try:
                browser.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(browser.pid, signal.SIGKILL)
                browser.wait(5)
        if relay is not None:
            relay.close()
        sink.close()
    assert listening_addresses(web_port) == set()  # the viewer's server went with the sink


def listening_addresses(port: int) -> set[str]:
    """The IPv4/IPv6 addresses with a TCP socket listening on ``port`` (Linux /proc/net)."""
    import ipaddress

    out = set()
    for table, width in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 16)):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(address)
                if width == 4:
                    raw = raw[::-1]
                else:  # four little-endian 32-bit words
                    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                ip = ipaddress.ip_address(raw)
                out.add(str(ip.ipv4_mapped or ip) if width == 16 else str(ip))
    return out


def test_a_replay_plays_from_its_start_and_every_drone_fits_the_solve_time_legend():
    """A finished run opens playing in a loop on the run's own clock (not frozen on its last frame);
    a live run has no time panel of its own and follows its newest data. The solve-time panel,
    with one legend entry per drone, is the tallest of the plots."""
    from orchestrator.view.rerun_view import view_blueprint

    replay = view_blueprint(replay=True)
    panel = replay.time_panel
    assert (panel.timeline, panel.play_state, panel.loop_mode) == (TIMELINE, "playing", "all")
    assert not hasattr(view_blueprint(), "time_panel")
    plots = replay.root_container.contents[1]
    names = [view.name for view in plots.contents]
    assert names[-1] == "Solve time (ms)" and max(plots.row_shares) == plots.row_shares[-1]
    assert plots.row_shares.count(max(plots.row_shares)) == 1


@pytest.mark.parametrize("name", ["forest-a", "forest-b", "forest-c", "small-forest"])
def test_names_at_the_start_are_apart_and_clear_of_the_drones_and_the_arrival_label(name):
    """The five drones of a forest start in a 1 m cube seen from some 11 m, the three of
    small-forest 0.5 m to 1 m apart: their names still stand apart (in a row above them), cover no
    drone and not the arrival plane's label, on the screen of the view as it opens at 1600 x 860;
    each hangs from a leader that starts at its own lower edge and stays short."""
    sc = load_scenario(name)
    view, arrival = LabelView(framed(sc)), arrival_label_point(sc)
    names = [f"cf{i + 1}" for i in range(sc.swarm.n_agents)]
    for seed in range(8):
        start = make_world(sc, seed).start
        anchors, feet = label_layout(view, start, names, sc.swarm.drone_radius, [(arrival, ARRIVAL_LABEL)])
        assert_names_readable(view, start, anchors, names, sc.swarm.drone_radius, arrival, f"{name} seed {seed}")
        boxes, (foot_px, _) = label_boxes(view, anchors, names), view.project(feet)
        np.testing.assert_allclose(foot_px, np.column_stack([boxes[:, :2].mean(axis=1), boxes[:, 2]]), atol=1e-6)
        reach = np.linalg.norm(foot_px - view.project(start)[0], axis=1)
        assert reach.max() < 150.0, f"{name} seed {seed}: a name {reach.max():.0f} px from its drone"


def test_a_name_with_room_sits_just_above_its_drone_and_a_crowd_of_names_stays_above_theirs():
    """Laid out only where needed: a drone alone has its name straight above it; beyond
    ``_LAYOUT_MAX_DRONES`` drones (a row of names would outgrow the view) every name stays there."""
    sc = load_scenario("forest-b")
    view = LabelView(framed(sc))
    lone = np.array([[2.0, 5.0, 1.5], [6.0, 2.0, 1.5]])
    anchors, feet = label_layout(view, lone, ["cf1", "cf2"], 0.1)
    (drone_px, depth), (foot_px, _) = view.project(lone), view.project(feet)
    np.testing.assert_allclose(foot_px[:, 0], drone_px[:, 0], atol=1e-6)
    np.testing.assert_allclose(foot_px[:, 1], drone_px[:, 1] + _FOCAL_PX * 0.1 / depth + _LABEL_GAP_PX, atol=1e-6)
    n = _LAYOUT_MAX_DRONES + 1
    crowd = np.array(sc.start_center) + np.linspace(-0.05, 0.05, n)[:, None]
    anchors, feet = label_layout(view, crowd, [f"cf{i + 1}" for i in range(n)], 0.1)
    np.testing.assert_allclose(view.project(feet)[0][:, 0], view.project(crowd)[0][:, 0], atol=1e-6)


def test_the_solve_time_legend_sits_before_the_flight_where_no_series_is():
    """Inside the plots every corner covered data (in the lower right, the solve times' bulk and
    the end of each flight). Every time axis starts ``lead`` before the flight, aligned; the one
    legend left, the solve times' (one entry per drone), sits in that strip; the other plots name
    their series in their titles. The strip is 0.3 of the expected flight time."""
    import rerun.blueprint as rrb

    from orchestrator.view.rerun_view import view_blueprint

    plots = view_blueprint(replay=True, lead=6.3).root_container.contents[1].contents
    for view in plots:
        (time_range,) = view.properties["TimeAxis"].view_range.as_arrow_array().to_pylist()
        assert time_range == {"start": -6_300_000_000, "end": None}, view.name
        legend = view.properties["PlotLegend"]
        visible = legend.visible.as_arrow_array().to_pylist() == [True]
        assert visible == (view.name == "Solve time (ms)"), view.name
        assert legend.corner.as_arrow_array().to_pylist() == [rrb.components.Corner2D.LeftTop.value]
    assert [view.name for view in plots][:2] == ["Inter-agent distance (m): mean, min/max, d_ref",
                                                 "Speed (m/s): mean, min/max, v_ref"]
    assert legend_lead(load_scenario("forest-b")) == pytest.approx(0.3 * (10.0 + 0.5) / 0.5)
    small = load_scenario("small-forest")
    assert legend_lead(small) == pytest.approx(0.3 * (3.0 - np.mean([-0.6, -0.6, -0.1])) / 0.6)


def test_a_served_run_rrd_gets_the_runs_camera_and_time_axes(flown, tmp_path):
    """``swarm view runs/<id> --view web`` forwards the file's recording alone (not its blueprints):
    it sends the blueprint ``world`` would, from the run's scenario.toml (it had opened on the
    default camera, fitted to the data, and without the legend's strip)."""
    from orchestrator.view.rerun_view import _run_blueprint

    blueprint = _run_blueprint(flown / "scenario.toml")
    swarm_view = blueprint.root_container.contents[0].contents[0]
    assert "EyeControls3D" in swarm_view.properties
    (time_range,) = blueprint.root_container.contents[1].contents[-1].properties["TimeAxis"].view_range \
        .as_arrow_array().to_pylist()
    assert time_range["start"] == pytest.approx(-legend_lead(load_run(flown).scenario) * 1e9, abs=1)
    assert _run_blueprint(tmp_path / "scenario.toml") is None


def test_the_camera_frames_the_region_from_outside_it_whatever_the_drones_do():
    """Fixed on the region (not fitted to the data: a drone lost 19 m away had shrunk the forest to
    a dot): it looks 40 % of the way into the region from before its near edge, beside it and above it."""
    from orchestrator.view.rerun_view import _camera, view_blueprint

    region = scenario_from_toml("[region]\nx_min = -3.0\ny_min = 2.0\nlength = 8.0\nwidth = 6.0\n").region
    eye = _camera(region)
    (position,), (target,) = eye.position.as_arrow_array().to_pylist(), eye.look_target.as_arrow_array().to_pylist()
    assert target == pytest.approx([-3.0 + 0.4 * 8.0, 5.0, (region.z_min + region.z_max) / 2])
    assert position[0] < region.x_min and position[1] < region.y_min and position[2] > region.z_max
    swarm_view = view_blueprint(region=region).root_container.contents[0].contents[0]
    assert "EyeControls3D" in swarm_view.properties
    assert "EyeControls3D" not in view_blueprint().root_container.contents[0].contents[0].properties


def test_the_camera_frames_the_start_area_with_the_region():
    """The drones start upstream of the forest: the framed box reaches back to the start box's
    near edge (or to the first explicit position), and no further than the region elsewhere."""
    from orchestrator.view.rerun_view import _camera, framed

    boxed = scenario_from_toml("[start]\nkind = \"box\"\ncenter = [-0.5, 5.0, 1.75]\nsize = [1.0, 1.0, 1.0]\n")
    frame = framed(boxed)
    assert (frame.x_min, frame.x_max) == pytest.approx((-1.0, boxed.region.x_max))
    assert (frame.y_min, frame.y_max) == (boxed.region.y_min, boxed.region.y_max)
    (target,) = _camera(frame).look_target.as_arrow_array().to_pylist()
    assert target[0] == pytest.approx(-1.0 + 0.4 * (boxed.region.x_max + 1.0))
    explicit = scenario_from_toml("[swarm]\nn_agents = 2\n[start]\nkind = \"explicit\"\n"
                                  "positions = [[-2.0, 1.0, 1.0], [-1.0, 3.0, 1.0]]\n")
    frame = framed(explicit)
    assert (frame.x_min, frame.y_min) == (-2.0, explicit.region.y_min)
    assert frame.x_max == explicit.region.x_max and frame.z_max == explicit.region.z_max


def children_of(pid: int) -> list[int]:
    """The PIDs whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGKILL])
def test_a_killed_web_view_takes_its_viewer_server_with_it(flown, tmp_path, env_with_repo, sig):
    """``swarm view --view web`` serves until Ctrl-C; killed (or its terminal closed) instead, it
    still stops the viewer's server, which runs in a session of its own (found left over: four
    `rerun --serve-web` processes after their `swarm view` had been killed). SIGTERM and SIGHUP
    end it as Ctrl-C does; after a SIGKILL the server notices its parent's pipe close."""
    from test_emulator import wait_until

    run_dir = copy_run(flown, tmp_path / "run")
    web_port = free_port()
    proc = subprocess.Popen([*SWARM, "view", str(run_dir), "--view", "web", "--web-port", str(web_port)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env_with_repo,
                            start_new_session=True)
    servers: list[int] = []
    try:
        for line in proc.stderr:
            if "keeps serving" in line:
                break
        assert listening_addresses(web_port) == {"127.0.0.1"}
        servers = children_of(proc.pid)
        assert servers, "no viewer server process under swarm view"
        proc.send_signal(sig)
        assert proc.wait(30) == (-signal.SIGKILL if sig == signal.SIGKILL else 0)
        wait_until(lambda: listening_addresses(web_port) == set(), 10.0, "the viewer's server to stop")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for pid in servers:  # (only if the test failed: a server left behind)
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
