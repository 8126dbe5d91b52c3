"""The emulated drone's flight: a point mass under the firmware's position controller.

``tracking_acceleration`` is the controller (critically damped position loop, velocity loop,
feed-forward acceleration, saturated at ``A_MAX``); ``firmware.DroneModel.step`` integrates it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from simulator.emulator.firmware import ControlTarget

G = 9.81
OMEGA = 3.0  # rad/s, natural frequency of the critically damped position loop
KP, KD, KV = OMEGA ** 2, 2.0 * OMEGA, 4.0
A_MAX = 5.0  # m/s^2, acceleration limit of the emulated controller


def tracking_acceleration(ref: ControlTarget, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """The acceleration the emulated controller commands to track ``ref`` from (pos, vel)."""
    acc = np.zeros(3)
    for axes, mode in ((slice(0, 2), ref.xy), (slice(2, 3), ref.z)):
        if mode == "pos":
            error_p, error_v = ref.pos[axes] - pos[axes], ref.vel[axes] - vel[axes]
            acc[axes] = ref.acc[axes] + KP * error_p + KD * error_v
        elif mode == "vel":
            acc[axes] = ref.acc[axes] + KV * (ref.vel[axes] - vel[axes])
        elif mode == "acc":
            acc[axes] = ref.acc[axes]
    norm = float(np.linalg.norm(acc))
    return acc * (A_MAX / norm) if norm > A_MAX else acc
