"""What every QP backend shares: the problem, the answer, the error and the one answer check.

``QPProblem`` is a plain, printable data object (minimise 1/2 x'Px + q'x s.t. hl <= Gx <= h, Ax = b,
lb <= x <= ub; the matrices dense arrays or scipy sparse). :func:`check_solution` is the only place an
answer is judged: found, of the right shape, finite, within the constraints by :data:`FEASIBILITY_TOL`;
the generic solve, the kept solvers of the SQP's step QPs and the structured backends all call it.
Third-party failures become :class:`QPError` carrying the problem and the backend (:func:`guarded`).

Nothing here imports a backend, nor anything of ``companion``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

#: A backend's answer is refused when it leaves a constraint by more than this (in the problem's units).
FEASIBILITY_TOL = 1e-5

_max = np.maximum.reduce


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
    """The backend failed (raised, returned no solution, or returned a non-finite or infeasible one)."""

    def __init__(self, message: str, problem: QPProblem, backend: str) -> None:
        super().__init__(f"{backend}: {message}")
        self.problem = problem
        self.backend = backend


#: A problem, or a function that builds it (kept solvers build theirs only to report a refusal).
ProblemOrBuilder = QPProblem | Callable[[], QPProblem]
#: (values, lower, upper): ``lower <= values <= upper`` must hold; either bound may be None.
Row = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]


def _built(problem: ProblemOrBuilder) -> QPProblem:
    return problem if isinstance(problem, QPProblem) else problem()


def problem_rows(problem: QPProblem, x: np.ndarray) -> list[Row]:
    """The constraints of ``problem`` at ``x`` as rows (bounds, G rows, equalities)."""
    rows: list[Row] = [(x, problem.lb, problem.ub)]
    if problem.G is not None and problem.h is not None:
        rows.append((problem.G @ x, problem.hl, problem.h))
    if problem.A is not None and problem.b is not None:
        rows.append((problem.A @ x, problem.b, problem.b))
    return rows


def excess(rows: Iterable[Row]) -> float:
    """The largest violation over ``rows`` (0 when every row holds; NaN when any value is NaN)."""
    worst = 0.0
    for values, lower, upper in rows:
        if lower is not None:
            e = float(_max(lower - values, initial=0.0))
            if not e <= worst:
                if e != e:  # NaN
                    return e
                worst = e
        if upper is not None:
            e = float(_max(values - upper, initial=0.0))
            if not e <= worst:
                if e != e:
                    return e
                worst = e
    return worst


def constraint_excess(problem: QPProblem, x: np.ndarray) -> float:
    """The largest violation of any constraint at ``x`` (0 when feasible)."""
    return excess(problem_rows(problem, x))


def check_solution(x, backend: str, problem: ProblemOrBuilder, *, failure: str | None = None,
                   rows: Callable[[np.ndarray], Iterable[Row]] | None = None) -> np.ndarray:
    """The one answer check: ``x`` as a float array, or :class:`QPError`.

    Args:
        x: the backend's answer; None when it found none.
        backend: its name (in the error).
        problem: the problem it solved, or a function that builds it (called only on a refusal).
        failure: the backend's own word for why it found no solution (its status), or None when it
            reported one.
        rows: the constraints to check at x, for kept solvers whose data live in their own arrays
            (default: the problem's constraints, :func:`problem_rows`).

    Refused: no solution (``x`` None or ``failure`` given), a malformed or non-finite ``x``, or one that
    leaves a constraint by more than :data:`FEASIBILITY_TOL`.
    """
    if failure is not None or x is None:
        raise QPError(f"no solution ({failure or 'infeasible or not converged'})", _built(problem), backend)
    x = np.asarray(x, dtype=float)
    # x @ x is not finite when an entry is not (or beyond 1e154, no answer to these problems either).
    if x.ndim != 1 or (isinstance(problem, QPProblem) and x.shape[0] != problem.n) or not math.isfinite(x @ x):
        raise QPError("returned a non-finite or malformed solution", _built(problem), backend)
    worst = excess(rows(x) if rows is not None else problem_rows(_built(problem), x))
    if not worst <= FEASIBILITY_TOL:  # also NaN
        raise QPError(f"returned a point that violates the constraints by {worst:.2e}", _built(problem), backend)
    return x


def guarded(backend: str, problem: ProblemOrBuilder, fn: Callable, *args, **kwargs):
    """``fn(*args, **kwargs)``, with any exception it raises re-raised as :class:`QPError` ``from`` it."""
    try:
        return fn(*args, **kwargs)
    except QPError:
        raise
    except Exception as exc:  # noqa: BLE001 - any backend failure becomes a QPError
        raise QPError(f"raised {type(exc).__name__}: {exc}", _built(problem), backend) from exc
