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

import math
import time
from pathlib import Path

import casadi as ca
import daqp
import numpy as np

from agent.nmpc.problem import Problem, ProblemShape
from agent.nmpc.compiled import cache_path, cached_function, jit_options, source_digest
from agent.nmpc.settings import SolveResult, SolverSettings

# Added to the QP Hessian's diagonal, so the QP is strictly convex.
HESSIAN_FLOOR = 1e-6
# An SQP step this small (in the inputs and slacks, infinity norm) ends a call's iterations early.
STEP_TOLERANCE = 1e-4
INF = 1e20  # what DAQP takes as an infinite bound
SOURCE_DIGEST = source_digest(__file__)  # this code, as imported: part of the compiled function's cache key
# A row enters the QP's first working set when its linearised value at the current iterate lies
# within this of its bound (constraint units: m^2 for the safety rows, m/s for the velocity box).
NEAR_BOUND = 0.3
ROW_TOLERANCE = 1e-6  # a left-out row violated by more than this is added and the QP solved again
# The rows' Jacobian comes out dense, straight into the QP's array, when more than this share of it is
# structurally non-zero (a local problem: its drone's inputs reach every later row); otherwise its
# non-zeros, scattered (the centralized one: a pair's rows touch two drones of N; dense, N = 10 would
# write 6 MB per evaluation).
JAC_DENSE = 0.25
# A QP with at least this many variables (inputs and slacks) reaches DAQP factored (``_solve_factored``):
# DAQP's own dense Cholesky and row transform are plain loops, LAPACK's take a tenth of the time from
# about 300 variables (the centralized N = 10 QP, 600 inputs: 52 -> 7.5 ms; N = 3, 240 variables,
# still 0.8x); below, the extra calls cost more than they save (a local QP has 80: 0.34 -> 0.46 ms).
FACTOR_FROM = 200
# ... as long as few of its variables' bounds are in the working set: each is a dense row of the
# factored QP (a simple bound, cheap, in DAQP's own form). Ten drones started cold at 15 m/s saturate
# hundreds of inputs: factored throughout, such a QP took 7-13 s, in DAQP's own form 1-3.5 s.
FACTOR_BOUNDS = 0.1  # (share of the QP's variables)
# How much the guess's inputs count against its positions when the plan's inputs are fitted to
# both (m^2 per (m/s^2)^2). 0.1: a moved guess moves the plan enough to leave a symmetric stall,
# and an unmoved one keeps its inputs (a dense forest flies as without the fit; 0.01 and below
# let the frequent small moves near cylinders steer the plan: forest-c seed 3, E_v 0.012 -> 0.020).
GUESS_INPUT_WEIGHT = 0.1


def cache_entry(shape: ProblemShape) -> Path:
    """Where the compiled derivatives of ``shape``'s problem are cached (as ``RtiSolver`` files them)."""
    return cache_path("rti", shape, SolverSettings("rti"), (SOURCE_DIGEST,))


