"""Dense QP problems and their backends (through qpsolvers).

``QPProblem`` is a plain, printable data object (minimise 1/2 x'Px + q'x s.t. Gx <= h, lb <= x <= ub);
:func:`solve` hands it to a named backend. Unknown names are answered with the installed ones;
third-party failures are re-raised as :class:`QPError` carrying the problem and the status.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: Backends offered, in order of preference when several are installed.
PREFERRED = ("daqp", "quadprog", "proxqp", "clarabel", "osqp", "highs")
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

    @property
    def n(self) -> int:
        return int(self.q.shape[0])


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


def check_backend(name: str) -> str:
    """The qpsolvers name of an installed backend, or a ValueError listing the installed ones."""
    name = ALIASES.get(name, name)
    if name not in available_backends():
        raise ValueError(f"unknown or uninstalled QP backend {name!r}; installed: {', '.join(available_backends())}")
    return name


_SPARSE = {"osqp", "clarabel", "highs"}


def solve(problem: QPProblem, backend: str) -> QPSolution:
    """Solve with ``backend``; raises :class:`QPError` on any failure."""
    import qpsolvers

    t0 = time.perf_counter()
    P, G = problem.P, problem.G
    if backend in _SPARSE:
        from scipy import sparse

        P = sparse.csc_matrix(P)
        G = sparse.csc_matrix(G) if G is not None else None
    kwargs = {}
    if backend == "osqp":
        kwargs = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000, "polish": True}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = qpsolvers.solve_qp(P, problem.q, G, problem.h, lb=problem.lb, ub=problem.ub, solver=backend, **kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend failure (even a Rust panic) becomes a QPError
        raise QPError(f"raised {type(exc).__name__}: {exc}", problem, backend) from exc
    if x is None:
        raise QPError("no solution (infeasible or not converged)", problem, backend)
    x = np.asarray(x, dtype=float)
    if x.shape != (problem.n,) or not np.all(np.isfinite(x)):
        raise QPError("returned a non-finite or malformed solution", problem, backend)
    return QPSolution(x, backend, time.perf_counter() - t0)
