"""A real-time-iteration solver for the NMPC problem: SQP steps on a condensed, dense QP.

The drones' dynamics are linear (``swarm_common.dynamics``), so the NLP's equality constraints
(dynamics and initial state) are a constant linear system: every state is an affine function of
the inputs, ``w = T q + t(x0)`` with ``q`` the inputs and slacks. This is worked out once, at
build time, from the NLP itself. Each SQP step then builds a QP in ``q`` from one compiled
CasADi function of the very same NLP (``problem.build_problem``: same cost terms, same
constraints):

* Hessian: Gauss-Newton, ``2 J' diag(w) J`` from the cost's least-squares form (``terms.CostTerm``),
  positive semi-definite by construction; a block per stage (the cost is separable by stage),
  then condensed. The gradient is exact, so the SQP's fixed point is the NLP's optimum;
* constraints: the safety rows linearised at the current iterate. Their residuals
  (``||p - c||^2 - d^2``) are convex, so their linearisation lies below them: a plan that meets
  the linearised rows meets the real ones (safe by construction, up to the slack);
* bounds: inputs and slacks directly; the states' (velocity) boxes as rows.

A stage's positions and velocities depend on the inputs through one scalar coefficient per
earlier input stage, the same for every drone and axis (``coef``), so the condensing is a few
small matrix products. The QP is solved by DAQP (a dual active-set method, dense) over a working
set of rows: those near their bound at the current iterate and those active in the previous
step; rows left out are checked afterwards and any that the solution violates are added, so the
result is the optimum of the full QP. Called once per control step on the shifted previous plan,
one SQP step per call tracks the optimum, as acados' real-time iteration does.
"""

from __future__ import annotations

import sys
import time

import casadi as ca
import daqp
import numpy as np

from agent.nmpc.problem import Problem
from agent.nmpc.compiled import cached_function, jit_options
from agent.nmpc.settings import SolveResult, SolverSettings

# Added to the QP Hessian's diagonal, so the QP is strictly convex.
HESSIAN_FLOOR = 1e-6
# An SQP step this small (in the inputs and slacks, infinity norm) ends a call's iterations early.
STEP_TOLERANCE = 1e-4
INF = 1e20  # what DAQP takes as an infinite bound
# A row enters the QP's first working set when its linearised value at the current iterate lies
# within this of its bound (constraint units: m^2 for the safety rows, m/s for the velocity box).
NEAR_BOUND = 0.3
ROW_TOLERANCE = 1e-6  # a left-out row violated by more than this is added and the QP solved again
MAX_ROUNDS = 6  # working-set rounds per SQP step (each adds every violated row)


