"""The QP of each SQP iteration (Algorithm 2, step (ii)), as built and solved on the tick's hot path.

One linearisation (eq. 13) gives one QP in the scaled step y = dU / tau_max, solved for several trust
regions. Three shapes, chosen by the formulation and what the backend takes (:func:`step_qp`):

- :class:`CondensedStepQP`: the states eliminated, a dense problem in N m variables. A backend with a
  kept dense call (DAQP) is called on the kept arrays; any other gets a :class:`QPProblem`.
- :class:`SparseStepQP`: the state steps kept, banded, in N (m + 8) variables; one CSC pattern per
  horizon. A backend with a kept sparse session (PIQP) keeps its solver between QPs; any other gets a
  :class:`QPProblem`.
- :class:`StageStepQP`: the same QP handed to a structured backend (HPIPM) stage by stage.

Every answer goes through :func:`companion.solvers.check_solution`. The pure builders below
(:func:`build_condensed_qp`, :func:`build_sparse_qp`) state the same QPs plainly.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from companion.core.dtmodel import NX
from companion.solvers import registry
from companion.solvers.base import QPProblem, check_solution, guarded, scale_variables
from companion.solvers.registry import solve

#: Regularisation of the restoration QP (its objective is the velocity excess in (m/s)^2).
RESTORE_REG = 1e-8


class StepQP(Protocol):
    """One SQP iteration's QP: ``build`` takes a linearisation, ``solve`` a trust region's bounds."""

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None: ...

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray: ...

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem: ...


def step_qp(N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, formulation: str, backend: str) -> StepQP:
    """The step QP for ``formulation`` solved by the installed ``backend`` (by what it takes, not its name)."""
    registry.check_formulation(backend, formulation)
    if formulation == "condensed":
        cls = CondensedStepQP
    else:
        cls = StageStepQP if registry.get(backend).structured else SparseStepQP
    return cls(N, m, q_flat, scale, backend)


class CondensedStepQP:
    """QP (14) in y = dU / tau_max with the states eliminated: a dense problem in N m variables.

    H = Gamma' Q Gamma + R, Gamma = d X(1..N) / d y (:func:`condense` in scaled units); the velocity rows
    of Gamma are the two-sided rows allowed - xv >= Gamma_v y >= -allowed - xv. A backend with a kept
    dense call (DAQP) gets the kept arrays; other backends get a :class:`QPProblem`.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        n = N * m
        self.N, self.n, self.backend = N, n, backend
        self._kept = registry.get(backend).dense_kept
        self.q_flat, self.sqrt_q = q_flat, np.sqrt(q_flat)[:, None]
        self.scale, self.scale2 = scale, scale * scale
        self.gamma = np.zeros((N * NX, n))  # blocks above the diagonal stay zero
        self.Gv = np.empty((4 * N, n))
        self._vel = self.gamma.reshape(N, NX, n)[:, 4:8, :]
        self.bu = np.empty(n + 4 * N)  # the kept call: simple bounds on y first, then the velocity rows
        self.bl = np.empty(n + 4 * N)
        self.sense = np.zeros(n + 4 * N, dtype=np.intc)
        self.H = self.f = None

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        n, gamma, Gv = self.n, self.gamma, self.Gv
        condense(A, Bs, out=gamma)
        Gv.reshape(self.N, 4, n)[:] = self._vel
        if restore_mask is not None:
            Vo = Gv[restore_mask]
            H = Vo.T @ Vo
            H.ravel()[:: n + 1] += RESTORE_REG * self.scale2
            f = -(Vo.T @ gap[restore_mask])
        else:
            Gq = gamma * self.sqrt_q
            H = Gq.T @ Gq
            H.ravel()[:: n + 1] += r * self.scale2
            f = gamma.T @ (self.q_flat * err)
            f += (r * self.scale) * du_ref
        self.H, self.f = H, f
        np.subtract(allowed, xv, out=self.bu[n:])
        np.subtract(-allowed, xv, out=self.bl[n:])

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        n = self.n
        return QPProblem(P=self.H, q=self.f, G=self.Gv, h=self.bu[n:].copy(), lb=lb, ub=ub, hl=self.bl[n:].copy())

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The step y within lb <= y <= ub; :class:`QPError` when the backend fails."""
        if self._kept is None:
            return solve(self.problem(lb, ub), self.backend).x
        n, bu, bl, Gv = self.n, self.bu, self.bl, self.Gv
        bu[:n] = ub
        bl[:n] = lb

        def problem() -> QPProblem:
            return self.problem(lb, ub)

        x, failure = guarded(self.backend, problem, self._kept, self.H, self.f, Gv, bu, bl, self.sense)
        return check_solution(x, self.backend, problem, failure=failure,
                              rows=lambda x: ((x, lb, ub), (Gv @ x, bl[n:], bu[n:])))


class SparseStepQP:
    """The same QP with the state steps kept, banded, in N (m + 8) variables ordered by stage:
    z = (y_0, dX(1), y_1, dX(2), ...).

    The equality rows dX(i+1) = A_i dX(i) + B_i y_i keep one CSC pattern for the horizon (built once);
    each linearisation writes only its values. A backend with a kept sparse session (PIQP: ``update``,
    no new symbolic factorisation) keeps its solver between QPs; other backends get a :class:`QPProblem`.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        from scipy import sparse

        w = m + NX  # variables per stage
        n_u, n_x, n = N * m, N * NX, N * w
        self.N, self.m, self.n_u, self.n_x, self.backend = N, m, n_u, n_x, backend
        session = registry.get(backend).sparse_session
        self._session = session() if session is not None else None
        self.q_flat, self.scale, self.scale2 = q_flat, scale, scale * scale
        stage = np.arange(N)[:, None] * w
        self.iy = (stage + np.arange(m)[None, :]).ravel()  # position of y_i[j] in z, in (i, j) order
        self.ix = (stage + m + np.arange(NX)[None, :]).ravel()  # of dX(i+1)[s], in (i, s) order
        self.vel = (stage + m + np.arange(4, 8)[None, :]).ravel()  # the velocities' positions
        # Equalities dX(i+1) - A_i dX(i) - B_i y_i = 0 (row block i): the CSC pattern once, with each
        # entry's source in [-B (N, 8, m) flattened, -A[1:] (N-1, 8, 8) flattened, ones].
        ib, rb, cb = np.meshgrid(np.arange(N), np.arange(NX), np.arange(m), indexing="ij")
        ia, ra, ca = np.meshgrid(np.arange(1, N), np.arange(NX), np.arange(NX), indexing="ij")
        rows = np.concatenate([(ib * NX + rb).ravel(), (ia * NX + ra).ravel(), np.arange(n_x)])
        cols = np.concatenate([ib * w + cb, (ia - 1) * w + m + ca, self.ix.reshape(N, NX)], axis=None)
        self.n_b, self.n_a = ib.size, ia.size
        label = sparse.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=(n_x, n))
        label.sort_indices()
        self._perm = label.data.astype(np.intp) - 1
        self._src = np.ones(rows.size)
        self.Aeq = sparse.csc_matrix((np.zeros(rows.size), label.indices.copy(), label.indptr.copy()), shape=(n_x, n))
        self.P = sparse.csc_matrix((np.ones(n), np.arange(n), np.arange(n + 1)), shape=(n, n))
        self.c = np.zeros(n)
        self.b = np.zeros(n_x)
        self.lb = np.full(n, -np.inf)
        self.ub = np.full(n, np.inf)
        self._changed = True

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        n_b, n_a, iy, ix = self.n_b, self.n_a, self.iy, self.ix
        src = self._src
        np.negative(Bs.ravel(), out=src[:n_b])
        np.negative(A[1:].ravel(), out=src[n_b:n_b + n_a])
        self.Aeq.data[:] = src[self._perm]
        h, c = self.P.data, self.c
        if restore_mask is not None:
            h[iy] = RESTORE_REG * self.scale2
            h[ix] = RESTORE_REG
            h[self.vel[restore_mask]] = 1.0
            c[:] = 0.0
            c[self.vel[restore_mask]] = -gap[restore_mask]
        else:
            h[iy] = r * self.scale2
            h[ix] = self.q_flat
            c[iy] = (r * self.scale) * du_ref
            c[ix] = self.q_flat * err
        self.lb[self.vel] = -allowed - xv
        self.ub[self.vel] = allowed - xv
        self._changed = True

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        lo, hi = self.lb.copy(), self.ub.copy()
        lo[self.iy], hi[self.iy] = lb, ub
        return QPProblem(P=self.P.copy(), q=self.c.copy(), A=self.Aeq.copy(), b=self.b, lb=lo, ub=hi)

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        if self._session is None:
            return solve(self.problem(lb, ub), self.backend).x[self.iy]
        self.lb[self.iy] = lb
        self.ub[self.iy] = ub

        def problem() -> QPProblem:
            return self.problem(lb, ub)

        Aeq, b, lo, hi = self.Aeq, self.b, self.lb, self.ub
        x, failure = guarded(self.backend, problem, self._session.solve, self.P, self.c, Aeq, b, lo, hi,
                             self._changed)
        self._changed = False
        x = check_solution(x, self.backend, problem, failure=failure,
                           rows=lambda x: ((x, lo, hi), (Aeq @ x, b, b)))
        return x[self.iy]


