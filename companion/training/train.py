"""Fitting the single-hidden-layer tanh network of eq. (11) with torch.

Adam on the full batch finds a basin, then Levenberg-Marquardt (the Gauss-Newton method MATLAB's
``trainlm`` uses) drives the error down; L-BFGS plateaus far above the paper's figures at these sizes.
The Gauss-Newton matrix J^T J is assembled from its block structure (hidden-hidden, hidden-output,
output-output) instead of from the full Jacobian, so an iteration costs one N x eta(d+1) product.

Inputs are scaled to [-1, 1] by the sampling box and outputs standardised during training; both
scalings are folded into the exported weights, so the runtime evaluates eq. (12) as written.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from companion.core.dtmodel import NCHI, NNU, NU, NX, InvariantNeuralDTModel, NeuralDTModel

#: Structural linear part: positions and yaw carried forward (the network models their increments).
A_BAR = np.diag([1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])


def invariant_structure(T: float) -> np.ndarray:
    """A_nu of the heading-invariant form: g ~ (T u, T v, T w, T r, u, v, w, r) before the network, so it
    learns what the velocities do over T beyond holding still (its targets are small residuals)."""
    a = np.zeros((NX, NNU))
    a[0:4, 0:4] = T * np.eye(4)
    a[4:8, 0:4] = np.eye(4)
    return a


def body_targets(x: np.ndarray, x_next: np.ndarray) -> np.ndarray:
    """What the heading-invariant network learns: (R(psi)^T (x+ - x, y+ - y), z+ - z, psi+ - psi, nu+)."""
    c, s = np.cos(x[:, 3]), np.sin(x[:, 3])
    dx, dy = x_next[:, 0] - x[:, 0], x_next[:, 1] - x[:, 1]
    out = np.empty_like(x_next)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2:4] = x_next[:, 2:4] - x[:, 2:4]
    out[:, 4:8] = x_next[:, 4:8]
    return out


@dataclass
class TrainSettings:
    """Optimiser settings.

    Attributes:
        hidden: neurons in the hidden layer (eta).
        seed: seed of the initial weights.
        adam_steps: full-batch Adam steps before Levenberg-Marquardt.
        adam_lr: Adam learning rate.
        lm_iterations: Levenberg-Marquardt iterations (upper bound).
        lm_tol: stop LM when the relative improvement over 20 iterations falls below this.
        restarts: independent initialisations; the best after a short LM run is continued.
        time_limit_s: wall-clock budget for the whole fit.
    """

    hidden: int
    seed: int = 0
    adam_steps: int = 2000
    adam_lr: float = 3e-3
    lm_iterations: int = 2000
    lm_tol: float = 1e-4
    restarts: int = 1
    time_limit_s: float = float("inf")


@dataclass
class FitResult:
    model: NeuralDTModel
    train_mse: float
    history: list[tuple[str, int, float]] = field(default_factory=list)
    seconds: float = 0.0
    #: Why the fit ended: "iterations" (its budget or LM's stopping test) or "time_limit".
    stopped_by: str = "iterations"


class _Net:
    """Parameters in the scaled coordinates: y_s = W2 [tanh(W1 [x_s; 1]); 1]."""

    def __init__(self, w1: torch.Tensor, w2: torch.Tensor) -> None:
        self.w1 = w1  # (eta, d + 1)
        self.w2 = w2  # (8, eta + 1)

    def theta(self) -> torch.Tensor:
        return torch.cat([self.w1.reshape(-1), self.w2.reshape(-1)])

    @classmethod
    def from_theta(cls, theta: torch.Tensor, eta: int, d: int) -> _Net:
        n1 = eta * (d + 1)
        return cls(theta[:n1].reshape(eta, d + 1), theta[n1:].reshape(NX, eta + 1))

    def hidden(self, xa: torch.Tensor) -> torch.Tensor:
        return torch.tanh(xa @ self.w1.T)

    def predict(self, xa: torch.Tensor) -> torch.Tensor:
        h = self.hidden(xa)
        return h @ self.w2[:, :-1].T + self.w2[:, -1]


def _weighted_mse(pred: torch.Tensor, y: torch.Tensor, wt: torch.Tensor) -> torch.Tensor:
    return (((pred - y) ** 2) * wt).mean()


def _lm_system(net: _Net, xa: torch.Tensor, y: torch.Tensor, wt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton matrix J^T W J and gradient J^T W r of 0.5 * sum w r^2, from their blocks."""
    n, d1 = xa.shape
    eta = net.w1.shape[0]
    h = net.hidden(xa)
    g = 1.0 - h * h  # tanh'
    ha = torch.cat([h, torch.ones(n, 1, dtype=xa.dtype)], dim=1)
    r = ha @ net.w2.T - y  # (n, 8)
    w2h = net.w2[:, :-1]  # (8, eta)
    # Hidden-layer Jacobian factors: d y_o / d W1[j, i] = W2[o, j] * g[n, j] * xa[n, i].
    p = (g[:, :, None] * xa[:, None, :]).reshape(n, eta * d1)
    m = w2h.T @ (wt[:, None] * w2h)  # (eta, eta)
    h_hh = (p.T @ p) * torch.kron(m, torch.ones(d1, d1, dtype=xa.dtype))
    q = p.T @ ha  # (eta*d1, eta+1)
    # H_ho[(j,i), (o,j')] = wt[o] W2[o, j] q[(j,i), j']
    coef = (wt[:, None] * w2h).T  # (eta, 8): wt[o] W2[o, j]
    coef_rows = coef.repeat_interleave(d1, dim=0)  # (eta*d1, 8)
    h_ho = (coef_rows[:, :, None] * q[:, None, :]).reshape(eta * d1, NX * (eta + 1))
    hta = ha.T @ ha
    h_oo = torch.block_diag(*[wt[o] * hta for o in range(NX)])
    top = torch.cat([h_hh, h_ho], dim=1)
    bottom = torch.cat([h_ho.T, h_oo], dim=1)
    jtj = torch.cat([top, bottom], dim=0)
    rw = r * wt
    s = rw @ w2h  # (n, eta)
    g_hid = ((g * s).T @ xa).reshape(-1)
    g_out = (rw.T @ ha).reshape(-1)
    return jtj, torch.cat([g_hid, g_out])


