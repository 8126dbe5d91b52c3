"""One Crazyflie over cflib: connect with a timeout, configure, stream, and count what was sent.

cflib's ``SyncCrazyflie.open_link`` has no timeout of its own, so the link is opened with the
asynchronous API and waited for. Radios in the field (``radio://``), the emulator over
``udp://``: the code is the same.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

log = logging.getLogger("swarm.radio")

# Parameters the bridge sets after connecting (name -> value), in this order.
FLIGHT_PARAMS = (
    ("stabilizer.estimator", "2"),  # extended Kalman filter: fuses the mocap positions
    ("commander.enHighLevel", "1"),  # high-level commander for take-off and landing
)
IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)  # the swarm flies yaw-fixed
NO_DRIVER = "No driver found"  # cflib's connection_failed message when no driver takes the URI


class LinkError(RuntimeError):
    """A Crazyflie that cannot be reached or configured."""


class CrazyflieLink:
    """A cflib ``Crazyflie`` with the few calls the bridge needs, each one counted."""

    def __init__(self, drone: str, uri: str) -> None:
        from cflib.crazyflie import Crazyflie

        self.drone, self.uri = drone, uri
        self.cf = Crazyflie(rw_cache=None)
        self.connected = threading.Event()
        self.lost = threading.Event()
        self.error = ""
        self.attempts = 0  # links opened by the last connect()
        self.sent = 0
        self.latency_ms = -1.0
        self.link_quality = -1.0
        self.closed = False  # by close(): no longer a loss
        self.cf.fully_connected.add_callback(lambda uri: self.connected.set())
        self.cf.connection_failed.add_callback(self._on_failure)
        self.cf.connection_lost.add_callback(self._on_failure)
        self.cf.link_statistics.latency_updated.add_callback(self._on_latency)
        self.cf.link_statistics.link_quality_updated.add_callback(self._on_quality)
        for callback in list(self.cf.disconnected.callbacks):  # cflib's own: stops the statistics, waiting
            if getattr(callback, "__name__", "") == "<lambda>" and "link_statistics" in callback.__code__.co_names:
                self.cf.disconnected.remove_callback(callback)
        self.cf.disconnected.add_callback(self._stop_statistics_without_waiting)

    def _stop_statistics_without_waiting(self, uri: str) -> None:
        """Stop cflib's link statistics from a thread of its own. cflib stops them on a disconnect
        by joining its ping thread; when the disconnect comes from a send that failed (a link error
        raised inside ``Crazyflie.send_packet``, under its send lock), that ping thread waits on the
        same lock, and the join never returns: the drone's loop and ``close_link`` both hung (CI,
        2026-12-17). From a thread of its own, the join waits only until the failed send is done.
        (A reconnect at that moment may leave the latency figure stale; nothing else depends on it.)"""
        threading.Thread(target=self.cf.link_statistics.stop, name=f"{self.drone}-statistics-stop",
                         daemon=True).start()

    def _on_failure(self, uri: str, message: str) -> None:
        self.error = message
        self.lost.set()

    @property
    def is_lost(self) -> bool:
        """The link failed: cflib said so, or dropped its driver without saying. (A send that fails
        on cflib's own ping thread makes cflib stop that thread from itself, which raises, and its
        ``connection_lost`` never comes; its driver is gone all the same.)"""
        return self.lost.is_set() or (self.connected.is_set() and self.cf.link is None and not self.closed)

    def _on_latency(self, value: float) -> None:
        self.latency_ms = float(value)

    def _on_quality(self, value: float) -> None:
        self.link_quality = float(value)

    def connect(self, timeout: float, retry_every: float = 0.25) -> None:
        """Open the link and wait until cflib has the TOCs (fully connected); LinkError if not
        within ``timeout`` s. A link that fails early (a drone still booting, an emulator not yet
        listening: "connection refused"; a Crazyradio plugged in late) is opened again every
        ``retry_every`` s until then; a URI that no cflib driver takes fails at once."""
        deadline = time.monotonic() + timeout
        self.attempts = attempts = 0
        while True:
            self.attempts = attempts = attempts + 1
            self.lost.clear()
            self.connected.clear()
            self.error = ""
            try:
                self.cf.open_link(self.uri)
            except Exception as exc:  # cflib raises several types for a bad URI or a missing radio
                raise LinkError(f"{self.drone} ({self.uri}): {exc}") from None
            if self.lost.is_set() and NO_DRIVER in self.error:  # a URI no driver takes: trying again cannot help
                raise LinkError(f"{self.drone} ({self.uri}): {self.error}")
            while not self.connected.is_set() and not self.lost.is_set() and time.monotonic() < deadline:
                self.connected.wait(min(0.05, max(0.0, deadline - time.monotonic())))
            if self.connected.is_set() and not self.lost.is_set():
                if attempts > 1:
                    log.info("%s: connected at attempt %d", self.drone, attempts)
                return
            if not self.lost.is_set() or time.monotonic() + retry_every >= deadline:
                self.close()  # (a failed link cflib has closed already; this joins its reader: ~1 s)
            if time.monotonic() + retry_every >= deadline:
                raise LinkError(f"{self.drone} ({self.uri}): not connected after {timeout:.0f} s"
                                f" ({attempts} attempt{'s' if attempts > 1 else ''})"
                                + (f": {self.error}" if self.error else ""))
            log.info("%s: link failed (%s); trying again", self.drone, self.error or "no answer")
            time.sleep(retry_every)

    def configure(self) -> None:
        """Kalman estimator and high-level commander; then arm. LinkError (link closed) if refused."""
        try:
            for name, value in FLIGHT_PARAMS:
                self._set(name, value)
            self.cf.supervisor.send_arming_request(True)
            self.sent += 1
        except LinkError:
            self.close()
            raise

    def reset_estimator(self, pos: np.ndarray) -> None:
        """Restart the Kalman filter at the mocap position (it then fuses the streamed positions)."""
        for axis, value in zip("XYZ", pos):
            self._set(f"kalman.initial{axis}", f"{float(value):.4f}")
        self._set("kalman.resetEstimation", "1")
        self._set("kalman.resetEstimation", "0")

    def _set(self, name: str, value: str) -> None:
        try:
            self.cf.param.set_value(name, value)
        except Exception as exc:  # KeyError, AttributeError, ValueError... from cflib's param layer
            raise LinkError(f"{self.drone}: cannot set {name}: {exc}") from None
        self.sent += 1

    # --- streaming (called from the bridge's loop) --------------------------------------
    def send_position(self, pos: np.ndarray) -> None:
        """The mocap position, for the on-board estimator."""
        self.cf.extpos.send_extpos(float(pos[0]), float(pos[1]), float(pos[2]))
        self.sent += 1

    def send_full_state(self, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> None:
        self.cf.commander.send_full_state_setpoint(list(map(float, pos)), list(map(float, vel)),
                                                   list(map(float, acc)), IDENTITY_QUAT, 0.0, 0.0, 0.0)
        self.sent += 1

    # --- phases ---------------------------------------------------------------------------
    def takeoff(self, height: float, duration: float) -> None:
        self.cf.high_level_commander.takeoff(height, duration)
        self.sent += 1

    def hand_back(self) -> None:
        """Low-level setpoints end (the last stays valid 100 ms): a go_to or land must follow."""
        self.cf.commander.send_notify_setpoint_stop(100)
        self.sent += 1

    def go_to(self, pos: np.ndarray, duration: float) -> None:
        self.cf.high_level_commander.go_to(float(pos[0]), float(pos[1]), float(pos[2]), 0.0, duration)
        self.sent += 1

    def land(self, height: float, duration: float) -> None:
        self.cf.high_level_commander.land(height, duration)
        self.sent += 1

    def motors_off(self) -> None:
        """After landing: end the high-level trajectory, motors off."""
        self.cf.high_level_commander.stop()
        self.sent += 1

    def emergency_stop(self) -> None:
        """Motors off now (supervisor emergency stop, then a stop setpoint as a second path)."""
        self.cf.supervisor.send_emergency_stop()
        self.cf.commander.send_stop_setpoint()
        self.sent += 2

    def close(self) -> None:
        self.closed = True
        try:
            self.cf.close_link()
        except Exception as exc:  # closing a half-open link must not mask the original problem
            log.warning("%s: close_link: %s", self.drone, exc)