class RtiSolver:
    """Same interface as ``solver.NlpSolver``: ``solve(w0, params, lbx, ubx) -> SolveResult``."""

    def __init__(self, problem: Problem, settings: SolverSettings = SolverSettings("rti"), compile: bool = False) -> None:
        shape = problem.shape
        if shape.held_inputs:
            raise ValueError("the rti solver needs control_horizon = horizon (no held inputs)")
        self.problem = problem
        self.kind = "rti"
        self.sqp_steps = settings.sqp_steps
        nlp = problem.nlp
        w, p = nlp["x"], nlp["p"]
        n, P, n_w = shape.agents, shape.horizon, problem.n_w
        eq = np.array(problem.equality, dtype=bool)
        eq_rows, in_rows = np.flatnonzero(eq), np.flatnonzero(~eq)
        g_eq, g_in = nlp["g"][eq_rows.tolist()], nlp["g"][in_rows.tolist()]
        a_eq = ca.jacobian(g_eq, w)
        if ca.depends_on(a_eq, ca.vertcat(w, p)):
            raise ValueError("the rti solver needs dynamics linear in the decision variables")
        a_eq = np.asarray(ca.evalf(a_eq))

        # Free variables q = [u_0 .. u_{P-1}, s_1 .. s_P]; dependent: every state.
        states = np.concatenate(problem.x_index)
        self._free = np.concatenate(problem.u_index + problem.s_index[1:])
        self.n_u, self.n_q = 3 * n * P, len(self._free)
        if len(states) != len(eq_rows) or len(states) + self.n_q != n_w:
            raise ValueError("the rti solver expects the equality rows to fix exactly the states")
        solve_states = -np.linalg.solve(a_eq[:, states], np.eye(len(eq_rows)))
        self.T = np.zeros((n_w, self.n_q))
        self.T[self._free, np.arange(self.n_q)] = 1.0
        self.T[states] = solve_states @ a_eq[:, self._free]
        self._t_of_c = np.zeros((n_w, len(eq_rows)))
        self._t_of_c[states] = solve_states

        # Each stage's positions and velocities: coef[k, 0 or 1, j] times input j, per drone and axis.
        pos, vel = problem.pos_index, problem.vel_index  # (P+1, n, 3)
        u_cols = np.arange(self.n_u).reshape(P, n, 3)
        coef = np.stack([self.T[pos[:, 0, 0]][:, u_cols[:, 0, 0]], self.T[vel[:, 0, 0]][:, u_cols[:, 0, 0]]], axis=1)
        expect = np.zeros((P + 1, 2, n, 3, self.n_q))
        for i in range(n):
            for a in range(3):
                expect[:, :, i, a, u_cols[:, i, a]] = coef
        actual = np.stack([self.T[pos], self.T[vel]], axis=1)  # (P+1, 2, n, 3, n_q)
        if not np.allclose(actual, expect):
            raise ValueError("the rti solver expects the same double integrator for every drone and axis")
        self._coef = coef
        self._coef_pairs = np.einsum("kaj,kbl->kabjl", coef, coef).reshape((P + 1) * 4, P * P).T.copy()
        self._coef_flat = coef.transpose(2, 0, 1).reshape(P, -1).copy()  # (P, (P+1)*2)

        # The cost's Hessian: a (6n x 6n) block per stage over [positions, velocities], and a
        # block over the free variables; nothing may couple the two.
        weights, residuals, _ = problem.least_squares  # Gauss-Newton: 2 J' diag(weights) J, never indefinite
        jac_r = ca.jacobian(residuals, w)
        hess = 2 * ca.mtimes(jac_r.T, ca.mtimes(ca.diag(weights), jac_r))
        h_rows, h_cols = (np.asarray(v) for v in hess.sparsity().get_triplet())
        where = {(int(r), int(c)): k for k, (r, c) in enumerate(zip(h_rows, h_cols))}
        stage_vars = np.concatenate([pos.reshape(P + 1, 3 * n), vel.reshape(P + 1, 3 * n)], axis=1)
        nnz = len(h_rows)
        self._stage_nz = np.full((P + 1, 6 * n, 6 * n), nnz, dtype=int)
        for k in range(P + 1):
            for a, va in enumerate(stage_vars[k]):
                for b, vb in enumerate(stage_vars[k]):
                    self._stage_nz[k, a, b] = where.get((int(va), int(vb)), nnz)
        q_of = {int(v): c for c, v in enumerate(self._free)}
        covered = int((self._stage_nz < nnz).sum())
        free_pairs = [(k, q_of[int(r)], q_of[int(c)]) for k, (r, c) in enumerate(zip(h_rows, h_cols))
                      if int(r) in q_of and int(c) in q_of]
        if covered + len(free_pairs) != nnz:
            raise ValueError("the rti solver expects no cost term coupling states with inputs or slacks")
        self._free_nz = np.array([k for k, _, _ in free_pairs], dtype=int)
        self._free_flat = np.array([r * self.n_q + c for _, r, c in free_pairs], dtype=int)

        # Safety rows: each depends on one stage's positions (and velocities) and on slacks.
        jac = ca.jacobian(g_in, w)
        j_rows, j_cols = (np.asarray(v) for v in jac.sparsity().get_triplet())
        m, j_nnz = len(in_rows), len(j_rows)
        stage_of_var = np.full(n_w, -1)
        slot_of_var = np.full(n_w, -1)
        for k in range(P + 1):
            stage_of_var[stage_vars[k]] = k
            slot_of_var[stage_vars[k]] = np.arange(6 * n)
        self._row_stage = np.zeros(m, dtype=int)
        self._row_state_nz = np.full((m, 6 * n), j_nnz, dtype=int)
        self._row_free_nz = np.full((m, self.n_q - self.n_u), j_nnz, dtype=int)
        for k, (r, c) in enumerate(zip(j_rows, j_cols)):
            if stage_of_var[c] >= 0:
                self._row_stage[r] = stage_of_var[c]
                self._row_state_nz[r, slot_of_var[c]] = k
            elif q_of.get(int(c), -1) >= self.n_u:
                self._row_free_nz[r, q_of[int(c)] - self.n_u] = k
            else:
                raise ValueError("the rti solver expects the safety rows to depend on states and slacks only")
        for r in range(m):
            slots = self._row_state_nz[r] < j_nnz
            if slots.any() and len({int(stage_of_var[j_cols[k]]) for k in self._row_state_nz[r][slots]}) != 1:
                raise ValueError("the rti solver expects each safety row to depend on one stage")
        self._lbg, self._ubg = problem.lbg[in_rows], problem.ubg[in_rows]
        if np.isfinite(self._ubg).any():
            raise ValueError("the rti solver expects safety rows bounded below only")
        self._states = states
        self._stage_vars = stage_vars

        # Compiled functions, called through buffers (no per-call conversion).
        outputs = [ca.gradient(nlp["f"], w), ca.vertcat(*hess.nonzeros()), g_in, ca.vertcat(*jac.nonzeros()), nlp["f"]]
        if compile:
            derivs = cached_function(problem, SolverSettings("rti"), "rti", lambda name: ca.Function(
                "rti_derivs", [w, p], outputs, jit_options(name, ("-O2",))), (sys.modules[__name__],))
        else:
            derivs = ca.Function("rti_derivs", [w, p], outputs)
        initial = ca.Function("rti_initial", [p], [ca.substitute(g_eq, w, ca.DM.zeros(n_w))])
        self._w = np.zeros(n_w)
        self._p = np.zeros(problem.layout.size)
        self._grad, self._g = np.zeros(n_w), np.zeros(m)
        self._hess_nz, self._jac_nz = np.zeros(nnz + 1), np.zeros(j_nnz + 1)  # last entry: a zero for padding
        self._c = np.zeros(len(eq_rows))
        self._cost_value = np.zeros(1)
        self._derivs = self._bind(derivs, [self._w, self._p],
                                  [self._grad, self._hess_nz[:nnz], self._g, self._jac_nz[:j_nnz], self._cost_value])
        self._buffers = [self._w, self._grad, self._hess_nz, self._g, self._jac_nz, self._cost_value]
        self._rows_used, self._rounds = 0, 0  # the last QP's working set: rows, rounds to settle it
        self._initial = self._bind(initial, [self._p], [self._c])
        self._was_active = np.zeros(m, dtype=bool)
        self._stats: dict = {}
        self._keep_u = np.zeros(self.n_q, dtype=bool)
        self._keep_u[: self.n_u] = True
        self._row_nz, self._row_cols = self._padded_rows(jac.sparsity(), m, j_nnz)

    @staticmethod
    def _padded_rows(sparsity: ca.Sparsity, n_rows: int, nnz: int) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the positions of its non-zeros and their columns, padded to equal length with
        the position ``nnz`` (a zero) and column 0."""
        rows, cols = (np.asarray(v) for v in sparsity.get_triplet())
        width = max(1, int(np.bincount(rows, minlength=n_rows).max())) if len(rows) else 1
        at, col = np.full((n_rows, width), nnz, dtype=int), np.zeros((n_rows, width), dtype=int)
        fill = np.zeros(n_rows, dtype=int)
        for k, (r, c) in enumerate(zip(rows, cols)):
            at[r, fill[r]], col[r, fill[r]] = k, c
            fill[r] += 1
        return at, col

    @staticmethod
    def _bind(function: ca.Function, args: list[np.ndarray], results: list[np.ndarray]):
        buffer, call = function.buffer()
        for k, a in enumerate(args):
            buffer.set_arg(k, memoryview(a))
        for k, r in enumerate(results):
            buffer.set_res(k, memoryview(r))
        return buffer, call

    def stats(self) -> dict:
        return self._stats

    def _cost(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The QP's Hessian and linear term at iterate q (absolute form: 0.5 x'Hx + f'x)."""
        n, P = self.problem.shape.agents, self.problem.shape.horizon
        side = 3 * n
        blocks = self._hess_nz[self._stage_nz]  # (P+1, 6n, 6n)
        paired = blocks.reshape(P + 1, 2, side, 2, side).transpose(0, 1, 3, 2, 4).reshape(-1, side * side)
        h_u = (self._coef_pairs @ paired).reshape(P, P, side, side).transpose(0, 2, 1, 3).reshape(self.n_u, self.n_u)
        H = np.zeros((self.n_q, self.n_q))
        H[: self.n_u, : self.n_u] = h_u
        H.flat[self._free_flat] += self._hess_nz[self._free_nz]
        H.flat[:: self.n_q + 1] += HESSIAN_FLOOR
        f = self._grad[self._free]
        f[: self.n_u] += (self._coef_flat @ self._grad[self._stage_vars].reshape(-1, side)).ravel()
        f -= H @ q
        return H, f

    def _safety_rows(self, rows: np.ndarray) -> np.ndarray:
        """The linearised safety rows ``rows``' matrix in q (inputs through the coefficients)."""
        n_rows, side = len(rows), 3 * self.problem.shape.agents
        jac_state = self._jac_nz[self._row_state_nz[rows]].reshape(n_rows, 2, side)
        coef = self._coef[self._row_stage[rows]]  # (rows, 2, P)
        a_u = coef[:, 0, :, None] * jac_state[:, 0, None, :] + coef[:, 1, :, None] * jac_state[:, 1, None, :]
        return np.hstack([a_u.reshape(n_rows, self.n_u), self._jac_nz[self._row_free_nz[rows]]])

    def _evaluate(self, q: np.ndarray, t: np.ndarray) -> None:
        """The compiled derivatives at iterate q (into the bound buffers)."""
        self._w[:] = self.T @ q + t
        self._derivs[1]()

    def _qp_step(self, q: np.ndarray, t: np.ndarray, damping: float, bounds: tuple) -> tuple[np.ndarray | None, str]:
        """One SQP step from q (derivatives already evaluated there): the QP's solution over the
        working set of rows, grown until no row left out is violated. None and why, on failure."""
        lb_q, ub_q, boxed, box_lb, box_ub = bounds
        H, f = self._cost(q)
        if damping > 0:  # Levenberg-Marquardt: a shorter step along a scaled steepest descent
            extra = damping * np.diagonal(H)
            H.flat[:: self.n_q + 1] += extra
            f -= extra * q
        g, w_box = self._g, self._w[boxed]
        work_safe = self._was_active | (g - self._lbg < NEAR_BOUND)
        work_box = (w_box - box_lb < NEAR_BOUND) | (box_ub - w_box < NEAR_BOUND)
        for rounds in range(1, MAX_ROUNDS + 1):
            safe = np.flatnonzero(work_safe)
            a_safe = self._safety_rows(safe)
            keep = self._keep_u.copy()  # the inputs, and the slacks that a working row holds
            keep[self.n_u:] = (a_safe[:, self.n_u:] != 0).any(axis=0)
            in_box = boxed[work_box]
            A = np.vstack([a_safe, self.T[in_box]])[:, keep]
            safe_offset = g[safe] - a_safe @ q
            lower = np.concatenate([lb_q[keep], self._lbg[safe] - safe_offset, box_lb[work_box] - t[in_box]])
            upper = np.concatenate([ub_q[keep], np.minimum(self._ubg[safe] - safe_offset, INF), box_ub[work_box] - t[in_box]])
            x_kept, _, flag, info = daqp.solve(H[np.ix_(keep, keep)], f[keep], A, upper, np.maximum(lower, -INF))
            if flag < 1:
                return None, f"qp failed (daqp exit {flag})"
            x = np.zeros(self.n_q)
            x[keep] = x_kept
            # Every row at the new plan: safety rows linearised, velocity boxes exact.
            change = self.T @ (x - q)
            safety = g + (self._jac_nz[self._row_nz] * change[self._row_cols]).sum(axis=1)
            box_now = w_box + change[boxed]
            late_safe = ~work_safe & (safety < self._lbg - ROW_TOLERANCE)
            late_box = ~work_box & ((box_now < box_lb - ROW_TOLERANCE) | (box_now > box_ub + ROW_TOLERANCE))
            if not (late_safe.any() or late_box.any()):
                lam = np.asarray(info["lam"])[int(keep.sum()):]
                self._was_active[:] = False
                self._was_active[safe[lam[: len(safe)] != 0]] = True
                self._rows_used, self._rounds = int(work_safe.sum() + work_box.sum()), rounds
                return x, "sqp step"
            work_safe |= late_safe
            work_box |= late_box
        return None, "qp working set did not settle"

    def solve(self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> SolveResult:
        """SQP steps from the guess w0, at most ``sqp_steps``. The first step is always taken (the
        real-time iteration); later ones only if they lower the cost, damped more after each that
        does not (every iterate after the first meets the real constraints, so the cost alone
        judges them)."""
        start = time.perf_counter()
        if not (np.isfinite(params).all() and np.isfinite(w0).all()):
            return SolveResult(w0, False, 0, 0.0, "refused: non-finite parameters or guess")
        self._p[:] = params
        self._initial[1]()
        t = self._t_of_c @ self._c
        q = w0[self._free].copy()
        boxed = self._states[np.isfinite(lbx[self._states]) | np.isfinite(ubx[self._states])]
        bounds = (np.maximum(lbx[self._free], -INF), np.minimum(ubx[self._free], INF), boxed, lbx[boxed], ubx[boxed])
        self._evaluate(q, t)
        status, taken, damping, cost = "no step", 0, 0.0, float(self._cost_value[0])
        for attempt in range(1, self.sqp_steps + 1):
            x, why = self._qp_step(q, t, damping, bounds)
            if x is None:
                # The last taken step's plan (safe: it met the linearised rows) or, before any, the
                # guess; iterations count taken steps only, so a guess is never flown.
                self._stats = {"success": False, "iter_count": taken, "return_status": why}
                return SolveResult(self.T @ q + t, False, taken, time.perf_counter() - start, why)
            step = float(np.abs(x - q).max())
            if step < STEP_TOLERANCE or (taken == 0 and attempt == self.sqp_steps):
                q, taken = x, taken + 1
                status = "converged" if step < STEP_TOLERANCE else "sqp step"
                break
            saved = [a.copy() for a in self._buffers]
            self._evaluate(x, t)
            if taken > 0 and float(self._cost_value[0]) > cost:
                for a, old in zip(self._buffers, saved):
                    a[:] = old
                damping, status = max(10 * damping, 1e-3), "sqp step rejected"
                continue
            q, cost, taken, damping, status = x, float(self._cost_value[0]), taken + 1, damping / 10, "sqp step"
        self._stats = {"success": True, "iter_count": taken, "return_status": status, "qp_rows": self._rows_used,
                       "qp_rounds": self._rounds, "rows": len(self._g) + len(boxed)}
        return SolveResult(self.T @ q + t, True, taken, time.perf_counter() - start, status)
