"""What flies under the emulated firmware (``swarm emulator --physics``, docs/emulator.md).

``point-mass`` (default, light): the firmware's setpoint drives a critically damped point mass
(``flight_model.tracking_acceleration``). ``crazyflow``: each drone is a Crazyflie 2.x of the
crazyflow library (identified model ``cf2x_L250`` by default; JAX and MuJoCo on the CPU,
``pip install -e '.[physics]'``) under crazyflow's port of the firmware's Mellinger controller,
fed the full-state setpoint the emulated commander selected: attitude, thrust limits, motor lag
and the controller's own tracking error come with it.
"""

from __future__ import annotations

import math
import os
from typing import Protocol, Sequence

import numpy as np

from simulator.emulator.firmware import G, ControlTarget, DroneModel
from swarm_common.schema import ConfigError

PHYSICS = ("point-mass", "crazyflow")
CRAZYFLOW_DRONES = ("cf2x_L250", "cf2x_P250", "cf2x_T350", "cf21B_500")
DEFAULT_CRAZYFLOW_DRONE = "cf2x_L250"  # a stock Crazyflie 2.1 with the 250 mAh battery


class Plant(Protocol):
    def advance(self, models: Sequence[DroneModel], t: float, dt: float) -> None:
        """Fly every drone from t - dt to t under the setpoint its firmware selects at t."""


class PointMassPlant:
    """Each drone a point mass under the emulated position controller (``DroneModel.step``)."""

    def advance(self, models: Sequence[DroneModel], t: float, dt: float) -> None:
        for model in models:
            model.step(t, dt)


def full_state_command(ref: ControlTarget, pos: np.ndarray, vel: np.ndarray, yaw: float) -> np.ndarray:
    """crazyflow's 16-number state command [pos, vel, acc, quat xyzw, body rates] for ``ref``.

    Axes the firmware does not hold in position (velocity, acceleration or level modes) get the
    drone's own position, and its own velocity where velocity is free too, so the Mellinger
    controller sees no error there; a level axis gets no acceleration."""
    cmd = np.zeros(16)
    for axes, mode in ((slice(0, 2), ref.xy), (slice(2, 3), ref.z)):
        cmd[0:3][axes] = ref.pos[axes] if mode == "pos" else pos[axes]
        cmd[3:6][axes] = ref.vel[axes] if mode in ("pos", "vel") else vel[axes]
        cmd[6:9][axes] = ref.acc[axes] if mode in ("pos", "vel", "acc") else 0.0
    heading = ref.yaw if ref.yaw is not None else yaw
    cmd[9:13] = (0.0, 0.0, math.sin(heading / 2.0), math.cos(heading / 2.0))  # never all-zero: NaN in crazyflow
    cmd[15] = ref.yawrate if ref.yaw is None else 0.0
    return cmd


