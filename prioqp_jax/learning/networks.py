"""Flax value networks that are control Lyapunov function candidates by construction.

A value network maps a state x (n,) to J(x) >= 0 in three stages:

    s = features(params_of_task, x)      (d,)  task features with the goal at s = 0
    z = phi(s) - phi(0)                  (k,)  phi(s) = L s + MLP_tanh(s)   (L: linear skip)
    J = scale * head(s) + pd * ||s||^2

so J(goal) = 0 *exactly* (the paper's shift J~ - J~(0), built into the forward pass) and
J >= 0 everywhere. The tanh MLPs keep J smooth (C-infinity), so grad J -- all the CLF-QP
needs -- is well defined and continuous. The heads:

    "quadratic"  ||z||^2                         x'Px-like bowls (LQR, Appendix A)
    "conic"      cone(A s) exp(m(s))             the value of a cost with a constant c > 0
    "mixed"      cone(A s) exp(m(s)) + ||z||^2   grows like 2 sqrt(c) * distance at the goal;
                                                 "mixed" adds the faster-than-linear growth
                                                 that a state cost q brings far away

with cone(v) = sqrt(||v||^2 + eps^2) - eps (a cone rounded inside ||v|| < eps), A (k, d) a
learned linear map (k >= d, initialised to the identity) and m a bounded scalar tanh MLP.
The cone sits on a *linear* map of s on purpose: a cone of a nonlinear z would have its
tip wherever z vanishes, and when k < d (or phi is not injective) that is a whole ridge
of kinks away from the goal -- a trap for a CLF controller. exp(m) in [e^-B, e^B] bends
the level sets without creating new zeros.

The tiny ``pd * ||s||^2`` term makes J positive definite in s (not merely >= 0), so a
learned J can never have a flat zero away from the goal.

We use flax.linen rather than nnx: a linen module is a pure ``apply(params, s)``, which is
exactly the ``Task.value_fn(params, x)`` signature (params a plain pytree, traced through
jit/vmap, serialisable with flax.serialization), with no split/merge of mutable objects.

`ValueNetwork` is the static, hashable handle the controller sees: a frozen dataclass that
compares equal whenever its configuration does, so jit caches hit across tasks/calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray

HEADS = ("quadratic", "conic", "mixed")


class ValueMLP(nn.Module):
    """J(s) = scale * head(phi(s) - phi(0)) + pd * ||s||^2 for one feature vector s (d,).

    Attributes:
        hidden: widths of the tanh hidden layers.
        out_dim: k, size of z and of A s (choose k >= d for the conic heads).
        head: one of HEADS.
        eps: cone rounding radius of the conic heads, in feature units.
        scale: fixed output scale (sets the magnitude of J at initialization).
        pd: weight of the positive-definiteness term.
        param_dtype: dtype of the parameters.
    """

    hidden: Sequence[int] = (64, 64)
    out_dim: int = 8
    head: str = "quadratic"
    eps: float = 0.1
    scale: float = 1.0
    pd: float = 1e-3
    param_dtype: jnp.dtype = jnp.float32

    def setup(self):
        small = nn.initializers.variance_scaling(0.1, "fan_in", "truncated_normal")
        if self.head in ("quadratic", "mixed"):
            # One set of submodules called at s and at 0: the shift shares weights.
            self.skip = nn.Dense(self.out_dim, use_bias=False, param_dtype=self.param_dtype)
            self.layers = [nn.Dense(h, param_dtype=self.param_dtype) for h in self.hidden]
            # A small last layer starts phi close to the linear skip, i.e. J close to a
            # quadratic form of the features, which is already a decent CLF.
            self.last = nn.Dense(self.out_dim, param_dtype=self.param_dtype, kernel_init=small)
        if self.head in ("conic", "mixed"):
            self.cone_map = nn.Dense(
                self.out_dim, use_bias=False, param_dtype=self.param_dtype, kernel_init=_eye_init
            )
            self.m_layers = [nn.Dense(h, param_dtype=self.param_dtype) for h in self.hidden]
            self.m_last = nn.Dense(1, param_dtype=self.param_dtype, kernel_init=small)

    def phi(self, s: Array) -> Array:
        h = s
        for layer in self.layers:
            h = jnp.tanh(layer(h))
        return self.skip(s) + self.last(h)

    def log_factor(self, s: Array) -> Array:
        h = s
        for layer in self.m_layers:
            h = jnp.tanh(layer(h))
        return self.m_last(h)[..., 0]

    def __call__(self, s: Array) -> Array:
        if self.head not in HEADS:  # validated in NetworkConfig; kept for direct users
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        j = jnp.zeros(s.shape[:-1], s.dtype)
        if self.head in ("quadratic", "mixed"):
            z = self.phi(s) - self.phi(jnp.zeros_like(s))
            j = j + jnp.sum(z * z, axis=-1)
        if self.head in ("conic", "mixed"):
            j = j + _cone(self.cone_map(s), self.eps) * jnp.exp(self.log_factor(s))
        return self.scale * j + self.pd * jnp.sum(s * s, axis=-1)


def _eye_init(key, shape, dtype=jnp.float32):
    """(d, k) kernel with the identity on its leading block: cone(A s) starts as ||s||."""
    del key
    return jnp.eye(shape[0], shape[1], dtype=dtype)


def _cone(z: Array, eps: float) -> Array:
    """sqrt(||z||^2 + eps^2) - eps: >= 0, = 0 only at z = 0, smooth, ~||z|| for ||z|| >> eps."""
    sq = jnp.sum(z * z, axis=-1)
    # (sq) / (sqrt(sq + eps^2) + eps) equals sqrt(sq + eps^2) - eps without cancellation.
    return sq / (jnp.sqrt(sq + eps * eps) + eps)


# --------------------------------------------------------------------------- features


@dataclass(frozen=True)
class StateFeatures:
    """s = x / scale: the state itself, goal at the origin (double integrator, go-to-goal).

    Attributes:
        scale: length scale dividing the state (keeps the tanh layers in range).
    """

    scale: float = 1.0

    def __call__(self, task_params, x: Array) -> Array:
        del task_params
        return x / self.scale


@dataclass(frozen=True)
class RadialFeatures:
    """s = [(sqrt(||x||^2 + delta^2) - delta) / scale]: the (smoothed) distance to the goal.

    For a rotation-invariant problem (go-to-goal: g = c + a ||e||^2 + ||u||^2 with
    single-integrator dynamics is invariant under rotations of e) J* is radial, so a network
    of the distance alone is the right inductive bias: grad J = F'(s) e / sqrt(||e||^2 +
    delta^2) / scale points exactly along e, whatever the fit error of F. The smoothing
    delta keeps J C-infinity at the goal (the cone of a shortest-path value is rounded
    inside ||e|| < delta).

    Attributes:
        scale: length scale.
        delta: rounding radius at the goal (same units as x).
    """

    scale: float = 1.0
    delta: float = 0.01

    def __call__(self, task_params, x: Array) -> Array:
        del task_params
        sq = jnp.sum(x * x, axis=-1, keepdims=True)
        # sq / (sqrt(sq + d^2) + d) == sqrt(sq + d^2) - d, without cancellation near 0.
        return sq / (jnp.sqrt(sq + self.delta**2) + self.delta) / self.scale


@dataclass(frozen=True)
class EdgeFeatures:
    """Translation/rotation/reflection-invariant formation features.

    s_k = (||x_i - x_j||^2 - W_ij^2) / scale  for each edge k = (i, j), i < j, W_ij > 0.

    All s_k vanish exactly on the desired formation wherever it sits and however it is
    rotated, so J(s) = 0 there; since J depends on x only through pairwise differences,
    grad J is orthogonal to every rigid motion of the team -- the formation task never
    asks the team to translate, which is what lets a go-to-goal task move the whole
    formation (phase 3 of the hexagon experiment).

    Attributes:
        edges: ((i, j), ...) static edge list.
        robot_dim: d.
        scale: divides the squared-distance errors.
    Task params: ``{"W": (N, N)}`` desired distances (traced).
    """

    edges: tuple = ()
    robot_dim: int = 2
    scale: float = 1.0

    def __call__(self, task_params, x: Array) -> Array:
        p = x.reshape(-1, self.robot_dim)
        i = np.array([e[0] for e in self.edges])
        j = np.array([e[1] for e in self.edges])
        d = p[i] - p[j]
        sq = jnp.sum(d * d, axis=-1)
        W = jnp.asarray(task_params["W"], dtype=x.dtype)
        return (sq - W[i, j] ** 2) / self.scale


def edges_of(W) -> tuple:
    """Edges (i, j), i < j, with W_ij > 0, as a hashable tuple of int pairs."""
    W = np.asarray(W)
    n = W.shape[0]
    return tuple((i, j) for i in range(n) for j in range(i + 1, n) if W[i, j] > 0)


# --------------------------------------------------------------------------- network


@dataclass(frozen=True)
class NetworkConfig:
    """Hyper-parameters of a value network (all static, JSON-serialisable).

    Attributes:
        hidden: tanh hidden widths.
        out_dim: size of z.
        head: "quadratic", "conic" or "mixed".
        eps: cone rounding radius (z units).
        scale: output scale.
        pd: positive-definiteness weight.
    """

    hidden: tuple = (64, 64)
    out_dim: int = 8
    head: str = "quadratic"
    eps: float = 0.1
    scale: float = 1.0
    pd: float = 1e-3

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if int(self.out_dim) < 1:
            raise ValueError(f"out_dim must be >= 1, got {self.out_dim}")
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden widths must be >= 1, got {self.hidden}")
        if not (self.eps > 0 and self.scale > 0 and self.pd >= 0):
            raise ValueError("need eps > 0, scale > 0, pd >= 0")

    def to_dict(self) -> dict:
        return {
            "hidden": list(self.hidden),
            "out_dim": int(self.out_dim),
            "head": self.head,
            "eps": float(self.eps),
            "scale": float(self.scale),
            "pd": float(self.pd),
        }

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        return cls(
            hidden=tuple(d["hidden"]),
            out_dim=int(d["out_dim"]),
            head=str(d["head"]),
            eps=float(d["eps"]),
            scale=float(d["scale"]),
            pd=float(d["pd"]),
        )


@dataclass(frozen=True)
class ValueNetwork:
    """Static handle (params, x) -> J(x): features, then `ValueMLP`.

    Hashable and equal whenever its configuration is, so it can be a `Task.value_fn`
    (or the single-robot function lifted by `tasks.RobotRelative`) without defeating the
    jit cache.

    ``params`` is ``{"net": <flax params>, **feature params}`` for the feature maps that
    need data (EdgeFeatures needs "W"); for StateFeatures it may be the flax params alone
    or that same dict.

    Attributes:
        features: a frozen-dataclass feature map (task_params, x) -> s (d,).
        config: NetworkConfig.
    """

    features: object = field(default_factory=StateFeatures)
    config: NetworkConfig = field(default_factory=NetworkConfig)

    def module(self, param_dtype=jnp.float32) -> ValueMLP:
        c = self.config
        return ValueMLP(
            hidden=c.hidden,
            out_dim=c.out_dim,
            head=c.head,
            eps=c.eps,
            scale=c.scale,
            pd=c.pd,
            param_dtype=param_dtype,
        )

    def init(self, key: Array, feature_dim: int, dtype=jnp.float32):
        """Fresh flax parameters for features of size `feature_dim` (explicit PRNG key)."""
        return self.module(dtype).init(key, jnp.zeros((feature_dim,), dtype))["params"]

    def __call__(self, params, x: Array) -> Array:
        """J(x), scalar; x (n,). Batch with jax.vmap."""
        if isinstance(params, dict) and "net" in params:
            net, task_params = params["net"], params
        else:
            net, task_params = params, None
        s = self.features(task_params, x)
        return self.module().apply({"params": net}, s)
