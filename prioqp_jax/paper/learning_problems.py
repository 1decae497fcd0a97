"""The paper's learning problems: costs, samplers, networks and training settings.

Three problems, each a `ControlProblem` (dynamics + running cost g = c + q(x) + u'Ru +
sampler) paired with a `ValueNetwork` and an `FVIConfig`:

* ``double-integrator`` (Appendix A): x' = [[0,1],[0,0]] x + [0,1]' u, q = x'x, R = 1, c = 0.
  J* = x'Px exactly (Riccati), so the network uses a quadratic head.
* ``go-to-goal`` (Appendix B): one planar single integrator in goal-relative coordinates
  e = x - goal, g = c + a ||e||^2 + ||u||^2. One network serves every robot and goal
  (`tasks.RobotRelative` feeds it e). Exact value (eikonal equation ||grad J||^2/4 = c + q):
  J*(r) = r sqrt(c + a r^2) + (c / sqrt(a)) asinh(sqrt(a / c) r), r = ||e||, used as an oracle.
* ``formation`` (Appendix B): six single integrators (12-D), g = c + a E(x) + ||u||^2 with E the
  hexagon formation energy; the network sees the 10 invariant edge features.

Cost constants. Appendix B's costs are
    formation   g = 1000 - 0.01 (-E - 10 ||u||^2) = 1000 + 0.01 E + 0.1 ||u||^2,
    go-to-goal  g =  100 - 0.01 (-||e||^2 - ||u||^2) = 100 + 0.01 ||e||^2 + 0.01 ||u||^2.
Divided by the input weight they read c + a q + ||u||^2 with c = 10^4 for both, a = 0.1 for
the formation and a = 1 for go-to-goal. Under c + ||u||^2 the cheapest speed is sqrt(c) =
100 units/s, against a speed limit of 0.5 per velocity component. We keep the shape and the
relative state weights (a = 0.1 and 1, R = I) and scale the constant to the speed limit:
c = 0.25, i.e. sqrt(c) = 0.5 -- the optimal speed sqrt(c + a q) then is the speed limit at
the goal and grows with the task error, as in the paper. The constant still makes the
problem a shortest-path one (J* ~ 2 sqrt(c) * distance near the goal, a cone), handled by
the goal set {q <= goal_tol} and the conic network heads. Note that the CLF-QP itself uses
only q (sigma = sqrt((L_f0 J)^2 + q ||L_f1 J||^2)), so c shapes the learned J's level sets,
not the controller's speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.dynamics import double_integrator, single_integrator_team
from prioqp_jax.learning.fvi import ControlProblem, FVIConfig, input_matrix_tuple
from prioqp_jax.learning.networks import (
    EdgeFeatures,
    NetworkConfig,
    RadialFeatures,
    StateFeatures,
    ValueNetwork,
    edges_of,
)
from prioqp_jax.tasks import formation_energy, hexagon_positions, hexagon_weights

Array = jnp.ndarray

#: Appendix B's constant after division by the input weight, scaled to the speed limit.
COST_CONSTANT = 0.25
#: Appendix B's state weights relative to the input weight.
GOAL_STATE_WEIGHT = 1.0
FORMATION_STATE_WEIGHT = 0.1
#: Region the hexagon robots visit (positions), and hence goal offsets up to twice it.
POSITION_BOX = 4.0

TASK_NAMES = ("double-integrator", "go-to-goal", "formation")


# --------------------------------------------------------------------------- costs


@dataclass(frozen=True)
class QuadraticCost:
    """q(x) = x'Qx, Q a nested tuple (n, n)."""

    Q: tuple

    def __call__(self, x: Array) -> Array:
        return x @ jnp.asarray(self.Q, dtype=x.dtype) @ x


@dataclass(frozen=True)
class SquaredNormCost:
    """q(x) = weight * ||x||^2."""

    weight: float = 1.0

    def __call__(self, x: Array) -> Array:
        return self.weight * jnp.sum(x * x)


@dataclass(frozen=True)
class FormationCost:
    """q(x) = weight * E(x; W), W a nested tuple (N, N)."""

    W: tuple
    weight: float = FORMATION_STATE_WEIGHT
    robot_dim: int = 2

    def __call__(self, x: Array) -> Array:
        return self.weight * formation_energy(x, jnp.asarray(self.W, x.dtype), self.robot_dim)


# --------------------------------------------------------------------------- samplers


@dataclass(frozen=True)
class BoxSampler:
    """Uniform states in the box [low, high] (tuples of length n)."""

    low: tuple
    high: tuple

    def __call__(self, key: Array, num: int) -> Array:
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return jax.random.uniform(key, (num, lo.size), minval=lo, maxval=hi)


