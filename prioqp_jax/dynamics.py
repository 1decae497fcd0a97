"""Control-affine dynamics  x' = f0(x) + f1(x) u.

A system is a small frozen dataclass: its sizes and its two vector fields are *static*
structure (hashable, so it can be a static argument of `jax.jit`), while states and inputs
are traced arrays. Every function here takes one state; batch with `jax.vmap`.

The paper's robots are planar single integrators x_i' = u_i; a team of N of them is one
control-affine system on the stacked state x = [x_1, ..., x_N] in R^{2N} with f0 = 0 and
f1 = I (Appendix B). The double integrator of Appendix A is x' = A x + B u.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray


@dataclass(frozen=True)
class ControlAffine(ABC):
    """A control-affine system x' = f0(x) + f1(x) u.

    Subclasses define `drift` (f0: (n,) -> (n,)) and `input_matrix` (f1: (n,) -> (n, m)).

    Attributes:
        state_dim: n, the size of x.
        control_dim: m, the size of u.
    """

    state_dim: int
    control_dim: int

    @abstractmethod
    def drift(self, x: Array) -> Array:
        """f0(x): (n,) drift vector field."""

    @abstractmethod
    def input_matrix(self, x: Array) -> Array:
        """f1(x): (n, m) input vector fields as columns."""

    def velocity(self, x: Array, u: Array) -> Array:
        """x' = f0(x) + f1(x) u, shape (n,)."""
        return self.drift(x) + self.input_matrix(x) @ u

    def step(self, x: Array, u: Array, dt: float) -> Array:
        """One explicit (forward Euler) step x + dt (f0(x) + f1(x) u), shape (n,)."""
        return x + dt * self.velocity(x, u)

    @property
    def driftless(self) -> bool:
        """True when f0 = 0 identically (Proposition 1's assumption 2)."""
        return False


@dataclass(frozen=True)
class SingleIntegratorTeam(ControlAffine):
    """N robots in R^d with x_i' = u_i, stacked: x, u in R^{N d}, f0 = 0, f1 = I.

    Robot i's position is x[i*d:(i+1)*d]; `positions(x)` reshapes to (N, d).
    """

    num_robots: int = 1
    robot_dim: int = 2

    def __init__(self, num_robots: int, robot_dim: int = 2):
        if int(num_robots) < 1:
            raise ValueError(f"num_robots must be >= 1, got {num_robots}")
        if int(robot_dim) < 1:
            raise ValueError(f"robot_dim must be >= 1, got {robot_dim}")
        n = int(num_robots) * int(robot_dim)
        object.__setattr__(self, "state_dim", n)
        object.__setattr__(self, "control_dim", n)
        object.__setattr__(self, "num_robots", int(num_robots))
        object.__setattr__(self, "robot_dim", int(robot_dim))

    def drift(self, x: Array) -> Array:
        return jnp.zeros_like(x)

    def input_matrix(self, x: Array) -> Array:
        return jnp.eye(self.state_dim, dtype=x.dtype)

    def velocity(self, x: Array, u: Array) -> Array:
        return u  # f1 = I: skip the (n, n) matmul on the hot path

    def positions(self, x: Array) -> Array:
        """(N d,) team state -> (N, d) robot positions."""
        return x.reshape(x.shape[:-1] + (self.num_robots, self.robot_dim))

    @property
    def driftless(self) -> bool:
        return True


@dataclass(frozen=True)
class LinearSystem(ControlAffine):
    """x' = A x + B u with constant A (n, n) and B (n, m), stored as nested tuples (hashable)."""

    A: tuple = ()
    B: tuple = ()

    def __init__(self, A, B):
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (n, n), got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must be (n, m) with n = {A.shape[0]}, got shape {B.shape}")
        object.__setattr__(self, "state_dim", A.shape[0])
        object.__setattr__(self, "control_dim", B.shape[1])
        object.__setattr__(self, "A", tuple(map(tuple, A.tolist())))
        object.__setattr__(self, "B", tuple(map(tuple, B.tolist())))

    def drift(self, x: Array) -> Array:
        return jnp.asarray(self.A, dtype=x.dtype) @ x

    def input_matrix(self, x: Array) -> Array:
        return jnp.asarray(self.B, dtype=x.dtype)

    @property
    def driftless(self) -> bool:
        return not np.any(np.asarray(self.A))


def double_integrator() -> LinearSystem:
    """The double integrator of Appendix A: x1' = x2, x2' = u (n = 2, m = 1)."""
    return LinearSystem(A=[[0.0, 1.0], [0.0, 0.0]], B=[[0.0], [1.0]])


def single_integrator_team(num_robots: int, robot_dim: int = 2) -> SingleIntegratorTeam:
    """A team of `num_robots` single integrators in R^robot_dim (the paper's robots)."""
    return SingleIntegratorTeam(num_robots, robot_dim)


