"""The paper's cost terms and safety constraints (eqs. 11-16), as CasADi SX builders.

One source of truth: the local (per-drone) and the centralized NMPC both assemble their
problems from these functions. Each term is the contribution of ONE predicted stage; the
problem builders sum them over the horizon. Every cost term comes in least-squares form,
``sum_i w_i r_i^2 + linear`` (``CostTerm``): fatrop and IPOPT minimise its value, the rti
solver also uses its residuals for a Gauss-Newton Hessian.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca


@dataclass
class CostTerm:
    """``sum_i weights[i] * residuals[i]^2 + linear`` (weights >= 0)."""

    weights: list[ca.SX] = field(default_factory=list)
    residuals: list[ca.SX] = field(default_factory=list)
    linear: ca.SX = field(default_factory=lambda: ca.SX(0))

    def __add__(self, other: "CostTerm") -> "CostTerm":
        return CostTerm(self.weights + other.weights, self.residuals + other.residuals, self.linear + other.linear)

    def value(self) -> ca.SX:
        total = ca.SX(0)
        for w, r in zip(self.weights, self.residuals):
            total += w * r**2
        return total + self.linear


def separation(p_i: ca.SX, p_neighbours: list[ca.SX], weights: list[ca.SX], d_ref: ca.SX) -> CostTerm:
    """Eq. 11: sum_j w_j (||p_j - p_i||^2 - d_ref^2)^2, with w_j = w_sep / |N_i| (0 for empty slots)."""
    residuals = [ca.dot(p_j - p_i, p_j - p_i) - d_ref**2 for p_j in p_neighbours]
    return CostTerm(list(weights), residuals)


def navigation(v: ca.SX, v_ref: ca.SX, w_nav: ca.SX) -> CostTerm:
    """Eq. 12: w_nav (||v||^2 - v_ref^2)^2."""
    return CostTerm([w_nav], [ca.dot(v, v) - v_ref**2])


def direction(v: ca.SX, u_ref: ca.SX, w_dir: ca.SX, eps: ca.SX) -> CostTerm:
    """Direction term in its odd form, w_dir (1 - v.u_ref / sqrt(||v||^2 + eps^2))^2.

    The printed eq. 13 squares v.u_ref and so cannot tell forward from backward; this form is
    0 when flying along u_ref, 1 at rest and 4 when flying backwards, and smooth at v = 0.
    """
    cos = ca.dot(v, u_ref) / ca.sqrt(ca.dot(v, v) + eps**2)
    return CostTerm([w_dir], [1 - cos])


def effort(u: ca.SX, w_u: ca.SX) -> CostTerm:
    """Eq. 14: w_u ||u||^2."""
    return CostTerm([w_u] * u.numel(), [u[k] for k in range(u.numel())])


def agent_clearance(p_i: ca.SX, p_j: ca.SX, d_safe: ca.SX, active: ca.SX | float = 1.0) -> ca.SX:
    """Eq. 15 as a residual that must stay >= 0: ||p_i - p_j||^2 - d_safe^2 (1 for empty slots)."""
    diff = p_i - p_j
    return active * (ca.dot(diff, diff) - d_safe**2) + (1 - active)


def obstacle_clearance(p: ca.SX, centre_xy: ca.SX, d_safe: ca.SX, active: ca.SX) -> ca.SX:
    """Eq. 16 as a residual >= 0: horizontal ||p_xy - c||^2 - d_safe^2 (1 for empty slots); d_safe is
    this cylinder's keep-out distance from its axis (its radius + drone radius + margin)."""
    diff = p[:2] - centre_xy
    return active * (ca.dot(diff, diff) - d_safe**2) + (1 - active)


def violation_penalty(slack: ca.SX, l1: ca.SX, l2: ca.SX) -> CostTerm:
    """Exact (L1) plus quadratic penalty on a safety slack s >= 0."""
    return CostTerm([l2], [slack], l1 * slack)
