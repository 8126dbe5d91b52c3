"""What flies under the emulated firmware (``swarm emulator --physics``, docs/emulator.md).

``point-mass`` (default, light): the firmware's setpoint drives a critically damped point mass
(``flight_model.tracking_acceleration``). ``crazyflow``: each drone is a crazyflow Crazyflie 2.x
(``simulator/crazyflow.py``; JAX and MuJoCo on the CPU, ``pip install -e '.[physics]'``) under
crazyflow's port of the firmware's Mellinger controller, fed the full-state setpoint the emulated
commander selected: attitude, thrust limits, motor lag and the controller's own tracking error
come with it.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from typing import Callable, Protocol, Sequence

import numpy as np

from simulator.crazyflow import BLOCK, DEFAULT_CRAZYFLOW_DRONE, CrazyflowFleet, full_state, tilt_of, yaw_of
from simulator.emulator.firmware import G, ControlTarget, DroneModel
from swarm_common.schema import ConfigError

PHYSICS = ("point-mass", "crazyflow")
MAX_TICK = 0.05  # s: the most one tick flies; a stall beyond is lost (the record's "behind")


Unlocked = Callable[[], AbstractContextManager]


class Plant(Protocol):
    def advance(self, models: Sequence[DroneModel], t: float, dt: float, unlocked: Unlocked = nullcontext) -> None:
        """Fly every drone from t - dt to t under the setpoint its firmware selects at t.

        Called under the emulator's lock; a plant whose physics takes milliseconds runs it inside
        ``unlocked()``, where the emulator releases that lock, so packets keep being handled
        meanwhile (held, a crazyflow step made setpoints reach the drones up to 0.98 s late)."""


class PointMassPlant:
    """Each drone a point mass under the emulated position controller (``DroneModel.step``)."""

    def advance(self, models: Sequence[DroneModel], t: float, dt: float, unlocked: Unlocked = nullcontext) -> None:
        for model in models:
            model.step(t, dt)


def full_state_command(ref: ControlTarget, pos: np.ndarray, vel: np.ndarray, yaw: float) -> np.ndarray:
    """crazyflow's state command for ``ref`` (``simulator.crazyflow.full_state``).

    Axes the firmware does not hold in position (velocity, acceleration or level modes) get the
    drone's own position, and its own velocity where velocity is free too, so the Mellinger
    controller sees no error there; a level axis gets no acceleration."""
    p, v, a = np.zeros(3), np.zeros(3), np.zeros(3)
    for axes, mode in ((slice(0, 2), ref.xy), (slice(2, 3), ref.z)):
        p[axes] = ref.pos[axes] if mode == "pos" else pos[axes]
        v[axes] = ref.vel[axes] if mode in ("pos", "vel") else vel[axes]
        a[axes] = ref.acc[axes] if mode in ("pos", "vel", "acc") else 0.0
    heading = ref.yaw if ref.yaw is not None else yaw
    return full_state(p, v, a, heading, ref.yawrate if ref.yaw is None else 0.0)


class CrazyflowPlant:
    """Every drone a crazyflow Crazyflie (``CrazyflowFleet``), stepped in blocks of 10 ms on a
    clock of its own that follows the emulator's (a late tick is caught up, at most 50 ms). A
    drone whose motors are off is not flown by crazyflow: it falls (or rests) as a point mass,
    and crazyflow's copy of it is held there, level and still."""

    MAX_CATCH_UP = round(MAX_TICK / BLOCK)

    def __init__(self, starts: Sequence[tuple[float, float]], drone: str = DEFAULT_CRAZYFLOW_DRONE) -> None:
        start = np.zeros((len(starts), 3))
        start[:, :2] = np.asarray(starts, dtype=float)
        self.fleet = CrazyflowFleet(start, drone)
        self.clock: float | None = None
        self.held: dict[int, tuple[tuple[float, ...], tuple[float, ...]]] = {}  # drone -> where crazyflow holds it

    def advance(self, models: Sequence[DroneModel], t: float, dt: float, unlocked: Unlocked = nullcontext) -> None:
        refs = [model.update(t) for model in models]
        was_airborne = [model.airborne for model in models]
        flying = np.array([model.motors and ref is not None for model, ref in zip(models, refs)])
        old_vel = np.array([model.vel for model in models])
        for i, (model, ref) in enumerate(zip(models, refs)):
            if flying[i]:
                self.fleet.command(i, full_state_command(ref, model.pos, model.vel, model.yaw))
        if self.clock is None:
            self.clock = t - dt
        blocks = 0
        while self.clock + (blocks + 1) * BLOCK <= t + 1e-9 and blocks < self.MAX_CATCH_UP:
            blocks += 1
        self.clock = max(self.clock + blocks * BLOCK, t - BLOCK)  # past the catch-up: drop the rest
        if blocks == 0:
            return
        with unlocked():
            pos, vel, quat = self.fleet.fly(blocks)
        flown = blocks * BLOCK
        held_pos, held_vel = np.zeros((len(models), 3)), np.zeros((len(models), 3))
        flying &= np.array([model.motors for model in models])  # (an emergency stop handled meanwhile cuts now)
        for i, model in enumerate(models):
            if flying[i]:
                model.yaw, model.tilt = yaw_of(quat[i]), tilt_of(quat[i])
                model.flight_time += flown
                model.settle(pos[i].copy(), vel[i].copy(), (vel[i] - old_vel[i]) / flown, was_airborne[i])
            else:  # motors off: a point mass under gravity, crazyflow's copy held with it
                acc = np.array([0.0, 0.0, -G])
                new_vel = model.vel + acc * flown
                model.settle(model.pos + new_vel * flown, new_vel, acc, was_airborne[i])
                self.fleet.command(i, full_state(model.pos, np.zeros(3), np.zeros(3)))
            held_pos[i], held_vel[i] = model.pos, model.vel
        moved = np.zeros(len(models), dtype=bool)  # (placing costs milliseconds: only when it changed)
        for i in np.flatnonzero(~flying):
            where = (tuple(held_pos[i]), tuple(held_vel[i]))
            moved[i] = self.held.get(i) != where
            self.held[i] = where
        for i in np.flatnonzero(flying):
            self.held.pop(int(i), None)
        if moved.any():
            self.fleet.place(held_pos, held_vel, moved)


def make_plant(physics: str, starts: Sequence[tuple[float, float]], drone: str = DEFAULT_CRAZYFLOW_DRONE) -> Plant:
    """The plant named by ``--physics``."""
    if physics == "point-mass":
        return PointMassPlant()
    if physics == "crazyflow":
        return CrazyflowPlant(starts, drone)
    raise ConfigError(f"--physics {physics!r}: one of {', '.join(PHYSICS)}")