@dataclass(frozen=True)
class DiskSampler:
    """Goal offsets e in the disk ||e|| <= radius, radius drawn so that the radial density
    is uniform in r (not in area): small offsets near the goal -- where the cone of the
    shortest-path value bends -- get as many samples as large ones."""

    radius: float
    dim: int = 2

    def __call__(self, key: Array, num: int) -> Array:
        kr, kd = jax.random.split(key)
        r = self.radius * jax.random.uniform(kr, (num, 1)) ** 1.5
        d = jax.random.normal(kd, (num, self.dim))
        return r * d / jnp.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class FormationSampler:
    """Team states around and far from the formation.

    Half the batch: the desired formation (W's realisation), randomly rotated, reflected
    and translated inside the box, plus isotropic noise of a log-uniform scale in
    [noise_min, noise_max] -- the region where the formation is being assembled. The other
    half: robots uniform in the box [-box, box]^2 -- the broken formations of phase 1.

    Attributes:
        shape: (N, d) nested tuple, a realisation of the formation (centred).
        box: half-width of the position box.
        noise_min, noise_max: range of the noise scale.
    """

    shape: tuple
    box: float = POSITION_BOX
    noise_min: float = 0.01
    noise_max: float = 1.5

    def __call__(self, key: Array, num: int) -> Array:
        P = jnp.asarray(self.shape)
        n_rob = P.shape[0]
        k1, k2, k3, k4, k5, k6 = jax.random.split(key, 6)
        half = num // 2
        th = jax.random.uniform(k1, (half,), minval=0.0, maxval=2 * np.pi)
        c, s = jnp.cos(th), jnp.sin(th)
        rot = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)  # (h, 2, 2)
        flip = jnp.where(jax.random.bernoulli(k2, 0.5, (half,)), -1.0, 1.0)
        Pf = P[None] * jnp.stack([jnp.ones_like(flip), flip], -1)[:, None, :]
        shift = jax.random.uniform(k3, (half, 1, 2), minval=-self.box / 2, maxval=self.box / 2)
        lo, hi = np.log(self.noise_min), np.log(self.noise_max)
        sig = jnp.exp(jax.random.uniform(k4, (half, 1, 1), minval=lo, maxval=hi))
        near = jnp.einsum("hij,hnj->hni", rot, Pf) + shift
        near = near + sig * jax.random.normal(k5, near.shape)
        far = jax.random.uniform(k6, (num - half, n_rob, 2), minval=-self.box, maxval=self.box)
        return jnp.concatenate([near, far], 0).reshape(num, -1)


# --------------------------------------------------------------------------- problems


@dataclass(frozen=True)
class LearningSetup:
    """What `train` needs for one task: the network, the problem and the FVI settings.

    Attributes:
        name: one of TASK_NAMES.
        net: ValueNetwork.
        problem: ControlProblem.
        fvi: FVIConfig.
        cost: JSON-able description of the running cost (stored in checkpoints).
    """

    name: str
    net: ValueNetwork
    problem: ControlProblem
    fvi: FVIConfig
    cost: dict


def double_integrator_setup(fvi: FVIConfig | None = None, box: float = 2.0) -> LearningSetup:
    """Appendix A: q = x'x, R = 1, c = 0; states in [-box, box]^2."""
    sys = double_integrator()
    problem = ControlProblem(
        dynamics=sys,
        state_cost=QuadraticCost(((1.0, 0.0), (0.0, 1.0))),
        constant_cost=0.0,
        input_weight=input_matrix_tuple(1.0, 1),
        goal_tol=0.0,
        sampler=BoxSampler((-box, -box), (box, box)),
    )
    net = ValueNetwork(
        StateFeatures(scale=box),
        NetworkConfig(hidden=(32, 32), out_dim=4, head="quadratic", scale=box * box, pd=1e-3),
    )
    # dt = 0.05 with RK4: 1 s of closed loop per target, far less bias than Euler's O(dt).
    fvi = fvi or FVIConfig(
        iterations=40,
        batch_size=1024,
        horizon=20,
        dt=0.05,
        fit_steps=60,
        learning_rate=1e-2,
        final_lr_fraction=3e-3,
        rel_floor=1e-2,
    )
    cost = {"c": 0.0, "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "box": box}
    return LearningSetup("double-integrator", net, problem, fvi, cost)


def go_to_goal_setup(
    fvi: FVIConfig | None = None,
    cost_constant: float = COST_CONSTANT,
    state_weight: float = GOAL_STATE_WEIGHT,
    radius: float = 2 * np.sqrt(2) * POSITION_BOX,
) -> LearningSetup:
    """Appendix B go-to-goal, single robot in goal-relative coordinates e = x - goal."""
    sys = single_integrator_team(1)
    problem = ControlProblem(
        dynamics=sys,
        state_cost=SquaredNormCost(float(state_weight)),
        constant_cost=float(cost_constant),
        input_weight=input_matrix_tuple(1.0, 2),
        goal_tol=float(state_weight) * 1e-4,  # ||e|| <= 0.01
        sampler=DiskSampler(float(radius)),
    )
    net = ValueNetwork(
        RadialFeatures(scale=4.0, delta=0.01),
        NetworkConfig(hidden=(32, 32), out_dim=8, head="mixed", eps=1e-3, scale=4.0),
    )
    fvi = fvi or FVIConfig(
        iterations=60, batch_size=1024, horizon=20, dt=0.02, fit_steps=30, rel_floor=1e-2
    )
    cost = {"c": float(cost_constant), "state_weight": float(state_weight), "R": "I"}
    return LearningSetup("go-to-goal", net, problem, fvi, cost)


def formation_realization(W, seed: int = 0, iterations: int = 3000) -> np.ndarray:
    """(N, 2) positions whose distances on W's edges are W's lengths (as near as the graph
    allows), centred: the formation's shape, found by gradient descent on the formation
    energy from a seeded random start. Robots on no edge stay at the origin."""
    W = np.asarray(W, float)
    n = W.shape[0]
    edges = [(i, j) for i in range(n) for j in range(i + 1, n) if W[i, j] > 0]
    if not edges:
        raise ValueError("the formation has no edge (W is all zero)")
    i, j = np.array(edges).T
    d = W[i, j]
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 2)) * d.mean()
    step = 0.05 / max(d.max() ** 2, 1e-12)
    for _ in range(iterations):
        diff = P[i] - P[j]
        r = (diff * diff).sum(1) - d * d  # gradient of sum (|p_i - p_j|^2 - W_ij^2)^2 / 4
        g = np.zeros_like(P)
        np.add.at(g, i, r[:, None] * diff)
        np.add.at(g, j, -r[:, None] * diff)
        P -= step * g
    on = np.zeros(n, bool)
    on[i] = on[j] = True
    P[on] -= P[on].mean(0)
    P[~on] = 0.0
    return P


