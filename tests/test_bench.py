"""``companion bench mpc`` produces its documented JSON from real closed-loop runs (shortened here)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.bench import mpc as bench_mpc


def test_bench_mpc_shape_and_figures(tmp_path):
    peers = ("rk4-sqp",)
    try:
        import casadi  # noqa: F401

        peers += ("casadi-ipopt",)
    except ImportError:
        pass
    res = bench_mpc.run(models=("nn1",), horizons=(10, 20), backends=("daqp", "piqp"), phase3_s=22.0,
                        phase1_s=30.0, peers=peers)
    forms = {(r["formulation"], r["backend"]) for r in res["runs"]}
    assert forms == {("condensed", "daqp"), ("condensed", "piqp"), ("sparse", "piqp")}  # daqp is dense only
    for r in res["runs"] + res["peers"]:
        assert r["completed"] and r["ticks"] > 50
        assert set(r["tick_ms"]) == {"median", "p95", "p99", "max"}
        assert r["tick_ms"]["median"] <= r["tick_ms"]["p95"] <= r["tick_ms"]["p99"] <= r["tick_ms"]["max"]
        assert all(np.isfinite(r["max_abs_err_m"]["phase1"])) and len(r["max_abs_err_m"]["phase3"]) == 3
    for r in res["runs"]:
        assert r["qp_ms"] > 0 and r["linearize_ms"] > 0 and r["sqp_iterations"]["median"] >= 1
    assert {p["name"] for p in res["peers"]} == set(peers)
    assert set(res["ratio_vs"]) == set(peers) and all(v > 0 for v in res["ratio_vs"].values())
    bench_mpc.plot_horizons(res, tmp_path / "n.png")
    assert (tmp_path / "n.png").stat().st_size > 10_000
    # Condensed and sparse are the same QP: the same tracking.
    e = {(r["formulation"], r["backend"], r["N"]): r["max_abs_err_m"]["phase1"] for r in res["runs"]}
    assert np.allclose(e[("condensed", "piqp", 20)], e[("sparse", "piqp", 20)], atol=2e-3)


def test_unknown_peer_is_an_error():
    with pytest.raises(ValueError, match="unknown peer"):
        bench_mpc.run_peer("acados", "nn1", 10, bench_mpc.bench_mission(10.0, 10.0), "nominal", "daqp")
