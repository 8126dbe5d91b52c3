"""N Crazyflies of the crazyflow library in one batched simulation (the ``physics`` extra).

Each is a Crazyflie 2.x model (identified ``cf2x_L250`` by default: a stock Crazyflie 2.1 with
the 250 mAh battery) under crazyflow's port of the firmware's Mellinger controller, stepped at
500 Hz with the state controller at 100 Hz, commanded by full-state setpoints. The emulator flies
its drones with it (``simulator/emulator/plants.py``); so can the simulator (``SwarmPhysics``
with ``realism.plant = "crazyflow"``).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import warnings

import numpy as np

from swarm_common.cache import cache_root
from swarm_common.scenario import CRAZYFLOW_DRONES
from swarm_common.schema import ConfigError

DEFAULT_CRAZYFLOW_DRONE = CRAZYFLOW_DRONES[0]
FREQ = 500  # Hz, dynamics
BLOCK = 0.01  # s per step call: 5 dynamics steps, one state-controller update


def full_state(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float = 0.0, yawrate: float = 0.0) -> np.ndarray:
    """crazyflow's 16-number state command [pos, vel, acc, quat xyzw, body rates]; the quaternion is
    the yaw's (an all-zero one is NaN in crazyflow)."""
    return np.concatenate([pos, vel, acc, (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)), (0.0, 0.0, yawrate)])


def yaw_of(quat_xyzw: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in quat_xyzw)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def tilt_of(quat_xyzw: np.ndarray) -> float:
    """rad between the body's z axis and the world's (0 level, pi upside down): a roll or pitch
    flip that the yaw does not show."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    norm = x * x + y * y + z * z + w * w
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y) / norm)))


JAX_CACHE_BYTES = 256 * 2**20


def keep_compiled_steps(jax) -> None:
    """XLA's compiled steps on disk (``$SWARM_CACHE_DIR/jax`` unless ``JAX_COMPILATION_CACHE_DIR``
    names a folder): the next process with the same fleet starts seconds sooner. A size cap makes
    JAX write entries under a file lock, so plants starting together do not corrupt them."""
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(cache_root() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if jax.config.jax_compilation_cache_max_size < 0:
        jax.config.update("jax_compilation_cache_max_size", JAX_CACHE_BYTES)


class CrazyflowFleet:
    """``len(start)`` drones placed at ``start`` (n, 3), level and still; ``command`` sets a drone's
    full-state setpoint, ``fly(blocks)`` advances every drone by blocks x 10 ms."""

    def __init__(self, start: np.ndarray, drone: str = DEFAULT_CRAZYFLOW_DRONE) -> None:
        if drone not in CRAZYFLOW_DRONES:
            raise ConfigError(f"crazyflow drone {drone!r}: one of {', '.join(CRAZYFLOW_DRONES)}")
        # Small arrays: XLA's thread pools would only contend with the bus processes for the cores.
        if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
        try:  # (mujoco prints "Failed to import warp" to stdout: an optional GPU backend, not needed here)
            with contextlib.redirect_stdout(io.StringIO()):
                import jax
                import jax.numpy as jnp
                from crazyflow.control import Control
                from crazyflow.drones import Drone
                from crazyflow.sim import Sim
        except ImportError as exc:
            raise ConfigError(f"the crazyflow plant needs the physics extra: pip install -e '.[physics]' "
                              f"({type(exc).__name__}: {exc})") from None
        keep_compiled_steps(jax)
        # crazyflow attaches its MuJoCo specs without a prefix and MuJoCo warns each time: harmless here
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix", category=UserWarning)
        self.jnp, self.drone = jnp, drone
        start = np.asarray(start, dtype=float).reshape(-1, 3)
        self.n = len(start)
        self.sim = Sim(n_drones=self.n, control=Control.state, drone=Drone(drone), freq=FREQ, state_freq=100,
                       attitude_freq=500)
        self.sim.reset()
        self.place(start, np.zeros_like(start), np.ones(self.n, dtype=bool))
        self.cmd = np.zeros((1, self.n, 16))
        self.staged: np.ndarray | None = None  # the command crazyflow holds (state_control), None: none yet
        for i in range(self.n):
            self.cmd[0, i] = full_state(start[i], np.zeros(3), np.zeros(3))
        # Compiled now, not at the first ticks: the first step, and the second too (its inputs come out
        # of the first in another form: ~0.25 s more, which a flying drone lost as a stall).
        self.fly(2)
        self.place(start, np.zeros_like(start), np.ones(self.n, dtype=bool))

    def place(self, pos: np.ndarray, vel: np.ndarray, which: np.ndarray) -> None:
        """Put drones ``which`` (bool, n) at ``pos``/``vel`` (n, 3): level, not rotating, their
        controller's integrators cleared."""
        jnp, data = self.jnp, self.sim.data
        mask = jnp.asarray(which)[None, :, None]
        states = data.states
        level = jnp.zeros_like(states.quat).at[..., 3].set(1.0)
        states = states.replace(pos=jnp.where(mask, jnp.asarray(pos)[None], states.pos),
                                vel=jnp.where(mask, jnp.asarray(vel)[None], states.vel),
                                quat=jnp.where(mask, level, states.quat),
                                ang_vel=jnp.where(mask, 0.0, states.ang_vel))
        controls = data.controls
        state_ctrl = controls.state.replace(pos_err_i=jnp.where(mask, 0.0, controls.state.pos_err_i))
        attitude = controls.attitude
        if hasattr(attitude, "r_int_error"):
            attitude = attitude.replace(r_int_error=jnp.where(mask, 0.0, attitude.r_int_error))
        self.sim.data = data.replace(states=states, controls=controls.replace(state=state_ctrl, attitude=attitude))
        self.staged = None  # staged afresh at the next step

    def command(self, i: int, cmd: np.ndarray) -> None:
        self.cmd[0, i] = cmd

    def fly(self, blocks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance blocks x 10 ms under the current commands; positions, velocities (n, 3) and
        attitudes (n, 4, xyzw) after."""
        for _ in range(blocks):
            if self.staged is None or not np.array_equal(self.staged, self.cmd):  # (staging costs ~0.5 ms)
                self.sim.state_control(self.cmd)
                self.staged = self.cmd.copy()
            self.sim.step(int(round(BLOCK * FREQ)))
        states = self.sim.data.states
        return tuple(np.asarray(a)[0].astype(float) for a in (states.pos, states.vel, states.quat))
