"""Where rigid-body positions come from: one small interface, one class per kind of source.

A source yields ``BodyFrame(name, t, pos)``: a rigid body's name in the mocap system, a time
stamp in seconds on the source's own clock (only differences matter; it must increase per
body) and the position in metres, world frame. To add a source, subclass ``FrameSource``
(``open``, ``frames``, ``close``) and add it to ``make_source``.

* ``BusPoseSource``: ``swarm_common.wire.Pose`` messages on ``swarm/<id>/mocap/*`` (the
  Crazyflie emulator, or any other program that publishes poses); ``t`` is ``Pose.t``.
* ``MotionCaptureSource``: any system of the ``motioncapture`` package (libmotioncapture):
  OptiTrack, Vicon, Qualisys, VRPN, and its ``mock`` (static bodies given as
  ``rigid_bodies = "name(x,y,z,qw,qx,qy,qz);..."``, 100 Hz unless ``frequency`` says
  otherwise); ``t`` is the local monotonic clock when the frame arrived.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Iterator, Mapping

import numpy as np
import zenoh

from swarm_common.bus import BadMessages, subscribe
from swarm_common.wire import Keys, Pose

log = logging.getLogger("swarm.mocap")

# The ``type`` names motioncapture.connect knows (whether a given wheel was built with each
# system is up to that wheel: an absent one fails at connect with "Unknown motion capture type").
MOTIONCAPTURE_TYPES = ("optitrack", "optitrack_closed_source", "vicon", "qualisys", "vrpn", "mock")
SOURCES = ("bus", *MOTIONCAPTURE_TYPES)


@dataclass(frozen=True)
class BodyFrame:
    """One rigid body in one frame: its mocap name, source time stamp (s) and position (m)."""

    name: str
    t: float
    pos: np.ndarray


class FrameSource(ABC):
    """A stream of rigid-body frames, read by the bridge in its own thread."""

    description: str = ""

    def open(self) -> None:
        """Connect; raise RuntimeError with a readable message if the source is unreachable."""

    @abstractmethod
    def frames(self, stop: threading.Event) -> Iterator[BodyFrame]:
        """Yield frames as they arrive until ``stop`` is set; may raise on a broken connection."""

    def close(self) -> None:
        """Release the connection (safe to call twice)."""


class BusPoseSource(FrameSource):
    """Raw ``Pose`` messages from the bus; bad payloads are counted in ``bad``, never raised."""

    def __init__(self, session: zenoh.Session, keys: Keys, bad: BadMessages, queue_size: int = 256) -> None:
        self.session, self.keys, self.bad = session, keys, bad
        self.description = f"poses on {keys.mocap()}"
        self.queue: queue.Queue[BodyFrame] = queue.Queue(maxsize=queue_size)
        self.dropped = 0  # oldest frames dropped because the bridge fell behind by queue_size frames
        self._subscriber = None

    def open(self) -> None:
        self._subscriber = subscribe(self.session, self.keys.mocap("*"), Pose, self._on_pose, self.bad)

    def _on_pose(self, msg: Pose, key: str) -> None:
        """Queue the pose; a bridge that falls behind loses the oldest poses, never the newest
        (a short queue: positions that wait long would go out as current ones)."""
        frame = BodyFrame(msg.name, msg.t, msg.pos)
        while True:
            try:
                self.queue.put_nowait(frame)
                return
            except queue.Full:
                try:
                    self.queue.get_nowait()
                except queue.Empty:
                    continue
                self.dropped += 1
                if self.dropped <= 3 or self.dropped % 1000 == 0:
                    log.warning("mocap: bridge behind, dropped the oldest pose (#%d)", self.dropped)

    def frames(self, stop: threading.Event) -> Iterator[BodyFrame]:
        while not stop.is_set():
            try:
                yield self.queue.get(timeout=0.1)  # the timeout only bounds how late ``stop`` is noticed
            except queue.Empty:
                continue

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None


class MotionCaptureSource(FrameSource):
    """A motion-capture system through the ``motioncapture`` package (blocking reads, GIL released)."""

    def __init__(self, system: str, host: str, options: Mapping[str, str] | None = None) -> None:
        if system not in MOTIONCAPTURE_TYPES:
            raise ValueError(f"unknown motion-capture system {system!r}; one of {', '.join(MOTIONCAPTURE_TYPES)}")
        self.system, self.host = system, host
        self.options = {"hostname": host, **(options or {})}
        self.description = f"{system} at {host}" if system != "mock" else "motioncapture mock"
        self._mocap = None

    def open(self) -> None:
        import motioncapture

        try:
            self._mocap = motioncapture.connect(self.system, dict(self.options))
        except Exception as exc:  # the bindings raise RuntimeError, or whatever the vendor SDK throws
            raise RuntimeError(f"motioncapture {getattr(motioncapture, '__version__', '')}: cannot connect to "
                               f"{self.description}: {type(exc).__name__}: {exc}") from None

    def frames(self, stop: threading.Event) -> Iterator[BodyFrame]:
        if self._mocap is None:  # reconnect after a broken connection
            self.open()
        mocap = self._mocap
        while not stop.is_set():
            try:
                mocap.waitForNextFrame()
                t = time.monotonic()
                bodies = list(mocap.rigidBodies.items())
            except Exception:
                self._mocap = None
                raise
            for name, body in bodies:
                yield BodyFrame(str(name), t, np.array(body.position, dtype=float))

    def close(self) -> None:
        self._mocap = None  # the bindings disconnect when the object is collected


def make_source(kind: str, session: zenoh.Session, keys: Keys, bad: BadMessages, host: str = "localhost",
                options: Mapping[str, str] | None = None) -> FrameSource:
    """The source named ``kind`` (one of ``SOURCES``)."""
    if kind == "bus":
        return BusPoseSource(session, keys, bad)
    if kind in MOTIONCAPTURE_TYPES:
        return MotionCaptureSource(kind, host, options)
    raise ValueError(f"unknown mocap source {kind!r}; one of {', '.join(SOURCES)}")
