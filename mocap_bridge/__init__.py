"""Motion-capture bridge: rigid-body positions in, the drones' ``State`` messages out (docs/mocap.md).

* ``sources.py``: where frames come from, behind one interface (``FrameSource`` yielding
  ``BodyFrame(name, t, pos)``): ``Pose`` messages on the bus, or any ``motioncapture`` system.
* ``filter.py``: one body's estimate. Velocity is the finite difference of accepted positions
  through a first-order low-pass, ``v += (1 - exp(-dt / tau)) (dp / dt - v)`` with
  ``tau = 1 / (2 pi cutoff)`` and ``dt`` each frame's own interval (first frame: velocity 0).
  Jumps faster than ``max_speed`` are rejected; ``reinit_after`` agreeing ones in a row restart
  the track there; a body without an accepted frame for ``timeout`` s is lost until seen again.
* ``bridge.py``: ``MocapBridge(config, bus, swarm_id)``: maps bodies to drones, publishes States
  at ``rate`` (tick = control step), body-lost / body-recovered events and ``MocapStatus``.
* ``cli.py``: ``swarm mocap``.
"""
