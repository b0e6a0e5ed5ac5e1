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
    from companion.solvers import hpipm

    backends = ("daqp", "piqp") + (("hpipm",) if hpipm.available() else ())
    res = bench_mpc.run(models=("nn1",), horizons=(10, 20), backends=backends, phase3_s=22.0,
                        phase1_s=30.0, peers=peers)
    forms = {(r["formulation"], r["backend"]) for r in res["runs"]}
    expected = {("condensed", "daqp"), ("condensed", "piqp"), ("sparse", "piqp")}  # daqp is dense only
    if hpipm.available():
        expected.add(("sparse", "hpipm"))  # and HPIPM sparse only
        assert res["hpipm"]["available"] and isinstance(res["hpipm"]["direct_memory"], bool)
    assert forms == expected
    for r in res["runs"] + res["peers"]:
        assert r["completed"] and r["ticks"] > 50
        assert set(r["tick_ms"]) == {"median", "p95", "p99", "max"}
        assert r["tick_ms"]["median"] <= r["tick_ms"]["p95"] <= r["tick_ms"]["p99"] <= r["tick_ms"]["max"]
        assert all(np.isfinite(r["max_abs_err_m"]["phase1"])) and len(r["max_abs_err_m"]["phase3"]) == 3
    for r in res["runs"]:
        assert r["qp_ms"] > 0 and r["linearize_ms"] > 0 and r["sqp_iterations"]["median"] >= 1
    assert {p["name"] for p in res["peers"]} == set(peers)
    # The RK4 peer flies our fastest N = 10 pair (backend and formulation), whichever won on this machine.
    fastest = res["fastest"]["nn1/N10"]
    (rk4,) = [p for p in res["peers"] if p["name"] == "rk4-sqp"]
    assert (rk4["backend"], rk4["formulation"]) == (fastest["backend"], fastest["formulation"])
    assert set(res["ratio_vs"]) == set(peers) and all(v > 0 for v in res["ratio_vs"].values())
    bench_mpc.plot_horizons(res, tmp_path / "n.png")
    assert (tmp_path / "n.png").stat().st_size > 10_000
    # Condensed and sparse are the same QP: the same tracking.
    e = {(r["formulation"], r["backend"], r["N"]): r["max_abs_err_m"]["phase1"] for r in res["runs"]}
    assert np.allclose(e[("condensed", "piqp", 20)], e[("sparse", "piqp", 20)], atol=2e-3)
    if hpipm.available():
        assert np.allclose(e[("condensed", "daqp", 20)], e[("sparse", "hpipm", 20)], atol=2e-3)


def test_repeats_keep_the_fastest_flight():
    medians = iter([3.0, 1.0, 2.0])

    def fly():
        m = next(medians)
        return {"tick_ms": {"median": m}}, {"qp_ms": [m]}, 10.0 * m

    summary, split, wall, each = bench_mpc._best_of(3, fly)  # noqa: SLF001
    assert each == [3.0, 1.0, 2.0]
    assert summary["tick_ms"]["median"] == 1.0 and split == {"qp_ms": [1.0]} and wall == 10.0


def test_unknown_peer_is_an_error():
    with pytest.raises(ValueError, match="unknown peer"):
        bench_mpc.run_peer("acados", "nn1", 10, bench_mpc.bench_mission(10.0, 10.0), "nominal", "daqp")


@pytest.mark.parametrize("backend,formulation", [("daqp", "condensed"), ("piqp", "sparse"), ("hpipm", "sparse")])
def test_rk4_peer_flies_any_valid_pair(backend, formulation):
    """Whichever pair is fastest on the machine (HPIPM: sparse only), the RK4 peer can fly it."""
    from companion.solvers import hpipm

    if backend == "hpipm" and not hpipm.available():
        pytest.skip("HPIPM not installed")
    entry = bench_mpc.run_peer("rk4-sqp", "nn1", 10, bench_mpc.bench_mission(22.0, 10.0), "nominal", backend,
                               formulation=formulation)
    assert entry["completed"] and (entry["backend"], entry["formulation"]) == (backend, formulation)
