"""QP solvers: the problem and answer types, the one answer check, and the backends by name.

Below the numeric core: ``companion.core`` imports this package, never the reverse, and nothing here
imports anything else of ``companion`` (nor pymavlink, torch or python-can). Backends are in
:mod:`companion.solvers.registry`; each adapter module (``daqp_``, ``piqp_``, ``qpsolvers_``, ``hpipm``)
imports its library itself, on first use.
"""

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

__all__ = [
    "CATALOGUE", "FEASIBILITY_TOL", "FORMULATIONS", "Backend", "QPError", "QPProblem", "QPSolution",
    "available_backends", "by_number", "check_backend", "check_formulation", "check_solution",
    "constraint_excess", "controller_backends", "fallback_order", "get", "guarded", "installed", "known",
    "number", "numbered", "scale_variables", "solve", "structured_backends",
]
