"""Dense QP problems and their backends (through qpsolvers).

``QPProblem`` is a plain, printable data object (minimise 1/2 x'Px + q'x s.t. Gx <= h, Ax = b,
lb <= x <= ub; the matrices dense arrays or scipy sparse); :func:`solve` hands it to a named backend,
dense to the dense solvers, CSC to the sparse ones. Unknown names are answered with the installed ones;
third-party failures are re-raised as :class:`QPError` carrying the problem and the status.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: Backends offered, in order of preference when several are installed.
PREFERRED = ("daqp", "quadprog", "proxqp", "piqp", "clarabel", "osqp", "highs")
#: Wall-clock limit given to HiGHS per QP [s].
HIGHS_TIME_LIMIT_S = 0.5
#: Other names users know backends by.
ALIASES = {"proxsuite": "proxqp"}


@dataclass
class QPProblem:
    P: np.ndarray
    q: np.ndarray
    G: np.ndarray | None = None
    h: np.ndarray | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    #: Lower bounds of the G rows (``hl <= G x <= h``), or None for ``G x <= h`` alone. DAQP takes the
    #: two-sided rows as they are; the other backends get them stacked as [G; -G] x <= [h; -hl].
    hl: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    def one_sided(self) -> QPProblem:
        """The same problem with two-sided G rows stacked into G x <= h form."""
        if self.hl is None or self.G is None:
            return self
        from scipy import sparse

        G = sparse.vstack([self.G, -self.G]).tocsc() if sparse.issparse(self.G) else np.vstack([self.G, -self.G])
        return QPProblem(self.P, self.q, G, np.concatenate([self.h, -self.hl]), self.lb, self.ub, self.A, self.b)


def scale_variables(problem: QPProblem, d: np.ndarray) -> QPProblem:
    """The same problem in y = x / d (x = d * y): P' = D P D, q' = D q, G' = G D, A' = A D.

    The SQP's variables are forces of up to 200 N, so P is ~1e-4 and q ~1e-2 in absolute terms; the
    first-order backends (OSQP, ProxQP) stop on absolute tolerances and fail on that. In units of the
    thrust limits every entry is of order one.
    """
    from scipy import sparse

    d = np.asarray(d, dtype=float)

    def right(M):
        if M is None:
            return None
        return (M @ sparse.diags(d)).tocsc() if sparse.issparse(M) else M * d[None, :]

    if sparse.issparse(problem.P):
        Dm = sparse.diags(d)
        P = (Dm @ problem.P @ Dm).tocsc()
    else:
        P = problem.P * d[:, None] * d[None, :]
    lb = None if problem.lb is None else problem.lb / d
    ub = None if problem.ub is None else problem.ub / d
    return QPProblem(P, problem.q * d, right(problem.G), problem.h, lb, ub, right(problem.A), problem.b,
                     problem.hl)


@dataclass
class QPSolution:
    x: np.ndarray
    backend: str
    solve_time: float


class QPError(RuntimeError):
    """The backend failed (raised, returned no solution, or returned a non-finite one)."""

    def __init__(self, message: str, problem: QPProblem, backend: str) -> None:
        super().__init__(f"{backend}: {message}")
        self.problem = problem
        self.backend = backend


@lru_cache(maxsize=1)
def available_backends() -> tuple[str, ...]:
    import qpsolvers

    installed = set(qpsolvers.available_solvers)
    return tuple(name for name in PREFERRED if name in installed)


#: Backends the controller calls itself on the sparse formulation's stage structure, not through
#: qpsolvers (companion.core.hpipm: a Riccati recursion per interior-point iteration).
STRUCTURED = ("hpipm",)


@lru_cache(maxsize=1)
def structured_backends() -> tuple[str, ...]:
    from companion.core import hpipm

    return ("hpipm",) if hpipm.available() else ()


def controller_backends() -> tuple[str, ...]:
    """Every backend the NMPC can use: the qpsolvers ones, then the structured ones (sparse only)."""
    return available_backends() + structured_backends()


def check_backend(name: str) -> str:
    """The name of an installed backend (qpsolvers or structured), or a ValueError listing them."""
    name = ALIASES.get(name, name)
    if name in available_backends() or (name in STRUCTURED and name in structured_backends()):
        return name
    hint = ("" if name not in STRUCTURED else
            f" ({name} needs its library: install the 'fast' extra, or set COMPANION_HPIPM_LIB)")
    raise ValueError(f"unknown or uninstalled QP backend {name!r}{hint}; installed: "
                     f"{', '.join(controller_backends())}")


#: Backends that take only sparse matrices, and those that take only dense ones; the others (proxqp,
#: piqp) get the problem as it is built: dense when condensed, sparse in the sparse formulation.
_SPARSE = {"osqp", "clarabel", "highs"}
_DENSE = {"daqp", "quadprog"}


def _daqp_direct(problem: QPProblem) -> np.ndarray | None:
    """DAQP called without qpsolvers' generic layer (what its adapter does, for dense problems).

    The generic layer costs about as much as DAQP's own solve on these 40-variable problems.
    """
    import daqp

    n = problem.n
    rows = [problem.G] if problem.G is not None else []
    upper = [problem.h] if problem.G is not None else []
    if problem.A is not None:
        rows.append(problem.A)
        upper.append(problem.b)
    C = np.vstack(rows) if rows else np.zeros((0, n))
    ms = n if (problem.lb is not None or problem.ub is not None) else 0
    bupper = np.empty(ms + C.shape[0])
    blower = np.full(ms + C.shape[0], -1e30)
    if problem.hl is not None and problem.G is not None:
        blower[ms: ms + problem.G.shape[0]] = problem.hl
    if ms:
        bupper[:ms] = problem.ub if problem.ub is not None else 1e30
        if problem.lb is not None:
            blower[:ms] = problem.lb
    if upper:
        bupper[ms:] = np.concatenate(upper)
    sense = np.zeros(len(bupper), dtype=np.intc)
    if problem.A is not None:
        sense[len(bupper) - problem.A.shape[0]:] = 5  # equality rows
    x, _obj, exitflag, _info = daqp.solve(np.ascontiguousarray(problem.P), problem.q, np.ascontiguousarray(C),
                                          bupper, blower, sense)
    return np.asarray(x) if exitflag > 0 else None


def solve(problem: QPProblem, backend: str) -> QPSolution:
    """Solve with ``backend``; raises :class:`QPError` on any failure."""
    import qpsolvers
    from scipy import sparse

    t0 = time.perf_counter()
    if backend == "daqp":  # the fast path: no generic layer; DAQP is dense
        dense = QPProblem(*(M.toarray() if sparse.issparse(M) else M for M in (problem.P, problem.q, problem.G,
                                                                               problem.h, problem.lb, problem.ub,
                                                                               problem.A, problem.b, problem.hl)))
        try:
            x = _daqp_direct(dense)
        except Exception as exc:  # noqa: BLE001
            raise QPError(f"raised {type(exc).__name__}: {exc}", problem, backend) from exc
        return _checked(problem, x, backend, t0)
    original, problem = problem, problem.one_sided()
    P, G, A = problem.P, problem.G, problem.A
    if backend in _SPARSE:
        P, G, A = (sparse.csc_matrix(M) if M is not None and not sparse.issparse(M) else M for M in (P, G, A))
    elif backend in _DENSE:
        P, G, A = (M.toarray() if M is not None and sparse.issparse(M) else M for M in (P, G, A))
    elif sparse.issparse(P):  # flexible backends: all sparse or all dense
        P, G, A = (sparse.csc_matrix(M) if M is not None else None for M in (P, G, A))
    kwargs: dict = {}
    if backend == "osqp":
        kwargs = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000, "polish": False, "verbose": False}
    elif backend == "proxqp":
        kwargs = {"eps_abs": 1e-7, "eps_rel": 0.0}
    elif backend == "highs":
        # HiGHS's QP solver was seen to run for minutes on one of these problems: bound it.
        kwargs = {"time_limit": HIGHS_TIME_LIMIT_S, "output_flag": False}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = qpsolvers.solve_qp(P, problem.q, G, problem.h, A, problem.b, lb=problem.lb, ub=problem.ub,
                                   solver=backend, **kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend failure (even a Rust panic) becomes a QPError
        raise QPError(f"raised {type(exc).__name__}: {exc}", original, backend) from exc
    return _checked(original, x, backend, t0)


def _checked(problem: QPProblem, x, backend: str, t0: float) -> QPSolution:
    if x is None:
        raise QPError("no solution (infeasible or not converged)", problem, backend)
    x = np.asarray(x, dtype=float)
    if x.shape != (problem.n,) or not np.all(np.isfinite(x)):
        raise QPError("returned a non-finite or malformed solution", problem, backend)
    excess = constraint_excess(problem, x)
    if excess > FEASIBILITY_TOL:
        raise QPError(f"returned a point that violates the constraints by {excess:.2e}", problem, backend)
    return QPSolution(x, backend, time.perf_counter() - t0)


#: A backend's answer is refused when it leaves a constraint by more than this (in the problem's units).
FEASIBILITY_TOL = 1e-5


def constraint_excess(problem: QPProblem, x: np.ndarray) -> float:
    """The largest violation of any constraint at ``x`` (0 when feasible)."""
    worst = 0.0
    if problem.G is not None and problem.h is not None:
        gx = problem.G @ x
        worst = max(worst, float(np.max(gx - problem.h, initial=0.0)))
        if problem.hl is not None:
            worst = max(worst, float(np.max(problem.hl - gx, initial=0.0)))
    if problem.A is not None and problem.b is not None:
        worst = max(worst, float(np.max(np.abs(problem.A @ x - problem.b), initial=0.0)))
    if problem.lb is not None:
        worst = max(worst, float(np.max(problem.lb - x, initial=0.0)))
    if problem.ub is not None:
        worst = max(worst, float(np.max(x - problem.ub, initial=0.0)))
    return worst