def formation_setup(
    fvi: FVIConfig | None = None,
    W=None,
    cost_constant: float = COST_CONSTANT,
    state_weight: float = FORMATION_STATE_WEIGHT,
    shape=None,
) -> LearningSetup:
    """Appendix B's formation task for a graph W (default: the paper's hexagon, 6 robots).

    Args:
        W: (N, N) desired distances, 0 = no edge; the team state is (2N,).
        shape: (N, 2) a realisation of W (the sampler draws states around it); default
            the regular hexagon for the paper's W, else `formation_realization(W)`. NaN
            rows (robots outside the formation) are placed at the origin.
    """
    W = hexagon_weights() if W is None else np.asarray(W, float)
    n_rob = W.shape[0]
    if W.ndim != 2 or W.shape != (n_rob, n_rob) or not np.allclose(W, W.T) or np.any(W < 0):
        raise ValueError(f"W must be a symmetric non-negative (N, N) matrix, got shape "
                         f"{W.shape}")
    if shape is None:
        paper = W.shape == (6, 6) and np.allclose(W, hexagon_weights())
        shape = hexagon_positions() if paper else formation_realization(W)
    shape = np.nan_to_num(np.asarray(shape, float), nan=0.0)
    Wt = tuple(map(tuple, W.tolist()))
    sys = single_integrator_team(n_rob)
    problem = ControlProblem(
        dynamics=sys,
        state_cost=FormationCost(Wt, float(state_weight)),
        constant_cost=float(cost_constant),
        input_weight=input_matrix_tuple(1.0, 2 * n_rob),
        goal_tol=1e-4,
        sampler=FormationSampler(tuple(map(tuple, shape.tolist()))),
        task_params={"W": jnp.asarray(W)},
    )
    net = ValueNetwork(
        EdgeFeatures(edges_of(W), 2, scale=4.0),
        NetworkConfig(hidden=(64, 64), out_dim=12, head="mixed", eps=2e-3, scale=1.0),
    )
    fvi = fvi or FVIConfig(
        iterations=60,
        batch_size=1024,
        horizon=20,
        dt=0.02,
        fit_steps=30,
        rel_floor=1e-2,
        max_step=0.05,
    )
    cost = {
        "c": float(cost_constant),
        "state_weight": float(state_weight),
        "R": "I",
        "W": W.tolist(),
    }
    return LearningSetup("formation", net, problem, fvi, cost)


def setup_for(name: str, fvi: FVIConfig | None = None) -> LearningSetup:
    """The default LearningSetup of a task name (one of TASK_NAMES)."""
    if name == "double-integrator":
        return double_integrator_setup(fvi)
    if name == "go-to-goal":
        return go_to_goal_setup(fvi)
    if name == "formation":
        return formation_setup(fvi)
    raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")


def go_to_goal_exact_value(e, cost_constant=COST_CONSTANT, state_weight=GOAL_STATE_WEIGHT):
    """Exact J*(e) of c + a||e||^2 + ||u||^2 for a single integrator (NumPy, (..., 2) -> (...)).

    Solves ||grad J||^2 / 4 = c + a r^2 radially:
    J = r sqrt(c + a r^2) + c/sqrt(a) asinh(sqrt(a/c) r).
    """
    r = np.linalg.norm(np.asarray(e, float), axis=-1)
    c, a = float(cost_constant), float(state_weight)
    if c == 0:
        return np.sqrt(a) * r**2
    return r * np.sqrt(c + a * r**2) + c / np.sqrt(a) * np.arcsinh(np.sqrt(a / c) * r)
