"""Heading guidance for the underactuated mode (paper §4.3.3 on a general mission).

Without the sway thruster the vehicle cannot push sideways: the only horizontal force it has is along
its surge axis. So the reference heading the NMPC tracks is turned to where the horizontal force is
needed, the direction of

    F(k) = R(psi_ref(k)) tau_ref(k)[X, Y]  +  K_E e(k),     e(k) = e(0) exp(-k T / LOS_TIME_S),

where tau_ref is the feed-forward thrust of the reference (the inverse model along it, less the
disturbance estimate: drag along a path, the centripetal force of a turn, the current to hold
against) and e(0) the vehicle's horizontal error now, expected to close over the horizon. On a
straight path in still water this is the path's heading with a line-of-sight correction toward the
path (psi = psi_path + atan(K_E e / drag)); in a cross current the vehicle crabs into it; at a
stationary target it faces into the current and is drawn to the target by the error term
(weathervaning). The vehicle may go astern: of the two headings along F, the one nearer the
reference's is taken. Where |F| is small the correction fades out and the reference's own heading
stays. Positions are unchanged; the body-frame velocity references are the reference's world
velocities seen from the new heading.
"""

from __future__ import annotations

import math

import numpy as np

#: The horizontal error is expected to close over about this long [s].
LOS_TIME_S = 10.0
#: Force per metre of horizontal error that the heading turns toward [N/m].
K_E = 60.0
#: Below this horizontal force [N] the heading correction fades out (w = F^2 / (F^2 + F_FADE^2)).
F_FADE = 20.0


def underactuated_headings(x_ref: np.ndarray, tau_ref: np.ndarray, reference_now: np.ndarray,
                           position: np.ndarray, T: float) -> np.ndarray:
    """The horizon's references (N, 8) with the headings above; the inputs are not changed.

    ``tau_ref``: the feed-forward thrust (N, 4) along ``x_ref`` (body frame of the reference's heading);
    ``reference_now``: the reference (8,) where the plan starts; ``position``: the vehicle's there (3,);
    ``T``: the model's step [s].
    """
    out = np.array(x_ref, dtype=float)
    n = len(out)
    psi = out[:, 3]
    c, s = np.cos(psi), np.sin(psi)
    err = np.asarray(reference_now[:2], dtype=float) - np.asarray(position[:2], dtype=float)
    tau = np.asarray(tau_ref, dtype=float)
    if not (np.all(np.isfinite(err)) and np.all(np.isfinite(tau))):
        return out
    decay = K_E * np.exp(-T * np.arange(1, n + 1) / LOS_TIME_S)
    fx = c * tau[:, 0] - s * tau[:, 1] + err[0] * decay
    fy = s * tau[:, 0] + c * tau[:, 1] + err[1] * decay
    turn = (np.arctan2(fy, fx) - psi + math.pi) % (2 * math.pi) - math.pi  # in [-pi, pi)
    turn = np.where(turn > math.pi / 2, turn - math.pi, np.where(turn < -math.pi / 2, turn + math.pi, turn))  # astern
    f2 = fx * fx + fy * fy
    new = psi + turn * f2 / (f2 + F_FADE**2)
    vx = c * out[:, 4] - s * out[:, 5]  # the reference's world horizontal velocity
    vy = s * out[:, 4] + c * out[:, 5]
    cn, sn = np.cos(new), np.sin(new)
    out[:, 3] = new
    out[:, 4] = cn * vx + sn * vy
    out[:, 5] = -sn * vx + cn * vy
    return out
