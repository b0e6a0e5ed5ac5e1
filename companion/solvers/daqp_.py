"""DAQP (a dual active-set solver for dense QPs), called directly, without qpsolvers' generic layer.

The generic layer costs about as much as DAQP's own solve on these 40-variable problems. DAQP takes
two-sided rows as they are: simple bounds on the first variables, then the rows ``lower <= C x <=
upper`` (``sense`` 5 marks an equality row). :func:`solve_kept` is the condensed step QP's call on its
kept arrays; :func:`solve_problem` builds those arrays from a :class:`QPProblem`. ``daqp.solve`` is looked
up at each call, so a test may replace it.
"""

from __future__ import annotations

from dataclasses import replace

import daqp
import numpy as np

from companion.solvers.base import QPProblem
from companion.solvers.registry import Backend

#: What DAQP takes for an absent bound.
INFINITY = 1e30


def entry(spec: Backend) -> Backend:
    return replace(spec, solve=solve_problem, dense_kept=solve_kept)


def solve_kept(H, f, C, upper, lower, sense) -> tuple[np.ndarray | None, str | None]:
    """DAQP on arrays in its layout; (x, None), or (None, why) when it found no solution."""
    x, _obj, exitflag, _info = daqp.solve(H, f, C, upper, lower, sense)
    if exitflag <= 0:
        return None, "infeasible or not converged"
    return np.asarray(x, dtype=float), None


def solve_problem(problem: QPProblem) -> tuple[np.ndarray | None, str | None]:
    """DAQP on ``problem`` (sparse matrices made dense first)."""
    from scipy import sparse

    p = QPProblem(*(M.toarray() if sparse.issparse(M) else M for M in (problem.P, problem.q, problem.G, problem.h,
                                                                      problem.lb, problem.ub, problem.A, problem.b,
                                                                      problem.hl)))
    n = p.n
    rows = [p.G] if p.G is not None else []
    upper = [p.h] if p.G is not None else []
    if p.A is not None:
        rows.append(p.A)
        upper.append(p.b)
    C = np.vstack(rows) if rows else np.zeros((0, n))
    ms = n if (p.lb is not None or p.ub is not None) else 0
    bupper = np.empty(ms + C.shape[0])
    blower = np.full(ms + C.shape[0], -INFINITY)
    if p.hl is not None and p.G is not None:
        blower[ms: ms + p.G.shape[0]] = p.hl
    if ms:
        bupper[:ms] = p.ub if p.ub is not None else INFINITY
        if p.lb is not None:
            blower[:ms] = p.lb
    if upper:
        bupper[ms:] = np.concatenate(upper)
    sense = np.zeros(len(bupper), dtype=np.intc)
    if p.A is not None:
        sense[len(bupper) - p.A.shape[0]:] = 5  # equality rows
    return solve_kept(np.ascontiguousarray(p.P), p.q, np.ascontiguousarray(C), bupper, blower, sense)
