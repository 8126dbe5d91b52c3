"""Distances between drones and cylinders, shared by the simulator, controllers and metrics."""

from __future__ import annotations

import numpy as np


def pairwise_distances(pos: np.ndarray) -> np.ndarray:
    """(N, N) Euclidean distances between rows of ``pos`` (N, 3); the diagonal is +inf."""
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    np.fill_diagonal(dist, np.inf)
    return dist


def nearest_neighbours(dist: np.ndarray, k: int) -> np.ndarray:
    """(N, min(k, N-1)) indices of each agent's k nearest others, nearest first."""
    k = min(k, dist.shape[0] - 1)
    if k <= 0:
        return np.zeros((dist.shape[0], 0), dtype=int)
    idx = np.argpartition(dist, k - 1, axis=1)[:, :k]
    order = np.take_along_axis(dist, idx, axis=1).argsort(axis=1)
    return np.take_along_axis(idx, order, axis=1)


def axis_distances(pos: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """(N, M) horizontal distances from drones (N, 3) to cylinder axes (M, 3: x, y, r)."""
    if len(obstacles) == 0:
        return np.zeros((len(pos), 0))
    diff = pos[:, None, :2] - obstacles[None, :, :2]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def nearest_obstacles(
    pos: np.ndarray, obstacles: np.ndarray, radius: float, slots: int
) -> np.ndarray:
    """Up to ``slots`` cylinders whose surface lies within ``radius`` of ``pos`` (3,), nearest first
    (ties: the first listed; numpy's default sort leaves their order to the machine's SIMD sort)."""
    if len(obstacles) == 0 or slots == 0:
        return np.zeros((0, 3))
    surface = axis_distances(pos[None], obstacles)[0] - obstacles[:, 2]
    idx = np.flatnonzero(surface <= radius)
    idx = idx[np.argsort(surface[idx], kind="stable")][:slots]
    return obstacles[idx]
