"""Riccati reference for linear-quadratic problems (the oracle of Appendix A).

For x' = A x + B u and the cost  int_0^inf (x'Qx + u'Ru) dt  the optimal value is
J*(x) = x'Px with P the stabilizing solution of the continuous algebraic Riccati equation

    A'P + PA - P B R^-1 B' P + Q = 0,

and the optimal policy is u* = -R^-1 B' P x = -1/2 R^-1 (L_f1 J*)'  (paper eq. (optimal policy)
with R = I). For the double integrator with Q = I, R = 1 (Appendix A) P is known in closed
form: P = [[sqrt(3), 1], [1, sqrt(3)]].

The Riccati solve is NumPy/SciPy (done once, outside jit); the value, gradient and policy
are plain `jax.numpy` so they run inside jit/vmap in float32 or float64.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray


class LQRSolution(NamedTuple):
    """Infinite-horizon continuous-time LQR solution.

    Attributes:
        P: (n, n) symmetric positive definite Riccati solution, J*(x) = x'Px.
        K: (m, n) optimal gain, u* = -K x with K = R^-1 B'P.
    """

    P: np.ndarray
    K: np.ndarray


def solve_lqr(A, B, Q, R) -> LQRSolution:
    """Solve the continuous-time algebraic Riccati equation with SciPy.

    Args:
        A: (n, n) drift matrix.
        B: (n, m) input matrix.
        Q: (n, n) state weight, symmetric positive semidefinite.
        R: (m, m) input weight, symmetric positive definite (a scalar is accepted for m = 1).

    Returns:
        LQRSolution(P, K).

    Raises:
        ValueError: on inconsistent shapes or when no stabilizing solution exists.
    """
    from scipy.linalg import solve_continuous_are  # optional dependency, imported lazily

    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    R = np.atleast_2d(np.asarray(R, dtype=float))
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A must be ({n}, {n}) to match B {B.shape}, got {A.shape}")
    if Q.shape != (n, n):
        raise ValueError(f"Q must be ({n}, {n}), got {Q.shape}")
    if R.shape != (m, m):
        raise ValueError(f"R must be ({m}, {m}), got {R.shape}")
    try:
        P = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ValueError(f"no stabilizing Riccati solution: {err}") from err
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P)
    return LQRSolution(P=P, K=K)


def double_integrator_lqr() -> LQRSolution:
    """LQR of Appendix A: double integrator, Q = I (q = x'x), R = 1."""
    return solve_lqr([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], np.eye(2), np.eye(1))


def quadratic_value(P, x: Array) -> Array:
    """J(x) = x'Px for one state x (n,); P (n, n). Scalar."""
    P = jnp.asarray(P, dtype=x.dtype)
    return x @ P @ x


def lqr_policy(K, x: Array) -> Array:
    """u* = -K x for one state x (n,); K (m, n). Returns (m,)."""
    return -jnp.asarray(K, dtype=x.dtype) @ x
