"""Backends called through qpsolvers' generic ``solve_qp`` (quadprog, proxqp, clarabel, osqp, highs;
piqp's generic path too).

The problem reaches each in the matrices it takes (:attr:`Backend.takes`): dense ones get arrays, sparse
ones CSC, the others the problem as it was built (all sparse or all dense). Two-sided rows are stacked
one-sided first. ``solve_qp`` is looked up at each call, so a test may replace it.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from functools import partial

import numpy as np
import qpsolvers

from companion.solvers.base import QPProblem
from companion.solvers.registry import Backend


def entry(spec: Backend) -> Backend:
    """``spec`` with its generic solve; ImportError when qpsolvers does not have it."""
    if spec.name not in qpsolvers.available_solvers:
        raise ImportError(f"qpsolvers has no {spec.name}")
    return replace(spec, solve=partial(solve_qp, name=spec.name, takes=spec.takes, options=dict(spec.options)))


def as_taken(problem: QPProblem, takes: str) -> tuple:
    """(P, G, A) of the one-sided ``problem`` in the matrices a backend that ``takes`` them wants."""
    from scipy import sparse

    P, G, A = problem.P, problem.G, problem.A
    if takes == "sparse":
        return tuple(sparse.csc_matrix(M) if M is not None and not sparse.issparse(M) else M for M in (P, G, A))
    if takes == "dense":
        return tuple(M.toarray() if M is not None and sparse.issparse(M) else M for M in (P, G, A))
    if sparse.issparse(P):  # flexible backends: all sparse or all dense
        return tuple(sparse.csc_matrix(M) if M is not None else None for M in (P, G, A))
    return P, G, A


def solve_qp(problem: QPProblem, *, name: str, takes: str, options: dict) -> tuple[np.ndarray | None, None]:
    """qpsolvers' answer for ``problem`` (None: none found); raises what the backend raises."""
    one = problem.one_sided()
    P, G, A = as_taken(one, takes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x = qpsolvers.solve_qp(P, one.q, G, one.h, A, one.b, lb=one.lb, ub=one.ub, solver=name, **options)
    return x, None