def kept_block(H: np.ndarray, keep: np.ndarray, sel: np.ndarray | slice) -> np.ndarray:
    """H's block over the kept variables, C-contiguous (DAQP reads it so whatever its strides):
    sliced when ``sel`` is a slice (the inputs alone: 600 of them at N = 10, 1 ms less than a gather)."""
    return H[np.ix_(keep, keep)] if sel is keep else np.ascontiguousarray(H[sel, sel])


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
        # c, the equality rows at w = 0, is the initial state (and nothing where the dynamics have no
        # constant): only its rows that may be non-zero enter t = T_c c (structurally, from the NLP).
        g_eq0 = ca.substitute(g_eq, w, ca.DM.zeros(n_w))
        c_rows = np.flatnonzero(np.asarray(ca.evalf(ca.substitute(g_eq0, p, ca.DM.zeros(p.numel())))).ravel() != 0)
        c_rows = np.union1d(c_rows, np.asarray(ca.jacobian(g_eq0, p).sparsity().get_triplet()[0], dtype=int))
        self._t_of_c = np.zeros((n_w, len(c_rows)))
        self._t_of_c[states] = solve_states[:, c_rows]

        # Each stage's positions and velocities: coef[k, 0 or 1, j] times input j, per drone and axis.
        pos, vel = problem.pos_index, problem.vel_index  # (P+1, n, 3)
        u_cols = np.arange(self.n_u).reshape(P, n, 3)
        coef = np.stack([self.T[pos[:, 0, 0]][:, u_cols[:, 0, 0]], self.T[vel[:, 0, 0]][:, u_cols[:, 0, 0]]], axis=1)
        expect = np.zeros((P + 1, 2, n, 3, self.n_q))
        for i in range(n):
            for a in range(3):
                expect[:, :, i, a, u_cols[:, i, a]] = coef
        if not np.allclose(np.stack([self.T[pos], self.T[vel]], axis=1), expect):
            raise ValueError("the rti solver expects the same double integrator for every drone and axis")

        # The guess's inputs are fitted to its positions (stages 1..P) as well as to its inputs, so
        # that a guess whose positions were moved (``core.SidewaysGuess``) moves
        # the plan: u = argmin ||p(u) - p_guess||^2 + GUESS_INPUT_WEIGHT ||u - u_guess||^2.
        self._pos_rows = pos[1:].ravel()
        G = self.T[self._pos_rows][:, : self.n_u]
        fit = np.linalg.inv(G.T @ G + GUESS_INPUT_WEIGHT * np.eye(self.n_u))
        self._fit_pos, self._fit_inputs = fit @ G.T, GUESS_INPUT_WEIGHT * fit

        # Gauss-Newton Hessian, 2 J' diag(weights) J (never indefinite): a block per stage over its
        # positions and velocities (sub-blocks pos-pos, pos-vel, vel-pos, vel-vel, those that any
        # term fills), and a block over the inputs and slacks; nothing may couple the two.
        weights, residuals, _ = problem.least_squares
        jac_r = ca.jacobian(residuals, w)
        hess = 2 * ca.mtimes(jac_r.T, ca.mtimes(ca.diag(weights), jac_r))
        side = 3 * n
        parts = (pos.reshape(P + 1, side), vel.reshape(P + 1, side))
        self._pairs = [(a, b) for a in range(2) for b in range(2)
                       if any(hess[parts[a][k].tolist(), parts[b][k].tolist()].nnz() for k in range(P + 1))]
        stage_blocks = [ca.reshape(hess[parts[a][k].tolist(), parts[b][k].tolist()].T, side * side, 1)
                        for k in range(P + 1) for a, b in self._pairs]  # each block's entries, row by row
        in_blocks = sum(hess[parts[a][k].tolist(), parts[b][k].tolist()].nnz()
                        for k in range(P + 1) for a in range(2) for b in range(2))
        free_block = hess[self._free.tolist(), self._free.tolist()]
        if in_blocks + free_block.nnz() != hess.nnz():
            raise ValueError("the rti solver expects no cost term coupling states with inputs or slacks, or stages")
        pair_coef = [np.einsum("kj,kl->kjl", coef[:, a], coef[:, b]).reshape(P + 1, P * P) for a, b in self._pairs]
        self._coef_pairs = np.stack(pair_coef, axis=1).reshape(-1, P * P).T.copy()  # (P*P, (P+1)*pairs)
        self._side = side

        # Everything a QP needs, in q, from one compiled function of (w, p): the cost's gradient
        # (T' grad f), the stage blocks, the free block, the safety rows and their Jacobian (J T).
        T = ca.sparsify(ca.DM(self.T))
        m = len(in_rows)
        jac_q = ca.mtimes(ca.jacobian(g_in, w), T)
        self._jac_dense = jac_q.nnz() > JAC_DENSE * jac_q.numel()
        outputs = [ca.densify(ca.mtimes(T.T, ca.gradient(nlp["f"], w))), ca.densify(ca.vertcat(*stage_blocks)),
                   ca.vertcat(*free_block.nonzeros()), ca.densify(g_in),
                   ca.densify(jac_q) if self._jac_dense else ca.vertcat(*jac_q.nonzeros()), nlp["f"]]
        derivs = ca.Function("rti_derivs", [w, p], outputs)
        if compile:
            sizes = [derivs.nnz_out(k) for k in range(derivs.n_out())]
            derivs = cached_function(
                problem, SolverSettings("rti"), "rti",
                lambda name: ca.Function("rti_derivs", [w, p], outputs, jit_options(name, ("-O2",))),
                lambda cached: [cached.nnz_out(k) for k in range(cached.n_out())] == sizes
                and cached.nnz_in(0) == n_w and cached.nnz_in(1) == problem.layout.size, (SOURCE_DIGEST,))
        initial = ca.Function("rti_initial", [p], [g_eq0[c_rows.tolist()]])
        self._lbg, self._ubg = problem.lbg[in_rows], problem.ubg[in_rows]
        if np.isfinite(self._ubg).any():
            raise ValueError("the rti solver expects safety rows bounded below only")
        self._states = states
        # Buffers the compiled functions read and write (no per-call conversion). Every output is a
        # view into one array (``_out``): one sum tells whether all of them are finite.
        self._w, self._p, self._c = np.zeros(n_w), np.zeros(problem.layout.size), np.zeros(len(c_rows))
        sizes = [self.n_q, (P + 1) * len(self._pairs) * side * side, free_block.nnz(), m,
                 self.n_q * m if self._jac_dense else jac_q.nnz(), 1]
        self._out = np.zeros(sum(sizes))
        ends = np.cumsum(sizes)
        self._f_q, blocks, self._free_nz, self._g, jac, self._cost_value = (
            self._out[end - size: end] for size, end in zip(sizes, ends))
        self._blocks = blocks.reshape((P + 1) * len(self._pairs), side * side)
        if self._jac_dense:
            self._jac_out = self._jac_q = jac.reshape(self.n_q, m)  # (J T)': the dense output, column by column
        else:  # its non-zeros, and where they go in (J T)'
            self._jac_out, self._jac_q = jac, np.zeros((self.n_q, m))
            rows, cols = (np.asarray(v, dtype=int) for v in jac_q.sparsity().get_triplet())
            self._jac_at = cols * m + rows
            self._jac_q_flat = self._jac_q.reshape(-1)  # (a view)
        # The free block's non-zeros, and where they go in the dense array the QP is built from.
        self._free_hess = np.zeros((self.n_q, self.n_q))
        rows, cols = (np.asarray(v, dtype=int) for v in free_block.sparsity().get_triplet())
        self._free_at = rows * self.n_q + cols
        self._free_hess_flat = self._free_hess.reshape(-1)  # (a view)
        self._h_u = np.zeros((P * P, side * side))  # the inputs' block of it, as the stage blocks give it (_cost)
        self._boxed_rows: dict[bytes, np.ndarray] = {}  # T's rows of the boxed states, per set of them (start)
        self._hess = np.zeros((self.n_q, self.n_q))  # the QP's Hessian, rebuilt in place at each step (_cost)
        self._hess_u = self._hess[: self.n_u, : self.n_u].reshape(P, side, P, side)
        self._hess_diagonal = self._hess.reshape(-1)[:: self.n_q + 1]
        if not (np.shares_memory(self._hess_u, self._hess) and np.shares_memory(self._hess_diagonal, self._hess)):
            raise AssertionError("the Hessian's block and diagonal must be views")
        self._buffers = [self._w, self._out, self._free_hess, *([] if self._jac_dense else [self._jac_q])]  # all
        # that an evaluation writes (restored after a rejected step)
        self.derivatives = derivs  # (w, p) -> T' grad f, stage blocks, free block (non-zeros), g, J T, f
        self._derivs = self._bind(derivs, [self._w, self._p],
                                  [self._f_q, self._blocks, self._free_nz, self._g, self._jac_out, self._cost_value])
        self._initial = self._bind(initial, [self._p], [self._c])
        self._rows_used, self._rounds = 0, 0  # the last QP's working set: rows, rounds to settle it
        self._factored_last = False  # whether the last QP's final round was solved factored
        self._was_active = np.zeros(m, dtype=bool)
        self._stats: dict = {}
        self._keep_u = np.zeros(self.n_q, dtype=bool)
        self._keep_u[: self.n_u] = True
        self._inputs = slice(0, self.n_u)
        self.factored = self.n_q >= FACTOR_FROM  # how the QPs reach DAQP (``_solve_factored``)
        if self.factored:
            import scipy.linalg  # noqa: F401 (loaded now, not in the first solve: 0.26 s, over a real-time step)

    @staticmethod
    def _bind(function: ca.Function, args: list[np.ndarray], results: list[np.ndarray]):
        buffer, call = function.buffer()
        for k, a in enumerate(args):
            buffer.set_arg(k, memoryview(a.reshape(-1)))
        for k, r in enumerate(results):
            buffer.set_res(k, memoryview(r.reshape(-1)))
        return buffer, call

    def stats(self) -> dict:
        return self._stats

    def reset(self) -> None:
        """Forget the rows active in the last step (the next solve starts as a fresh solver's)."""
        self._was_active[:] = False

    def _cost(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The QP's Hessian and linear term at iterate q (absolute form: 0.5 x'Hx + f'x). The Hessian
        is the solver's own buffer, rebuilt at the next call: use it before."""
        P, side = self.problem.shape.horizon, self._side
        h_u = np.matmul(self._coef_pairs, self._blocks, out=self._h_u).reshape(P, P, side, side).transpose(0, 2, 1, 3)
        H = self._hess
        np.copyto(H, self._free_hess)
        self._hess_u += h_u  # (a view of H's input block as (P, side, P, side): no copy of h_u)
        self._hess_diagonal += HESSIAN_FLOOR
        return H, self._f_q - H @ q

    def _evaluate(self, q: np.ndarray, t: np.ndarray) -> None:
        """The compiled derivatives at iterate q (into the bound buffers)."""
        self._w[:] = self.T @ q + t
        self._derivs[1]()
        self._free_hess_flat[self._free_at] = self._free_nz  # (through a flat view: 7x faster than .flat)
        if not self._jac_dense:
            self._jac_q_flat[self._jac_at] = self._jac_out

    def _qp_step(self, q: np.ndarray, t: np.ndarray, damping: float, bounds: tuple) -> tuple[np.ndarray | None, str]:
        """One SQP step from q (derivatives already evaluated there): the QP's solution over a
        working set of rows and slacks, both grown until the solution is that of the whole QP:
        no row left out is violated, and no slack left out (at 0) would lower the cost (its
        reduced cost, the L1 penalty's weight minus its rows' multipliers, is not negative; the
        slacks are rarely needed, so most QPs have the inputs alone). None and why, on failure."""
        lb_q, ub_q, boxed, box_lb, box_ub, t_boxed = bounds
        n_u = self.n_u
        if not math.isfinite(self._out.sum()):
            return None, "non-finite derivatives"  # (a NaN or an infinity anywhere, the cost's too, makes the sum one)
        H, f = self._cost(q)
        if damping > 0:  # Levenberg-Marquardt: a shorter step along a scaled steepest descent
            extra = damping * np.diagonal(H)
            self._hess_diagonal += extra
            f -= extra * q
        g, w_box = self._g, self._w[boxed]
        work_safe = self._was_active | (g - self._lbg < NEAR_BOUND)
        work_box = (w_box - box_lb < NEAR_BOUND) | (box_ub - w_box < NEAR_BOUND)
        slack_on = (q[n_u:] > 1e-6) | (lb_q[n_u:] > 0)  # slacks the previous plan used, or held above 0
        keep = self._keep_u.copy()
        # Factored: the bounds of the inputs and slacks are rows too, a working set of their own.
        work_bound = ((q - lb_q < NEAR_BOUND) | (ub_q - q < NEAR_BOUND)) if self.factored else None
        # Each round that does not settle adds a row, a bound or a slack, so this ends by the time all are in.
        for rounds in range(1, len(work_safe) + len(box_lb) + len(slack_on) + 2 + (self.n_q if self.factored else 0)):
            safe = np.flatnonzero(work_safe)
            a_safe = self._jac_q[:, safe].T
            held = (a_safe[:, n_u:] != 0).any(axis=0)  # slacks that a working row holds
            keep[n_u:] = slack_on & held
            in_box = boxed[work_box]
            # The variables kept: the inputs alone (the usual QP) as a slice, not gathered (``kept_block``).
            sel = keep if keep[n_u:].any() else self._inputs
            A = np.ascontiguousarray(np.vstack([a_safe, t_boxed[work_box]])[:, sel])
            safe_offset = g[safe] - a_safe @ q
            lower = np.concatenate([self._lbg[safe] - safe_offset, box_lb[work_box] - t[in_box]])
            upper = np.concatenate([np.minimum(self._ubg[safe] - safe_offset, INF), box_ub[work_box] - t[in_box]])
            factored = self.factored and (work_bound & keep).sum() <= FACTOR_BOUNDS * keep.sum()
            if factored:
                x_kept, lam_rows, flag = self._solve_factored(kept_block(H, keep, sel), f[sel], A, lower, upper, keep,
                                                              work_bound & keep, bounds, q[sel])
                # A Hessian too near singular for LAPACK's factor, or for DAQP's tolerances in the factored
                # form (extreme weights: an adversarial review's), gets the round again in DAQP's own form.
                factored = flag >= 1
            if not factored:
                H_kept = kept_block(H, keep, sel)
                x_kept, _, flag, info = daqp.solve(H_kept, f[sel], A, np.concatenate([ub_q[sel], upper]),
                                                   np.maximum(np.concatenate([lb_q[sel], lower]), -INF),
                                                   primal_start=q[sel])
                lam_rows = np.asarray(info["lam"])[len(H_kept):]  # (after the bounds')
            if flag < 1:
                if (held & ~slack_on).any():  # infeasible without its slacks: give the rows theirs
                    slack_on |= held
                    continue
                return None, f"qp failed (daqp exit {flag})"
            x = np.zeros(self.n_q)
            x[sel] = x_kept
            if not np.isfinite(x).all():
                return None, "qp gave a non-finite solution"
            # Every row at the new plan: safety rows linearised, velocity boxes exact.
            step = x - q
            safety = g + step @ self._jac_q
            box_now = w_box + t_boxed @ step
            late_safe = ~work_safe & (safety < self._lbg - ROW_TOLERANCE)
            late_box = ~work_box & ((box_now < box_lb - ROW_TOLERANCE) | (box_now > box_ub + ROW_TOLERANCE))
            if factored:
                late_bound = keep & ~work_bound & ((x < lb_q - ROW_TOLERANCE) | (x > ub_q + ROW_TOLERANCE))
                if late_bound.any():  # a solution beyond the bounds says little about the rows: bounds first
                    work_bound |= late_bound
                    continue
            lam_safe = lam_rows[: len(safe)]  # < 0: a row held at its bound
            wanted = held & ~keep[n_u:]  # (each only if its reduced cost is negative)
            if wanted.any():
                wanted &= H[n_u:] @ x + f[n_u:] + a_safe[:, n_u:].T @ lam_safe < -ROW_TOLERANCE
            if not (late_safe.any() or late_box.any() or wanted.any()):
                self._was_active[:] = False
                self._was_active[safe[lam_safe != 0]] = True
                self._rows_used, self._rounds = np.count_nonzero(work_safe) + np.count_nonzero(work_box), rounds
                self._factored_last = factored
                return x, "sqp step"
            work_safe |= late_safe
            work_box |= late_box
            slack_on |= wanted
        return None, "qp working set did not settle"

    @staticmethod
    def _solve_factored(H: np.ndarray, f: np.ndarray, A: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                        keep: np.ndarray, bounded: np.ndarray, bounds: tuple, q: np.ndarray):
        """The QP over the ``keep`` variables (H, f and the start q already theirs alone), rows
        ``lower <= A x <= upper`` and the bounds of the ``bounded`` variables, as DAQP solves it once
        LAPACK has factored it: with H = L L' and
        v = L' x + L^-1 f it is min |v|^2 / 2 over rows A L^-T v, the same rows shifted (DAQP's own
        reduction, done in LAPACK). Returns x, the multipliers of ``A``'s rows, DAQP's exit flag."""
        from scipy.linalg import lapack, solve_triangular  # (loaded when a factored solver is built; never in an
        # agent, whose local QPs are not factored: scipy would add 20 MB and 0.1 s of start-up to each)
        lb_q, ub_q = bounds[0], bounds[1]
        kept, on = np.flatnonzero(keep), np.flatnonzero(bounded)
        L, info = lapack.dpotrf(H, lower=1, clean=1)
        if info != 0:
            return None, None, -100  # (not positive definite: no QP solution to trust)
        rows = np.zeros((len(A) + len(on), len(kept)))
        rows[: len(A)] = A
        rows[np.arange(len(A), len(rows)), np.searchsorted(kept, on)] = 1.0
        M = solve_triangular(L, rows.T, lower=True, check_finite=False).T
        c = solve_triangular(L, f, lower=True, check_finite=False)
        shift = M @ c
        v, _, flag, out = daqp.solve(np.eye(len(kept)), np.zeros(len(kept)), M,
                                     np.minimum(np.concatenate([upper, ub_q[on]]), INF) + shift,
                                     np.maximum(np.concatenate([lower, lb_q[on]]), -INF) + shift,
                                     primal_start=L.T @ q + c)
        x = solve_triangular(L, np.asarray(v) - c, lower=True, trans="T", check_finite=False)
        return x, np.asarray(out["lam"])[: len(A)], flag

    def solve(self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> SolveResult:
        """SQP steps from the guess w0, at most ``sqp_steps``. The first step is always taken (the
        real-time iteration); later ones only if they lower the cost, damped more after each that
        does not (every iterate after the first meets the real constraints, so the cost alone
        judges them). Never raises: a failure is a result without iterations (the core's fallbacks)."""
        start = time.perf_counter()
        if not (np.isfinite(params).all() and np.isfinite(w0).all()):
            return SolveResult(w0, False, 0, 0.0, "refused: non-finite parameters or guess")
        if np.isnan(lbx).any() or np.isnan(ubx).any():
            return SolveResult(w0, False, 0, 0.0, "refused: NaN bounds")
        try:
            return self._solve(w0, params, lbx, ubx, start)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc:  # never down a drone
            self._stats = {"success": False, "iter_count": 0, "return_status": f"error: {exc}"}
            return SolveResult(w0, False, 0, time.perf_counter() - start, f"error: {type(exc).__name__}: {exc}")

    def start(self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> tuple:
        """A solve's first iterate q (the guess's inputs fitted to its positions too), the state
        offset t (w = T q + t), the bounds as the QPs take them; derivatives evaluated at q."""
        self._p[:] = params
        self._initial[1]()
        t = self._t_of_c @ self._c
        q = w0[self._free].copy()
        q[: self.n_u] = self._fit_pos @ (w0[self._pos_rows] - t[self._pos_rows]) + self._fit_inputs @ q[: self.n_u]
        boxed = self._states[np.isfinite(lbx[self._states]) | np.isfinite(ubx[self._states])]
        key = boxed.tobytes()
        t_boxed = self._boxed_rows.get(key)
        if t_boxed is None:  # (the same states every step: the velocities' boxes)
            if len(self._boxed_rows) > 8:
                self._boxed_rows.clear()
            t_boxed = self._boxed_rows[key] = self.T[boxed]
        bounds = (np.maximum(lbx[self._free], -INF), np.minimum(ubx[self._free], INF), boxed, lbx[boxed], ubx[boxed],
                  t_boxed)
        self._evaluate(q, t)
        return q, t, bounds

    def _solve(self, w0: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, start: float) -> SolveResult:
        q, t, bounds = self.start(w0, params, lbx, ubx)
        boxed = bounds[2]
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
            if taken > 0 and not float(self._cost_value[0]) <= cost:  # higher, or not a number
                for a, old in zip(self._buffers, saved):
                    a[:] = old
                damping, status = max(10 * damping, 1e-3), "sqp step rejected"
                continue
            q, cost, taken, damping, status = x, float(self._cost_value[0]), taken + 1, damping / 10, "sqp step"
        self._stats = {"success": True, "iter_count": taken, "return_status": status, "qp_rows": self._rows_used,
                       "qp_rounds": self._rounds, "qp_factored": self._factored_last, "rows": len(self._g) + len(boxed)}
        return SolveResult(self.T @ q + t, True, taken, time.perf_counter() - start, status)
