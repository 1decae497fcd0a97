"""Hard constraint rows for the controller QP: control barrier functions and input bounds.

Every object here produces rows ``a u <= b`` that enter the prioritized QP *with no slack*
(`ControllerConfig.safety`), above every task: no priority stack can trade them away, or
(`InputBox`) bounds ``lo <= u <= hi`` that the QP keeps as bounds of its variables.

Control barrier functions (CBFs). For a safe set {x : h(x) >= 0} and the dynamics
x' = f0(x) + f1(x) u, the CBF condition with the linear class-K function alpha(h) = gamma h,

    dh/dt = dh/dx f0 + dh/dx f1 u >= -gamma h(x)      <=>      -dh/dx f1 u <= gamma h + dh/dx f0,

keeps the set forward invariant. Two families act on the robots' positions p_i = x[i d:(i+1) d]
(the first N d entries of the state: single integrators and the virtual points of unicycles
both store them there):

    pairwise   h_ij = ||p_i - p_j||^2 - r^2          for all pairs i < j      (N (N-1) / 2 rows)
    arena      h_ik = p_ik - lo_k,  hi_k - p_ik       for every robot and axis (2 N d rows)

Why these stay exact under the simulator's explicit Euler step p+ = p + dt w with w the
positions' velocity: for a pair, h(p+) = h + dt dh/dt + dt^2 ||w_i - w_j||^2 >= (1 - gamma dt) h,
and the arena rows are linear, so h(p+) = h + dt dh/dt >= (1 - gamma dt) h. With gamma dt <= 1
a state that starts safe stays safe at every step, and (the pairwise h being convex along the
straight segment between steps) in between. Safety is therefore checked to solver tolerance,
not to O(dt).

Feasibility: for driftless systems (f0 = 0) u = 0 satisfies every CBF row at a safe state
(b = gamma h >= 0) and every input bound, so adding these rows never makes the QP infeasible;
the tasks keep their slacks and simply give way.

Static structure: radius, gamma, the arena and the bounds are hashable fields (they fix the
row count and are part of the jit cache key); a change recompiles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray


class HardRows(NamedTuple):
    """Hard constraint rows on the input, ``a u <= b``.

    Attributes:
        a: (S, m) row matrix on the control input u.
        b: (S,) right-hand side.
    """

    a: Array
    b: Array


def _positions(x: Array, num_robots: int, robot_dim: int) -> Array:
    return x[: num_robots * robot_dim].reshape(num_robots, robot_dim)


def _cbf_rows(h_fn, gamma: float, dynamics, x: Array) -> HardRows:
    """CBF rows -dh/dx f1 u <= gamma h + dh/dx f0 for a vector barrier h_fn: (n,) -> (S,)."""
    h, dh = jax.jvp(h_fn, (x,), (dynamics.drift(x),))  # dh = dh/dx f0 without the Jacobian
    J = jax.jacrev(h_fn)(x)  # (S, n)
    return HardRows(a=-(J @ dynamics.input_matrix(x)), b=gamma * h + dh)


@dataclass(frozen=True)
class PairwiseCBF:
    """Inter-robot collision avoidance: ||p_i - p_j|| >= radius for every pair i < j.

    Attributes:
        num_robots: N.
        radius: r > 0, the smallest allowed centre-to-centre distance.
        gamma: gain of alpha(h) = gamma h (1/s); gamma dt <= 1 keeps the Euler step safe.
        robot_dim: d.
    """

    num_robots: int
    radius: float
    gamma: float = 5.0
    robot_dim: int = 2

    def __post_init__(self):
        if int(self.num_robots) < 2:
            raise ValueError(f"num_robots must be >= 2 for pairwise rows, got {self.num_robots}")
        if not float(self.radius) > 0 or not np.isfinite(self.radius):
            raise ValueError(f"radius must be a positive finite number, got {self.radius}")
        if not float(self.gamma) > 0:
            raise ValueError(f"gamma must be positive, got {self.gamma}")

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """(I, J): the index arrays of all pairs i < j, each (N (N-1) / 2,)."""
        return np.triu_indices(self.num_robots, k=1)

    def barrier(self, x: Array) -> Array:
        """h_ij(x) = ||p_i - p_j||^2 - r^2 over the pairs, (N (N-1) / 2,)."""
        p = _positions(x, self.num_robots, self.robot_dim)
        I, J = self.pairs
        d = p[I] - p[J]
        return jnp.sum(d * d, axis=-1) - jnp.asarray(self.radius, x.dtype) ** 2

    def rows(self, dynamics, x: Array) -> HardRows:
        return _cbf_rows(self.barrier, float(self.gamma), dynamics, x)


@dataclass(frozen=True)
class ArenaCBF:
    """Keep every robot inside the box lo_k <= p_ik <= hi_k.

    Attributes:
        num_robots: N.
        lower: (d,) lower corner, as a tuple.
        upper: (d,) upper corner, as a tuple.
        gamma: gain of alpha(h) = gamma h.
        robot_dim: d.
    """

    num_robots: int
    lower: tuple
    upper: tuple
    gamma: float = 5.0
    robot_dim: int = 2

    def __post_init__(self):
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (self.robot_dim,) or hi.shape != (self.robot_dim,):
            raise ValueError(
                f"arena lower/upper must have {self.robot_dim} entries, got {self.lower}, "
                f"{self.upper}"
            )
        if not np.all(hi > lo) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError(f"arena needs finite lower < upper, got {self.lower}, {self.upper}")
        if not float(self.gamma) > 0:
            raise ValueError(f"gamma must be positive, got {self.gamma}")
        object.__setattr__(self, "lower", tuple(lo.tolist()))
        object.__setattr__(self, "upper", tuple(hi.tolist()))

    def barrier(self, x: Array) -> Array:
        """[p - lo; hi - p] flattened, (2 N d,)."""
        p = _positions(x, self.num_robots, self.robot_dim)
        lo = jnp.asarray(self.lower, x.dtype)
        hi = jnp.asarray(self.upper, x.dtype)
        return jnp.concatenate([(p - lo).reshape(-1), (hi - p).reshape(-1)])

    def rows(self, dynamics, x: Array) -> HardRows:
        return _cbf_rows(self.barrier, float(self.gamma), dynamics, x)


@dataclass(frozen=True)
class InputBox:
    """Per-component input bounds |u_k| <= bound_k (e.g. v_max and omega_max of unicycles),
    handed to the QP as bounds of its variables (no rows).

    Attributes:
        bounds: (m,) positive bounds, as a tuple.
    """

    bounds: tuple

    def __post_init__(self):
        b = np.asarray(self.bounds, float)
        if b.ndim != 1 or b.size == 0 or not np.all(b > 0) or not np.all(np.isfinite(b)):
            raise ValueError(f"bounds must be a non-empty tuple of positive numbers, got {b}")
        object.__setattr__(self, "bounds", tuple(b.tolist()))

    def input_bounds(self, dynamics, x: Array) -> tuple[Array, Array]:
        """``(lo (m,), hi (m,))`` = ``(-bounds, bounds)``."""
        m = len(self.bounds)
        if m != dynamics.control_dim:
            raise ValueError(f"InputBox has {m} bounds, the dynamics {dynamics.control_dim} inputs")
        b = jnp.asarray(self.bounds, x.dtype)
        return -b, b


@dataclass(frozen=True)
class HardConstraints:
    """A stack of hard-row producers, concatenated; the value of `ControllerConfig.safety`.

    Any object with ``rows(dynamics, x) -> HardRows`` may be a part.

    Attributes:
        parts: tuple of row producers (PairwiseCBF, ArenaCBF, InputBox, ...).
    """

    parts: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "parts", tuple(self.parts))
        for p in self.parts:
            if not (callable(getattr(p, "rows", None))
                    or callable(getattr(p, "input_bounds", None))):
                raise ValueError(f"every part needs a rows(dynamics, x) or an "
                                 f"input_bounds(dynamics, x) method, got {p!r}")

    def rows(self, dynamics, x: Array) -> HardRows:
        """All parts' rows stacked: a (S, m), b (S,)."""
        m = dynamics.control_dim
        rows = [p.rows(dynamics, x) for p in self.parts if callable(getattr(p, "rows", None))]
        if not rows:
            return HardRows(a=jnp.zeros((0, m), x.dtype), b=jnp.zeros((0,), x.dtype))
        return HardRows(
            a=jnp.concatenate([r.a for r in rows]), b=jnp.concatenate([r.b for r in rows])
        )

    def input_bounds(self, dynamics, x: Array):
        """The tightest ``(lo (m,), hi (m,))`` over the parts that bound the input, or
        ``(None, None)``."""
        return intersect_boxes(p.input_bounds(dynamics, x) for p in self.parts
                               if callable(getattr(p, "input_bounds", None)))


