"""The NMPC optimal-control problem of n drones, built once as a CasADi NLP.

One builder serves both formulations of the paper's model:
  * local (decentralized): n = 1 optimised drone, its K neighbours enter as ``external``
    predicted trajectories (parameters);
  * centralized: n = N optimised drones, no external ones, separation between each drone and
    its K nearest (chosen every step through a weight matrix parameter), collision constraints
    between all pairs.

Decision variables are ordered stage by stage so that fatrop's structure detection finds the
optimal-control structure: ``[x0, u0, x1, s1, u1, ..., x_P, s_P]`` with ``s_k >= 0`` one safety
slack per drone and stage (exact penalty: the solver returns the least-violating plan).
Everything that changes from step to step or from scenario to scenario (weights, d_ref, v_ref,
u_ref, safety distances, limits) is a parameter or a bound, so one compiled solver serves all.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from agent.nmpc import terms
from swarm_common.dynamics import double_integrator

SCALARS = ("d_ref", "v_ref", "u_ref_x", "u_ref_y", "u_ref_z", "w_nav", "w_dir", "w_u", "speed_eps",
           "d_agent", "slack_l1", "slack_l2")
OBSTACLE_SLOT = 4  # numbers per obstacle slot: (cx, cy, keep-out distance from the axis, active)


@dataclass(frozen=True)
class ProblemShape:
    """Everything that fixes the compiled problem's structure (and so its cache key)."""

    agents: int
    external: int
    horizon: int
    control_horizon: int
    obstacle_slots: int
    dt: float

    @property
    def held_inputs(self) -> bool:
        return self.control_horizon < self.horizon

    @property
    def per_agent(self) -> int:
        """State size per drone: [p, v], plus the last input when inputs are held."""
        return 9 if self.held_inputs else 6

    @property
    def nx(self) -> int:
        return self.per_agent * self.agents

    def to_dict(self) -> dict:
        return asdict(self)


class ParamLayout:
    """Offsets of each block in the flat parameter vector."""

    def __init__(self, shape: ProblemShape) -> None:
        n, e, p, m = shape.agents, shape.external, shape.horizon, shape.obstacle_slots
        sizes = {
            "x0": 6 * n,
            "ext_pos": p * e * 3,  # predicted positions of external neighbours, stages 1..P
            "ext_active": e,
            "sep_w": n * (n + e),  # w_sep / |N_i| for (i, other); others = [agents, externals]
            "obs": n * m * OBSTACLE_SLOT,  # (cx, cy, keep_out, active) per drone and slot
            "scalars": len(SCALARS),
        }
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, size in sizes.items():
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.size = offset

    def pack(self, **blocks: np.ndarray) -> np.ndarray:
        out = np.zeros(self.size)
        for name, value in blocks.items():
            out[self.slices[name]] = np.asarray(value, dtype=float).ravel()
        return out


@dataclass
class Problem:
    """The symbolic NLP plus the index maps needed to call it and read its solution."""

    shape: ProblemShape
    nlp: dict
    equality: list[bool]
    lbg: np.ndarray
    ubg: np.ndarray
    layout: ParamLayout
    x_index: list[np.ndarray]  # per stage k = 0..P: indices of x_k (n * nx_agent)
    u_index: list[np.ndarray]  # per stage k = 0..P-1: indices of u_k (3 n)
    s_index: list[np.ndarray]  # per stage k = 1..P (entry 0 empty): indices of s_k (n)
    n_w: int
    least_squares: tuple[ca.SX, ca.SX, ca.SX]  # (weights, residuals, linear): f = weights . residuals^2 + linear

    @property
    def pos_index(self) -> np.ndarray:
        """(P+1, n, 3) indices of every drone's predicted position."""
        return self._state_index(0)

    @property
    def vel_index(self) -> np.ndarray:
        """(P+1, n, 3) indices of every drone's predicted velocity."""
        return self._state_index(3)

    def _state_index(self, offset: int) -> np.ndarray:
        per = self.shape.per_agent
        cols = (per * np.arange(self.shape.agents)[:, None] + offset + np.arange(3)).ravel()
        return np.stack([idx[cols] for idx in self.x_index]).reshape(len(self.x_index), self.shape.agents, 3)


def _dynamics(shape: ProblemShape, x: ca.SX, u: ca.SX) -> ca.SX:
    a, b = (ca.DM(m) for m in double_integrator(shape.dt))
    per = shape.per_agent
    rows = []
    for i in range(shape.agents):
        xi, ui = x[per * i : per * i + 6], u[3 * i : 3 * i + 3]
        rows.append(ca.mtimes(a, xi) + ca.mtimes(b, ui))
        if shape.held_inputs:
            rows.append(ui)
    return ca.vertcat(*rows)


