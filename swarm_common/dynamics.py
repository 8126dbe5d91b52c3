"""The drone model every predictor and integrator shares: an exact discrete double integrator.

State x = [p, v] in R^6, input u = acceleration command in R^3, zero-order hold over dt:
    p+ = p + dt v + dt^2 / 2 u,    v+ = v + dt u.
"""

from __future__ import annotations

import numpy as np


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one drone: A is 6x6, B is 6x3."""
    eye = np.eye(3)
    a = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    b = np.vstack([0.5 * dt * dt * eye, dt * eye])
    return a, b


def step(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Advance positions and velocities (any leading shape, last axis 3) by one held input."""
    return pos + dt * vel + 0.5 * dt * dt * acc, vel + dt * acc


def rollout(pos: np.ndarray, vel: np.ndarray, accs: np.ndarray, dt: float) -> np.ndarray:
    """States (P+1, 6) from (3,) position and velocity under inputs (P, 3)."""
    out = np.empty((len(accs) + 1, 6))
    out[0, :3], out[0, 3:] = pos, vel
    for k, acc in enumerate(accs):
        pos, vel = step(pos, vel, acc, dt)
        out[k + 1, :3], out[k + 1, 3:] = pos, vel
    return out


def constant_velocity(pos: np.ndarray, vel: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """States (steps+1, 6) of a body coasting at constant velocity: the fallback prediction."""
    times = dt * np.arange(steps + 1)[:, None]
    return np.hstack([pos + times * vel, np.broadcast_to(vel, (steps + 1, 3))])


def clip_norm(vectors: np.ndarray, limit: float) -> np.ndarray:
    """Scale each row (last axis) down to at most ``limit`` in Euclidean norm."""
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    scale = np.minimum(1.0, limit / np.maximum(norms, 1e-12))
    return vectors * scale


def braking_acceleration(vel: np.ndarray, a_max: float, dt: float) -> np.ndarray:
    """Acceleration that brings ``vel`` to rest as fast as ``a_max`` allows (no overshoot)."""
    return clip_norm(-vel / dt, a_max)
