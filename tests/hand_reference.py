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