def build_problem(shape: ProblemShape) -> Problem:
    """Assemble the NLP of ``shape`` from the shared term builders (no numeric data inside)."""
    n, e, P, M = shape.agents, shape.external, shape.horizon, shape.obstacle_slots
    per = shape.per_agent
    layout = ParamLayout(shape)
    par = ca.SX.sym("par", layout.size)
    blk = {name: par[s] for name, s in layout.slices.items()}
    sc = {name: blk["scalars"][k] for k, name in enumerate(SCALARS)}
    u_ref = ca.vertcat(sc["u_ref_x"], sc["u_ref_y"], sc["u_ref_z"])
    ext_pos = ca.reshape(blk["ext_pos"], 3 * e, P) if e else None  # column l-1: stage l
    sep_w = ca.reshape(blk["sep_w"], n + e, n)  # column i: weights of drone i
    obs = ca.reshape(blk["obs"], OBSTACLE_SLOT, n * M)

    def positions(x: ca.SX) -> list[ca.SX]:
        return [x[per * i : per * i + 3] for i in range(n)]

    def stage_cost(x: ca.SX, stage: int) -> terms.CostTerm:
        cost = terms.CostTerm()
        own = positions(x)
        ext = [ext_pos[3 * j : 3 * j + 3, stage - 1] for j in range(e)]
        for i in range(n):
            others = [own[j] for j in range(n) if j != i] + ext
            weights = [sep_w[j, i] for j in range(n) if j != i] + [sep_w[n + j, i] for j in range(e)]
            cost += terms.separation(own[i], others, weights, sc["d_ref"])
            v = x[per * i + 3 : per * i + 6]
            cost += terms.navigation(v, sc["v_ref"], sc["w_nav"])
            cost += terms.direction(v, u_ref, sc["w_dir"], sc["speed_eps"])
        return cost

    def safety_rows(x: ca.SX, s: ca.SX, stage: int) -> list[ca.SX]:
        own = positions(x)
        rows = []
        for i in range(n):
            for j in range(i + 1, n):
                residual = terms.agent_clearance(own[i], own[j], sc["d_agent"])
                rows.append(residual + s[i] + s[j])
            for j in range(e):
                p_j = ext_pos[3 * j : 3 * j + 3, stage - 1]
                rows.append(terms.agent_clearance(own[i], p_j, sc["d_agent"], blk["ext_active"][j]) + s[i])
            for m in range(M):
                slot = obs[:, i * M + m]
                rows.append(terms.obstacle_clearance(own[i], slot[:2], slot[2], slot[3]) + s[i])
        return rows

    w, g, equality = [], [], []
    lbg, ubg = [], []
    x_index, u_index, s_index = [], [], [np.zeros(0, dtype=int)]
    count = [0]

    def add_var(sym: ca.SX, index: list) -> None:
        index.append(np.arange(count[0], count[0] + sym.numel()))
        count[0] += sym.numel()
        w.append(sym)

    def add_rows(rows: ca.SX | list, eq: bool) -> None:
        rows = ca.vertcat(*rows) if isinstance(rows, list) else rows
        g.append(rows)
        equality.extend([eq] * rows.numel())
        lbg.extend([0.0] * rows.numel())
        ubg.extend([0.0 if eq else np.inf] * rows.numel())

    x0 = ca.SX.sym("x0", shape.nx)
    add_var(x0, x_index)
    states, slacks = [x0], [None]
    cost = terms.CostTerm()
    for k in range(P):
        u = ca.SX.sym(f"u{k}", 3 * n)
        add_var(u, u_index)
        for i in range(n):
            cost += terms.effort(u[3 * i : 3 * i + 3], sc["w_u"])
        x_next = ca.SX.sym(f"x{k + 1}", shape.nx)
        add_rows(x_next - _dynamics(shape, states[k], u), eq=True)
        if k == 0:
            initial = [states[0][per * i : per * i + 6] - blk["x0"][6 * i : 6 * i + 6] for i in range(n)]
            add_rows(initial, eq=True)
        else:
            add_rows(safety_rows(states[k], slacks[k], k), eq=False)
        if shape.held_inputs and k >= shape.control_horizon:
            add_rows([u[3 * i : 3 * i + 3] - states[k][per * i + 6 : per * i + 9] for i in range(n)], eq=True)
        add_var(x_next, x_index)
        s = ca.SX.sym(f"s{k + 1}", n)
        add_var(s, s_index)
        states.append(x_next)
        slacks.append(s)
        cost += stage_cost(x_next, k + 1)
        for i in range(n):
            cost += terms.violation_penalty(s[i], sc["slack_l1"], sc["slack_l2"])
    add_rows(safety_rows(states[P], slacks[P], P), eq=False)
    nlp = {"x": ca.vertcat(*w), "f": cost.value(), "g": ca.vertcat(*g), "p": par}
    least_squares = (ca.vertcat(*cost.weights), ca.vertcat(*cost.residuals), cost.linear)
    return Problem(
        shape=shape, nlp=nlp, equality=equality, lbg=np.array(lbg), ubg=np.array(ubg), layout=layout,
        x_index=x_index, u_index=u_index, s_index=s_index, n_w=count[0], least_squares=least_squares,
    )