def yaw_of(quat_xyzw: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in quat_xyzw)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class CrazyflowPlant:
    """Every drone a crazyflow Crazyflie in one batched simulation: 500 Hz dynamics, the Mellinger
    state controller at 100 Hz, stepped in blocks of 10 ms on a clock of its own that follows
    the emulator's (a late tick is caught up, at most 50 ms). A drone whose motors are off is not
    flown by crazyflow: it falls (or rests) as a point mass, and crazyflow's copy of it is held
    there, level and still, with its controller's integrators cleared."""

    FREQ = 500
    BLOCK = 0.01  # s per call: 5 dynamics steps, one state-controller update
    MAX_CATCH_UP = 5

    def __init__(self, starts: Sequence[tuple[float, float]], drone: str = DEFAULT_CRAZYFLOW_DRONE) -> None:
        if drone not in CRAZYFLOW_DRONES:
            raise ConfigError(f"crazyflow drone {drone!r}: one of {', '.join(CRAZYFLOW_DRONES)}")
        # Small arrays: XLA's thread pools only contend with the bus processes for the cores.
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
        try:
            import jax.numpy as jnp
            from crazyflow.control import Control
            from crazyflow.drones import Drone
            from crazyflow.sim import Sim
        except ImportError as exc:
            raise ConfigError(f"--physics crazyflow needs the physics extra: pip install -e '.[physics]' "
                              f"({type(exc).__name__}: {exc})") from None
        self.jnp = jnp
        self.n = len(starts)
        self.sim = Sim(n_drones=self.n, control=Control.state, drone=Drone(drone), freq=self.FREQ,
                       state_freq=100, attitude_freq=500)
        self.sim.reset()
        pos = np.zeros((1, self.n, 3))
        pos[0, :, :2] = np.asarray(starts, dtype=float)
        self._set_states(pos, np.zeros((1, self.n, 3)), np.ones(self.n, dtype=bool))
        self.cmd = np.zeros((1, self.n, 16))
        self.cmd[..., 0:3] = pos
        self.cmd[..., 12] = 1.0
        self.clock: float | None = None
        self.drone = drone
        self._block()  # compiles the step now (seconds), not at the first tick

    def _set_states(self, pos: np.ndarray, vel: np.ndarray, which: np.ndarray) -> None:
        """Put drones ``which`` (bool, n) at ``pos``/``vel`` (1, n, 3), level, still, integrators cleared."""
        jnp, data = self.jnp, self.sim.data
        mask = jnp.asarray(which)[None, :, None]
        states = data.states
        level = jnp.zeros_like(states.quat).at[..., 3].set(1.0)
        states = states.replace(pos=jnp.where(mask, jnp.asarray(pos), states.pos),
                                vel=jnp.where(mask, jnp.asarray(vel), states.vel),
                                quat=jnp.where(mask, level, states.quat),
                                ang_vel=jnp.where(mask, 0.0, states.ang_vel))
        controls = data.controls
        state_ctrl = controls.state.replace(pos_err_i=jnp.where(mask, 0.0, controls.state.pos_err_i))
        attitude = controls.attitude
        if hasattr(attitude, "r_int_error"):
            attitude = attitude.replace(r_int_error=jnp.where(mask, 0.0, attitude.r_int_error))
        self.sim.data = data.replace(states=states, controls=controls.replace(state=state_ctrl, attitude=attitude))

    def _block(self) -> None:
        self.sim.state_control(self.cmd)
        self.sim.step(int(round(self.BLOCK * self.FREQ)))

    def advance(self, models: Sequence[DroneModel], t: float, dt: float) -> None:
        refs = [model.update(t) for model in models]
        was_airborne = [model.airborne for model in models]
        flying = np.array([model.motors and ref is not None for model, ref in zip(models, refs)])
        old_vel = np.array([model.vel for model in models])
        for i, (model, ref) in enumerate(zip(models, refs)):
            if flying[i]:
                self.cmd[0, i] = full_state_command(ref, model.pos, model.vel, model.yaw)
        if self.clock is None:
            self.clock = t - dt
        blocks = 0
        while self.clock + self.BLOCK <= t + 1e-9 and blocks < self.MAX_CATCH_UP:
            self._block()
            self.clock += self.BLOCK
            blocks += 1
        self.clock = max(self.clock, t - self.BLOCK)  # past the catch-up: drop the rest
        if blocks == 0:
            return
        states = self.sim.data.states
        pos, vel, quat = (np.asarray(a)[0].astype(float) for a in (states.pos, states.vel, states.quat))
        flown = blocks * self.BLOCK
        held_pos, held_vel = np.zeros((1, self.n, 3)), np.zeros((1, self.n, 3))
        for i, model in enumerate(models):
            if flying[i]:
                model.yaw = yaw_of(quat[i])
                model.flight_time += flown
                model.settle(pos[i].copy(), vel[i].copy(), (vel[i] - old_vel[i]) / flown, was_airborne[i])
            else:  # motors off: a point mass under gravity, crazyflow's copy held with it
                acc = np.array([0.0, 0.0, -G])
                new_vel = model.vel + acc * flown
                model.settle(model.pos + new_vel * flown, new_vel, acc, was_airborne[i])
                self.cmd[0, i, 0:3], self.cmd[0, i, 3:9] = model.pos, 0.0
            held_pos[0, i], held_vel[0, i] = model.pos, model.vel
        if not flying.all():
            self._set_states(held_pos, held_vel, ~flying)


def make_plant(physics: str, starts: Sequence[tuple[float, float]], drone: str = DEFAULT_CRAZYFLOW_DRONE) -> Plant:
    """The plant named by ``--physics``."""
    if physics == "point-mass":
        return PointMassPlant()
    if physics == "crazyflow":
        return CrazyflowPlant(starts, drone)
    raise ConfigError(f"--physics {physics!r}: one of {', '.join(PHYSICS)}")