def intersect_boxes(boxes) -> tuple:
    """The intersection ``(lo, hi)`` of boxes ``(lo_k, hi_k)`` (elementwise max / min); a box
    ``(None, None)`` bounds nothing; ``(None, None)`` when none bounds anything."""
    lo = hi = None
    for bl, bh in boxes:
        if bl is None:
            continue
        lo = bl if lo is None else jnp.maximum(lo, bl)
        hi = bh if hi is None else jnp.minimum(hi, bh)
    return lo, hi


def safety_constraints(
    num_robots: int,
    radius: float | None = None,
    arena: Sequence[Sequence[float]] | None = None,
    gamma: float = 5.0,
    input_bounds: Sequence[float] | None = None,
    robot_dim: int = 2,
) -> HardConstraints:
    """The usual team safety set: pairwise distance, arena box and input bounds.

    Args:
        num_robots: N.
        radius: smallest allowed distance between two robots, or None for no pair rows.
        arena: ((lo_x, lo_y), (hi_x, hi_y)) box, or None.
        gamma: CBF gain (1/s).
        input_bounds: (m,) |u_k| bounds, or None (use `ControllerConfig.speed_limit`).
        robot_dim: d.
    """
    parts = []
    if radius is not None:
        parts.append(PairwiseCBF(int(num_robots), float(radius), float(gamma), int(robot_dim)))
    if arena is not None:
        lo, hi = arena
        parts.append(ArenaCBF(int(num_robots), tuple(lo), tuple(hi), float(gamma), int(robot_dim)))
    if input_bounds is not None:
        parts.append(InputBox(tuple(input_bounds)))
    return HardConstraints(tuple(parts))


def min_pair_distance(positions) -> np.ndarray:
    """Smallest distance between two robots, for positions (..., N, d); NumPy."""
    p = np.asarray(positions)
    N = p.shape[-2]
    I, J = np.triu_indices(N, k=1)
    return np.linalg.norm(p[..., I, :] - p[..., J, :], axis=-1).min(axis=-1)
