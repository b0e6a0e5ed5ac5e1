"""PIQP (a proximal interior-point solver): generic QPs through qpsolvers, and a kept sparse solver.

:class:`SparseSession` keeps one ``piqp.SparseSolver`` for the banded step QP of a horizon: set up once
(its symbolic factorisation), then ``update`` with the values that changed. That needs PIQP >= 0.6
(``update()`` and ``setup(..., h_l, h_u, x_l, x_u)``); with an older PIQP only the generic path is offered.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import piqp

from companion.solvers import qpsolvers_
from companion.solvers.registry import Backend

#: PIQP's settings for the kept solver. Its Ruiz equilibration (10 passes per update, an eighth of a QP at
#: N = 160) is skipped: the variables are already in units of order one. Its multistage KKT backend
#: was tried and hit its iteration limit on 5 % of the N = 160 QPs (NN-1), where the default LDL' never did.
PIQP_SETTINGS: dict = {"preconditioner_iter": 0}


def kept_supported() -> bool:
    """PIQP's solver object with update() and setup(..., h_l, h_u, x_l, x_u) (PIQP >= 0.6)."""
    version = tuple(int(p) for p in piqp.__version__.split(".")[:2] if p.isdigit())
    return version >= (0, 6) and hasattr(piqp.SparseSolver, "update")


def entry(spec: Backend) -> Backend:
    spec = qpsolvers_.entry(spec)
    return replace(spec, sparse_session=SparseSession if kept_supported() else None)


class SparseSession:
    """A PIQP sparse solver kept between the QPs of one horizon (the pattern of P and A fixed)."""

    def __init__(self) -> None:
        self._solver = None
        self._h_sent: np.ndarray | None = None  # the Hessian values PIQP has

    def reset(self) -> None:
        """Forget the solver (the next QP sets one up)."""
        self._solver = None

    def solve(self, P, c, A, b, lb, ub, changed: bool) -> tuple[np.ndarray | None, str | None]:
        """min 1/2 z'Pz + c'z s.t. A z = b, lb <= z <= ub. ``changed``: P, c, A or the bounds other than
        those of this call changed since the last QP (a new linearisation). Raises what PIQP raises (and
        then forgets the solver)."""
        try:
            if self._solver is None:
                solver = piqp.SparseSolver()
                solver.settings.verbose = False
                for k, v in PIQP_SETTINGS.items():
                    setattr(solver.settings, k, v)
                solver.setup(P, c, A, b, None, None, None, lb, ub)
                self._h_sent = P.data.copy()
                self._solver = solver
            elif changed:
                new_p = not np.array_equal(P.data, self._h_sent)  # only r or restoration changes it
                self._solver.update(P=P if new_p else None, c=c, A=A, x_l=lb, x_u=ub)
                if new_p:
                    self._h_sent[:] = P.data
            else:
                self._solver.update(x_l=lb, x_u=ub)
            status = self._solver.solve()
        except Exception:
            self._solver = None
            raise
        if status != piqp.PIQP_SOLVED:
            return None, str(status)
        return np.asarray(self._solver.result.x, dtype=float), None
