"""Discrete-time models x(k+1) = phi(x(k), u(k)) with the linearisation of eq. (13).

Three kinds share one interface (:class:`DTModel`):

* :class:`InvariantNeuralDTModel` (form ``heading-invariant``, the default): eq. (3) depends on psi only
  through the rotation of (u, v) into (x', y'), so over one period x(k+1) = (p + R(psi) g_p, psi + g_psi,
  g_nu) exactly, for a function g(nu, u) of the body-frame velocities nu = (u, v, w, r) and the input
  alone. One hidden tanh layer (eq. 11) learns g; the rotation is applied analytically, with its exact
  Jacobian in eq. (13). Nothing is wrapped: psi stays on its branch, and a prediction through +-pi is
  as good as one through 0.
* :class:`NeuralDTModel` (form ``paper``): the network of eq. (11)/(12) as the paper states it,
  ``x+ = A_bar x + W_o tanh(W_chi chi + W_u u + b) + c`` with chi = (psi, u, v, w, r). Its psi input is
  wrapped to [-pi, pi), the range it was trained on, so a prediction that crosses the wrap jumps by
  the network's error there: kept to reproduce Table 2.
* :class:`RK4DTModel`: classical RK4 on the continuous model, the baseline of Table 2.

``u`` is always the combined input tau + d [N, N, N, N m].

Modules: base (the protocol, the sizes, FORMS), invariant, paper, rk4. Every name is importable from here.
"""

from companion.core.dtmodel.base import FORMS, NCHI, NNU, NU, NX, DTModel
from companion.core.dtmodel.invariant import InvariantNeuralDTModel, InvariantRollout
from companion.core.dtmodel.paper import NeuralDTModel, NeuralRollout
from companion.core.dtmodel.rk4 import RK4DTModel

__all__ = ["FORMS", "NCHI", "NNU", "NU", "NX", "DTModel", "InvariantNeuralDTModel", "InvariantRollout",
           "NeuralDTModel", "NeuralRollout", "RK4DTModel"]