@dataclass(frozen=True)
class UnicycleTeam(ControlAffine):
    """N differential-drive (unicycle) robots seen through their virtual points.

    A unicycle at centre c_i with heading theta_i moves as c_i' = v_i [cos theta_i,
    sin theta_i], theta_i' = omega_i. The near-identity diffeomorphism of multi-robot testbeds
    takes the point p_i = c_i + ell [cos theta_i, sin theta_i] a distance ell ahead of the
    axle, whose velocity is

        p_i' = R(theta_i) diag(1, ell) [v_i, omega_i]
             = v_i [cos theta_i, sin theta_i] + ell omega_i [-sin theta_i, cos theta_i],

    an invertible map of the inputs for ell > 0: p_i is a single integrator driven through a
    state-dependent f1. The team state stacks x = [p_1 .. p_N (2N), theta_1 .. theta_N (N)].

    Inputs. With `scaled_turn_rate=True` (default) u = [v_1 .. v_N, ell omega_1 .. ell
    omega_N]: the second block is the virtual point's sideways speed, so p_i' = R(theta_i) u_i
    with R a rotation and ||u||^2 = sum_i ||p_i'||^2. The controller's min-norm objective then
    weighs the points' velocities exactly as for single integrators: its QP is the single
    integrators' QP rotated robot by robot, and (speed bounds aside) the points follow the
    single-integrator solution, which is the standard "single-integrator controller through
    the diffeomorphism" of testbeds (v = e_theta' mu, omega = e_perp' mu / ell). With
    `scaled_turn_rate=False`, u = [v, omega] in physical units; the objective v^2 + omega^2
    then makes sideways motion of the point cost 1/ell^2 more than forward motion (slow to
    correct a bad heading). `wheel_commands` returns (v, omega) either way.

    Because the virtual points come first, every team task written for single integrators
    (on x[:2N]; see `tasks.on_positions`) drives unicycles unchanged, and the controller's
    autodiff rows pick up f1(x) by themselves.

    Integration: `step` is explicit Euler in these coordinates (p and theta advance by dt
    times their velocities), a first-order discretisation of the same ODE as Euler in
    (c, theta); it keeps the virtual points exact single integrators between steps, which is
    what makes the CBF rows of `prioqp_jax.safety` exact.

    Attributes:
        num_robots: N.
        ell: ell > 0, distance of the virtual point ahead of the axle.
        scaled_turn_rate: input block 2 is ell omega (True) or omega (False).
    """

    num_robots: int = 1
    ell: float = 0.1
    scaled_turn_rate: bool = True

    def __init__(self, num_robots: int, ell: float = 0.1, scaled_turn_rate: bool = True):
        if int(num_robots) < 1:
            raise ValueError(f"num_robots must be >= 1, got {num_robots}")
        if not float(ell) > 0 or not np.isfinite(ell):
            raise ValueError(f"ell must be a positive finite number, got {ell}")
        object.__setattr__(self, "state_dim", 3 * int(num_robots))
        object.__setattr__(self, "control_dim", 2 * int(num_robots))
        object.__setattr__(self, "num_robots", int(num_robots))
        object.__setattr__(self, "ell", float(ell))
        object.__setattr__(self, "scaled_turn_rate", bool(scaled_turn_rate))

    @property
    def robot_dim(self) -> int:
        return 2

    @property
    def _side_gain(self) -> float:
        """Sideways point speed per unit of input block 2."""
        return 1.0 if self.scaled_turn_rate else self.ell

    @property
    def _turn_gain(self) -> float:
        """theta' per unit of input block 2."""
        return 1.0 / self.ell if self.scaled_turn_rate else 1.0

    def wheel_commands(self, u: Array) -> tuple[Array, Array]:
        """(v (N,), omega (N,)) of the input u (2N,)."""
        N = self.num_robots
        return u[..., :N], u[..., N:] * self._turn_gain

    def drift(self, x: Array) -> Array:
        return jnp.zeros_like(x)

    def input_matrix(self, x: Array) -> Array:
        N = self.num_robots
        th = x[2 * N :]
        c, s = jnp.cos(th), jnp.sin(th)
        eye = jnp.eye(N, dtype=x.dtype)
        # rows 2i, 2i+1 (p_i) and 2N + i (theta_i); columns v (N) then the turn input (N)
        dv = jnp.stack([c[:, None] * eye, s[:, None] * eye], axis=1).reshape(2 * N, N)
        dw = self._side_gain * jnp.stack([-s[:, None] * eye, c[:, None] * eye], axis=1)
        top = jnp.concatenate([dv, dw.reshape(2 * N, N)], axis=1)
        bottom = jnp.concatenate([jnp.zeros((N, N), x.dtype), self._turn_gain * eye], axis=1)
        return jnp.concatenate([top, bottom], axis=0)

    def velocity(self, x: Array, u: Array) -> Array:
        N = self.num_robots
        th = x[2 * N :]
        v, w = u[:N], u[N:]
        c, s = jnp.cos(th), jnp.sin(th)
        g = self._side_gain
        pdot = jnp.stack([v * c - g * w * s, v * s + g * w * c], axis=-1)
        return jnp.concatenate([pdot.reshape(-1), self._turn_gain * w])

    def positions(self, x: Array) -> Array:
        """(3N,) state -> (N, 2) virtual points p_i."""
        N = self.num_robots
        return x[..., : 2 * N].reshape(x.shape[:-1] + (N, 2))

    def headings(self, x: Array) -> Array:
        """(3N,) state -> (N,) headings theta_i."""
        return x[..., 2 * self.num_robots :]

    def centers(self, x: Array) -> Array:
        """(3N,) state -> (N, 2) axle centres c_i = p_i - ell [cos theta_i, sin theta_i]."""
        th = self.headings(x)
        return self.positions(x) - self.ell * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)

    def state_from_centers(self, centers, headings) -> Array:
        """Team state from axle centres (N, 2) and headings (N,): x = [p (2N), theta (N)]."""
        c = jnp.asarray(centers)
        th = jnp.asarray(headings, c.dtype)
        p = c + self.ell * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
        return jnp.concatenate([p.reshape(-1), th])

    @property
    def driftless(self) -> bool:
        return True


def unicycle_team(num_robots: int, ell: float = 0.1, scaled_turn_rate: bool = True) -> UnicycleTeam:
    """A team of `num_robots` unicycles through virtual points `ell` ahead of the axle."""
    return UnicycleTeam(num_robots, ell, scaled_turn_rate)
