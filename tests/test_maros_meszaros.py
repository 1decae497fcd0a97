"""The small problems of the Maros-Meszaros test set (skipped without the data folder):
every one SOLVED at its published optimal objective. The full set is
``benchmarks/maros_meszaros.py``."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPStatus, solve_qp

DATA = Path(__file__).resolve().parents[2] / "shared" / "testdata" / "maros_meszaros"
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

pytestmark = pytest.mark.skipif(not (DATA / "optcosts.json").is_file(),
                                reason=f"Maros-Meszaros data not found at {DATA}")

# n <= 32 variables, <= 30 inequality and <= 8 equality rows (the 16 smallest problems,
# QAFIRO the largest): padded to one shape, one compiled program
N, M, P_EQ = 32, 30, 8


def _padded(pb):
    """The problem in the common shape: extra variables with P = 1, q = 0 and no bound sit
    at 0; extra rows are zero padding (0 <= 1, 0 = 0)."""
    n, m, p = pb["q"].shape[0], pb["G"].shape[0], pb["A"].shape[0]
    P = np.eye(N)
    P[:n, :n] = pb["P"]
    q = np.zeros(N)
    q[:n] = pb["q"]
    G = np.zeros((M, N))
    G[:m, :n] = pb["G"]
    h = np.ones(M)
    h[:m] = pb["h"]
    A = np.zeros((P_EQ, N))
    A[:p, :n] = pb["A"]
    b = np.zeros(P_EQ)
    b[:p] = pb["b"]
    lb, ub = np.full(N, -np.inf), np.full(N, np.inf)
    lb[:n], ub[:n] = pb["lb"], pb["ub"]
    return P, q, G, h, A, b, lb, ub


def _assert_at_published_objective(pb, z, ref):
    """The objective at z within OBJECTIVE_TOL of the published ``ref`` (relative to
    max(1, |ref|)), rows and bounds within OBJECTIVE_TOL (the benchmark's grade)."""
    from maros_meszaros import OBJECTIVE_TOL, violation

    f = 0.5 * z @ pb["P"] @ z + pb["q"] @ z + pb["r"]
    assert abs(f - ref) <= OBJECTIVE_TOL * max(1.0, abs(ref)), (pb["name"], f, ref)
    assert violation(pb, z) <= OBJECTIVE_TOL, pb["name"]


def test_small_problems_are_solved_at_the_published_objective():
    from maros_meszaros import load

    optcosts = json.loads((DATA / "optcosts.json").read_text())
    problems = [load(f) for f in sorted(DATA.glob("*.npz"))]
    small = [pb for pb in problems if pb["q"].shape[0] <= N and pb["G"].shape[0] <= M
             and pb["A"].shape[0] <= P_EQ]
    assert len(small) >= 16, [pb["name"] for pb in small]
    data = [jnp.asarray(np.stack(x)) for x in zip(*map(_padded, small), strict=True)]
    sol = jax.jit(jax.vmap(lambda P, q, G, h, A, b, lb, ub: solve_qp(
        P, q, G, h, A, b, lb=lb, ub=ub)))(*data)
    for k, pb in enumerate(small):
        n = pb["q"].shape[0]
        assert int(sol.status[k]) == QPStatus.SOLVED, (pb["name"], int(sol.status[k]))
        _assert_at_published_objective(pb, np.asarray(sol.z[k, :n]), optcosts[pb["name"]])
        np.testing.assert_allclose(sol.z[k, n:], 0.0, atol=1e-12)


def test_a_degenerate_variable_is_returned_on_its_bound_within_its_rows_rounding():
    """QPCBLEND (83 variables, 74 rows): two variables end 1.7e-16 and 2.0e-16 beyond a bound
    of 0 without a multiplier, 37 and 43 ulp of |z|_inf but 14 and 25 ulp of the terms of the
    face rows they sit in; returned on the bound, the point is SOLVED at the published
    objective (measured against the bound itself, 2e-16 beyond 0 is a violation of 100 %)."""
    from maros_meszaros import load

    pb = load(DATA / "QPCBLEND.npz")
    ref = json.loads((DATA / "optcosts.json").read_text())["QPCBLEND"]
    sol = solve_qp(*(jnp.asarray(pb[k]) for k in ("P", "q", "G", "h", "A", "b")),
                   lb=jnp.asarray(pb["lb"]), ub=jnp.asarray(pb["ub"]))
    z = np.asarray(sol.z)
    assert int(sol.status) == QPStatus.SOLVED, QPStatus.message(int(sol.status))
    _assert_at_published_objective(pb, z, ref)
    assert np.all(z >= pb["lb"]) and np.all(z <= pb["ub"])  # on the bounds, not past them
