"""Hand-derived references shared by the tests (plain NumPy loops, no autodiff)."""

import numpy as np


def formation_energy_and_gradient(x, W):
    """E(x) and dE/dx for positions x (2N,), written out edge by edge.

    E counts each edge from both ends: dE/dx_i = sum_{j in N_i} 8 (d_ij^2 - W_ij^2)(x_i - x_j).
    """
    p = np.asarray(x).reshape(-1, 2)
    grad = np.zeros_like(p)
    E = 0.0
    for i in range(len(p)):
        for j in range(len(p)):
            if W[i, j] > 0:
                d2 = np.sum((p[i] - p[j]) ** 2)
                E += (d2 - W[i, j] ** 2) ** 2
                grad[i] += 8 * (d2 - W[i, j] ** 2) * (p[i] - p[j])
    return E, grad.reshape(-1)


def qp_rows_with_bounds(qp):
    """``(G, h)`` of a controller QP (``controller.QPProblem``) with its bounds appended as
    rows ``e_j' z <= ub_j``, ``-e_j' z <= -lb_j`` (finite ones), for reference solvers that
    take rows only."""
    G, h = np.asarray(qp.G, np.float64), np.asarray(qp.h, np.float64)
    if qp.lb is None:
        return G, h
    lb, ub = np.asarray(qp.lb, np.float64), np.asarray(qp.ub, np.float64)
    eye = np.eye(G.shape[1])
    fu, fl = np.isfinite(ub), np.isfinite(lb)
    return np.vstack([G, eye[fu], -eye[fl]]), np.concatenate([h, ub[fu], -lb[fl]])