def fit(
    x: np.ndarray,
    tau: np.ndarray,
    x_next: np.ndarray,
    T: float,
    in_scale: np.ndarray,
    settings: TrainSettings,
    progress: Callable[[str, int, float], None] | None = None,
    form: str = "heading-invariant",
) -> FitResult:
    """Fit the network of ``form``.

    ``paper``: x_next ~ A_BAR x + W_o tanh(W_chi chi + W_u tau + b) + c (eq. 11, chi = (psi, u, v, w, r)).
    ``heading-invariant``: the body-frame outputs g = :func:`body_targets` ~ A_nu nu + W_o tanh(W_nu nu +
    W_u tau + b) + c, the rotation applied analytically (companion.core.dtmodel.InvariantNeuralDTModel).

    Args:
        x: states (n, 8); tau: combined inputs (n, 4); x_next: targets (n, 8) over ``T`` [s].
        in_scale: half-widths (9,) of (psi, u, v, w, r, tau) used to scale the inputs to [-1, 1] (the
            invariant form uses all but psi's).
        settings: optimiser settings.
        progress: called as ``progress(stage, iteration, unnormalised_mse)``.

    Returns:
        the exported runtime model (scalings folded in) and the training MSE (unnormalised, mean over
        the 8 outputs of x(k+1)).
    """
    t0 = time.perf_counter()
    dtype = torch.float64
    torch.manual_seed(settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    if form == "paper":
        inp = np.concatenate([x[:, 3:8], tau], axis=1) / in_scale
        y = x_next - x @ A_BAR.T
    elif form == "heading-invariant":
        in_scale = np.asarray(in_scale)[1:]
        inp = np.concatenate([x[:, 4:8], tau], axis=1) / in_scale
        y = body_targets(x, x_next) - x[:, 4:8] @ invariant_structure(T).T
    else:
        raise ValueError(f"unknown model form {form!r}")
    mu, sigma = y.mean(axis=0), y.std(axis=0)
    sigma = np.where(sigma > 1e-12, sigma, 1.0)
    xa = torch.tensor(np.concatenate([inp, np.ones((len(inp), 1))], axis=1), dtype=dtype)
    ys = torch.tensor((y - mu) / sigma, dtype=dtype)
    # Weights so that the loss is proportional to the unnormalised MSE (the target metric).
    wt = torch.tensor(sigma**2 / np.mean(sigma**2), dtype=dtype)
    to_mse = float(np.mean(sigma**2))
    eta, d = settings.hidden, inp.shape[1]
    history: list[tuple[str, int, float]] = []

    def report(stage: str, it: int, loss: float) -> None:
        history.append((stage, it, loss * to_mse))
        if progress:
            progress(stage, it, loss * to_mse)

    timed_out = [False]

    def out_of_time() -> bool:
        timed_out[0] = timed_out[0] or time.perf_counter() - t0 > settings.time_limit_s
        return timed_out[0]

    def init() -> _Net:
        w1 = torch.randn(eta, d + 1, generator=gen, dtype=dtype) / math.sqrt(d)
        w1[:, -1] = torch.rand(eta, generator=gen, dtype=dtype) * 2 - 1
        h = torch.cat([torch.tanh(xa @ w1.T), torch.ones(len(xa), 1, dtype=dtype)], dim=1)
        w2 = torch.linalg.lstsq(h, ys).solution.T.contiguous()  # output layer by least squares
        return _Net(w1, w2)

    def adam(net: _Net, steps: int, tag: str) -> _Net:
        w1 = net.w1.clone().requires_grad_(True)
        w2 = net.w2.clone().requires_grad_(True)
        opt = torch.optim.Adam([w1, w2], lr=settings.adam_lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1))
        for it in range(steps):
            opt.zero_grad()
            loss = _weighted_mse(_Net(w1, w2).predict(xa), ys, wt)
            loss.backward()
            opt.step()
            sched.step()
            if it % 100 == 0 or it == steps - 1:
                report(tag, it, float(loss.detach()))
            if out_of_time():
                break
        return _Net(w1.detach(), w2.detach())

    def lm(net: _Net, iterations: int, tag: str) -> tuple[_Net, float]:
        theta = net.theta()
        mu_lm = 1e-3
        loss = float(_weighted_mse(net.predict(xa), ys, wt))
        recent = [loss]
        for it in range(iterations):
            cur = _Net.from_theta(theta, eta, d)
            jtj, grad = _lm_system(cur, xa, ys, wt)
            diag = torch.clamp(torch.diagonal(jtj), min=1e-12)
            accepted = False
            for _ in range(12):
                a = jtj + mu_lm * torch.diag(diag)
                try:
                    chol = torch.linalg.cholesky(a)
                except RuntimeError:
                    mu_lm *= 10.0
                    continue
                step = torch.cholesky_solve(-grad[:, None], chol)[:, 0]
                trial = theta + step
                new_loss = float(_weighted_mse(_Net.from_theta(trial, eta, d).predict(xa), ys, wt))
                if math.isfinite(new_loss) and new_loss < loss:
                    theta, loss, accepted = trial, new_loss, True
                    mu_lm = max(mu_lm / 3.0, 1e-12)
                    break
                mu_lm *= 4.0
            if it % 10 == 0 or not accepted:
                report(tag, it, loss)
            recent.append(loss)
            if not accepted or mu_lm > 1e10:
                break
            if len(recent) > 20 and (recent[-21] - loss) < settings.lm_tol * recent[-21]:
                break
            if out_of_time():
                break
        return _Net.from_theta(theta, eta, d), loss

    best: tuple[float, _Net] | None = None
    for k in range(max(1, settings.restarts)):
        net = adam(init(), settings.adam_steps, f"adam[{k}]")
        budget = settings.lm_iterations if settings.restarts == 1 else min(100, settings.lm_iterations)
        net, loss = lm(net, budget, f"lm[{k}]")
        if best is None or loss < best[0]:
            best = (loss, net)
        if out_of_time():
            break
    assert best is not None
    net = best[1]
    if settings.restarts > 1:
        net, _ = lm(net, settings.lm_iterations, "lm")
    model = export(net, in_scale, mu, sigma, T) if form == "paper" else export_invariant(net, in_scale, mu, sigma, T)
    train_mse = float(np.mean((model.step(x, tau) - x_next) ** 2))
    return FitResult(model, train_mse, history, time.perf_counter() - t0,
                     "time_limit" if timed_out[0] else "iterations")


