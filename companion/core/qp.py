"""The QP types and backends as the core has always imported them; they live in :mod:`companion.solvers`.

``QPProblem``, ``QPError``, :func:`solve` and the answer check are :mod:`companion.solvers.base`'s; the
backends by name (installed ones, their fixed numbers, capabilities and swap order) are
:mod:`companion.solvers.registry`'s. The names below stay for the modules and tests that import them.
"""

from __future__ import annotations

from companion.solvers.base import (
    FEASIBILITY_TOL,
    QPError,
    QPProblem,
    QPSolution,
    check_solution,
    constraint_excess,
    guarded,
    scale_variables,
)
from companion.solvers.registry import (
    CATALOGUE,
    FORMULATIONS,
    HIGHS_TIME_LIMIT_S,
    Backend,
    available_backends,
    by_number,
    check_backend,
    check_formulation,
    controller_backends,
    fallback_order,
    get,
    installed,
    known,
    number,
    numbered,
    solve,
    structured_backends,
)

#: Backends solving a QPProblem, in order of preference (their numbers) when several are installed.
PREFERRED = tuple(b.name for b in CATALOGUE if not b.structured)
#: Backends the controller calls on the sparse formulation's stage structure, not with a QPProblem.
STRUCTURED = tuple(b.name for b in CATALOGUE if b.structured)
#: Other names users know backends by.
ALIASES = {alias: b.name for b in CATALOGUE for alias in b.aliases}

__all__ = [
    "ALIASES", "CATALOGUE", "FEASIBILITY_TOL", "FORMULATIONS", "HIGHS_TIME_LIMIT_S", "PREFERRED", "STRUCTURED",
    "Backend", "QPError", "QPProblem", "QPSolution", "available_backends", "by_number", "check_backend",
    "check_formulation", "check_solution", "constraint_excess", "controller_backends", "fallback_order", "get",
    "guarded", "installed", "known", "number", "numbered", "scale_variables", "solve", "structured_backends",
]
