"""A vehicle drawn at random around the paper's, for checking identification and the pipeline after it
(tests/test_identify.py, ``python -m companion.bench.identified``): each parameter of eq. (3) the
paper's times U(0.7, 1.3), drawn from a seed; the limits the paper's (its identification flight against
the SITL: ``companion.bench.identified.fly_identification``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.ident.estimate import LINEAR_KEYS, MASS_KEYS, QUADRATIC_KEYS


def draw_vehicle(seed: int, path: Path, scale: np.ndarray | None = None) -> dict[str, float]:
    """Write the drawn vehicle file to ``path`` and return its true parameters (eq. (3)'s names, ``w_minus_b``
    and the command scales ``k_x`` .. ``k_n``). ``scale``: its thrusters make this times the paper's force per
    command (its full scale; the thrust limits widened where k > 1 so that the same command reaches them)."""
    from companion.config import load_vehicle
    from companion.ident.cli import dump_toml

    rng = np.random.default_rng(seed)
    p = load_vehicle()
    mass, lin, quad = (np.array(v) * rng.uniform(0.7, 1.3, 4) for v in (p.mass, p.linear_damping,
                                                                            p.quadratic_damping))
    buoyancy = p.buoyancy * rng.uniform(0.7, 1.3)
    w_minus_b = (p.weight - p.buoyancy) * rng.uniform(0.7, 1.3)
    k = np.ones(4) if scale is None else np.asarray(scale)
    data = {
        "mass": dict(zip(MASS_KEYS, mass.tolist(), strict=True)),
        "damping": {"linear": dict(zip(LINEAR_KEYS, lin.tolist(), strict=True)),
                    "quadratic": dict(zip(QUADRATIC_KEYS, quad.tolist(), strict=True))},
        "restoring": {"weight": buoyancy + w_minus_b, "buoyancy": buoyancy},
        "limits": {"speed": dict(zip("uvwr", p.speed_limits, strict=True)),
                   "thrust": dict(zip("xyzn", (np.array(p.thrust_limits) * np.maximum(k, 1.0)).tolist(),
                                      strict=True))},
        "command": {"full_scale": (p.full_scale_array * k).tolist()},
    }
    Path(path).write_text(f"# drawn by companion.ident.synthetic.draw_vehicle, seed {seed}\n" + dump_toml(data))
    truth = {**data["mass"], **data["damping"]["linear"], **data["damping"]["quadratic"], "w_minus_b": w_minus_b}
    truth.update({f"k_{a}": float(k[i]) for i, a in enumerate("xyzn")})
    return truth