def export(net: _Net, in_scale: np.ndarray, mu: np.ndarray, sigma: np.ndarray, T: float) -> NeuralDTModel:
    """Fold input scaling and output standardisation into the weights of eq. (12)."""
    w1 = net.w1.detach().cpu().numpy()
    w2 = net.w2.detach().cpu().numpy()
    w_in = w1[:, :-1] / in_scale[None, :]
    return NeuralDTModel(
        T=float(T),
        A_bar=A_BAR.copy(),
        W_chi=w_in[:, :NCHI].copy(),
        W_u=w_in[:, NCHI : NCHI + NU].copy(),
        b=w1[:, -1].copy(),
        W_o=sigma[:, None] * w2[:, :-1],
        c=sigma * w2[:, -1] + mu,
    )


def export_invariant(net: _Net, in_scale: np.ndarray, mu: np.ndarray, sigma: np.ndarray,
                     T: float) -> InvariantNeuralDTModel:
    """The same for the heading-invariant form (inputs nu and tau, ``in_scale`` (8,))."""
    w1 = net.w1.detach().cpu().numpy()
    w2 = net.w2.detach().cpu().numpy()
    w_in = w1[:, :-1] / in_scale[None, :]
    return InvariantNeuralDTModel(
        T=float(T),
        A_nu=invariant_structure(T),
        W_nu=w_in[:, :NNU].copy(),
        W_u=w_in[:, NNU : NNU + NU].copy(),
        b=w1[:, -1].copy(),
        W_o=sigma[:, None] * w2[:, :-1],
        c=sigma * w2[:, -1] + mu,
    )