class StageStepQP:
    """The sparse QP handed to a structured backend by stage (HPIPM, companion.solvers.hpipm): a
    Riccati recursion per interior-point iteration, so the cost of a QP grows linearly in N.

    Stage i's input is y_i, its state dX(i) (none at i = 0); the Hessian is diagonal, the velocity bounds
    are bounds on dX. Only what changed is copied in: the dynamics and gradients per linearisation, the
    diagonals when r or the restoration step changes them, the bounds per QP.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        self.N, self.m, self.backend = N, m, backend
        self.q_flat, self.scale, self.scale2 = q_flat, scale, scale * scale
        self.h = registry.get(backend).stages(N, m, NX, np.arange(4, 8))
        self._hess_sent = None  # (Qd, Rd) the backend has
        self._args = None

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        h, N, m = self.h, self.N, self.m
        np.copyto(h.Bt, Bs.transpose(0, 2, 1))
        np.copyto(h.At[1:], A[1:].transpose(0, 2, 1))
        Qd, Rd = h.Qd, h.Rd
        if restore_mask is not None:
            Rd[:] = (RESTORE_REG * self.scale2).reshape(N, m)
            Qd[:] = RESTORE_REG
            qv = np.zeros(4 * N)
            Qd[:, 4:8] = np.where(restore_mask, 1.0, RESTORE_REG).reshape(N, 4)
            qv[restore_mask] = -gap[restore_mask]
            h.q[:] = 0.0
            h.q[:, 4:8] = qv.reshape(N, 4)
            h.r[:] = 0.0
        else:
            Rd[:] = (r * self.scale2).reshape(N, m)
            Qd[:] = self.q_flat.reshape(N, NX)
            np.multiply(self.q_flat, err, out=h.q.reshape(-1))
            np.multiply(r * self.scale, du_ref, out=h.r.reshape(-1))
        np.subtract(-allowed, xv, out=h.lbx.reshape(-1))
        np.subtract(allowed, xv, out=h.ubx.reshape(-1))
        sent = self._hess_sent
        new_h = sent is None or not (np.array_equal(sent[0], Qd) and np.array_equal(sent[1], Rd))
        h.load(hessian=new_h)
        if new_h:
            self._hess_sent = (Qd.copy(), Rd.copy())
        self._args = (A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap)

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        """The QP the backend was given, as a plain sparse problem in (y, dX) (for errors and tests)."""
        return sparse_step_qp(*self._args, self.q_flat, self.scale, lb, ub)

    def _load_and_solve(self, lb: np.ndarray, ub: np.ndarray):
        h = self.h
        np.copyto(h.lbu.reshape(-1), lb)
        np.copyto(h.ubu.reshape(-1), ub)
        h.load_bounds()
        return h.solve()

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        h = self.h

        def problem() -> QPProblem:
            return self.problem(lb, ub)

        u, x = guarded(self.backend, problem, self._load_and_solve, lb, ub)
        failure = None if h.status == "success" else f"{h.status} after {h.iterations} iterations"
        xv_step = x[:, 4:8].ravel()
        return check_solution(u.ravel().copy(), self.backend, problem, failure=failure,
                              rows=lambda y: ((y, lb, ub), (xv_step, h.lbx.ravel(), h.ubx.ravel())))


def build_condensed_qp(gamma, vel_rows, err, q_flat, r, du_ref, xv, allowed, restore_mask, gap) -> QPProblem:
    """The QP (14) in the step dU = U - U_bar, condensed: the states eliminated through Gamma.

    Args:
        gamma: d X(1..N) / d U (N*8, N*m), from :func:`condense`.
        vel_rows: the rows of gamma that are velocities.
        err: X(1..N) - X_ref flattened (N*8,); q_flat: the diagonal of Q over the horizon.
        r: the input weight; du_ref: U_bar - U_d flattened.
        xv, allowed: the predicted velocities and their (possibly relaxed) bounds, flattened.
        restore_mask: velocity entries to pull back to the box (restoration step) or None.
        gap: per velocity entry, the change that reaches the box.

    The input bounds (box and trust region) are added by :func:`with_input_bounds`.
    """
    n_u = gamma.shape[1]
    V = gamma[vel_rows]
    if restore_mask is not None:
        Vo = V[restore_mask]
        P = Vo.T @ Vo + RESTORE_REG * np.eye(n_u)
        q = -(Vo.T @ gap[restore_mask])
    else:
        P = gamma.T @ (q_flat[:, None] * gamma) + r * np.eye(n_u)
        q = gamma.T @ (q_flat * err) + r * du_ref
    return QPProblem(P=P, q=q, G=V, h=allowed - xv, hl=-allowed - xv)


def build_sparse_qp(A, B, err, q_flat, r, du_ref, xv, allowed, restore_mask, gap) -> QPProblem:
    """The same QP with the state steps dX(1..N) kept as variables: z = (dU, dX).

    dX(i+1) = A_i dX(i) + B_i dU(i) (dX(0) = 0) are equality rows, the velocity constraints become
    bounds on dX, and the Hessian is diagonal: the problem is banded and its size grows linearly in N,
    where the condensed one grows as N^2. Shapes: A (N, 8, 8), B (N, 8, m).
    """
    from scipy import sparse

    N, n, m = B.shape
    n_u, n_x = N * m, N * n
    # Equalities: dX_i - A_i dX_{i-1} - B_i dU_i = 0.
    ib, rb, cb = np.meshgrid(np.arange(N), np.arange(n), np.arange(m), indexing="ij")
    rows_b, cols_b, vals_b = (ib * n + rb).ravel(), (ib * m + cb).ravel(), -B.ravel()
    ia, ra, ca = np.meshgrid(np.arange(1, N), np.arange(n), np.arange(n), indexing="ij")
    rows_a, cols_a, vals_a = (ia * n + ra).ravel(), (n_u + (ia - 1) * n + ca).ravel(), -A[1:].ravel()
    eye = np.arange(n_x)
    Aeq = sparse.csc_matrix((np.concatenate([vals_b, vals_a, np.ones(n_x)]),
                             (np.concatenate([rows_b, rows_a, eye]), np.concatenate([cols_b, cols_a, n_u + eye]))),
                            shape=(n_x, n_u + n_x))
    vel = (np.arange(N)[:, None] * n + np.arange(4, 8)[None, :]).ravel()
    if restore_mask is not None:
        hx = np.full(n_x, RESTORE_REG)
        hx[vel[restore_mask]] = 1.0
        P = sparse.diags(np.concatenate([np.full(n_u, RESTORE_REG), hx])).tocsc()
        qx = np.zeros(n_x)
        qx[vel[restore_mask]] = -gap[restore_mask]
        q = np.concatenate([np.zeros(n_u), qx])
    else:
        P = sparse.diags(np.concatenate([np.full(n_u, r), q_flat])).tocsc()
        q = np.concatenate([r * du_ref, q_flat * err])
    lb, ub = np.full(n_u + n_x, -np.inf), np.full(n_u + n_x, np.inf)
    lb[n_u + vel], ub[n_u + vel] = -allowed - xv, allowed - xv
    return QPProblem(P=P, q=q, A=Aeq, b=np.zeros(n_x), lb=lb, ub=ub)


def sparse_step_qp(A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap, q_flat, scale, lb, ub) -> QPProblem:
    """The sparse QP in the SQP's variables: y = dU / tau_max (``Bs`` = B tau_max) and dX, with
    lb <= y <= ub; :func:`build_sparse_qp` in physical units, scaled by :func:`scale_variables`."""
    m = Bs.shape[2]
    base = build_sparse_qp(A, Bs / scale[:m], err, q_flat, r, du_ref, xv, allowed, restore_mask, gap)
    d = np.concatenate([scale, np.ones(len(q_flat))])
    return scale_variables(with_input_bounds(base, lb * scale, ub * scale), d)


def with_input_bounds(base: QPProblem, lb_u: np.ndarray, ub_u: np.ndarray) -> QPProblem:
    """``base`` with the bounds on dU (the first variables) set; bounds on other variables kept."""
    if base.lb is None:
        return QPProblem(base.P, base.q, base.G, base.h, lb_u, ub_u, base.A, base.b, base.hl)
    k = len(lb_u)
    return QPProblem(base.P, base.q, base.G, base.h, np.concatenate([lb_u, base.lb[k:]]),
                     np.concatenate([ub_u, base.ub[k:]]), base.A, base.b, base.hl)


def condense(A: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Sensitivity of the stacked states x(1..N) to the stacked inputs u(0..N-1) along eq. (13).

    Block (i, j) is A_i ... A_{j+1} B_j for j <= i, zero above the diagonal. Shapes: A (N, n, n),
    B (N, n, m) -> (N n, N m). ``out``: an array of that shape to write into (its blocks above the
    diagonal must be zero; they are not written).
    """
    N, n, m = B.shape
    gamma = np.zeros((N * n, N * m)) if out is None else out
    gamma[0:n, 0:m] = B[0]
    for i in range(1, N):
        rows = slice(i * n, (i + 1) * n)
        np.matmul(A[i], gamma[(i - 1) * n : i * n, : i * m], out=gamma[rows, : i * m])
        gamma[rows, i * m : (i + 1) * m] = B[i]
    return gamma
