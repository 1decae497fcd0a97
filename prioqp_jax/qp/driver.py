"""One batched solve: the stages over a batch, each on the problems that need it.

For a batch of ``B`` problems of one shape (``solve_qp_batch``, and ``vmap(solve_qp)``
through its batching rule; a single ``solve_qp`` is a batch of one):

1. Every stage inspects its problems itself (:func:`prioqp_jax.qp.scaling.inspect`: the data
   are read once per stage, while they are in cache) and checks its point on the original
   problem (:mod:`prioqp_jax.qp.certificate`).
2. *Warm faces* (warm starts only): every problem, batch-wide, no loop
   (:func:`prioqp_jax.qp.stages.warm_stage`); on the problems a face does not finish,
   up to ``WARM_FACE_STEPS`` primal-dual active-set steps from it (each the face its point
   points to: rows it violates enter, rows with negative multipliers leave, inputs that
   reach or leave a bound are fixed or freed), then each older face with its steps
   (gathered, as below).
3. *Fast path*: principal pivoting, 4. *QR face solves* and 5. the *safeguarded path*,
   each on the problems that need it only, in chunks of ``chunk`` problems (the two rare
   stages: ``QR_CHUNK`` and ``SAFEGUARD_CHUNK``) gathered from the batch
   (:func:`prioqp_jax.qp.batching.for_lanes`; a cold start's fast path slices the whole
   batch). A vmapped while loop runs every lane of a chunk as long as the slowest, so
   one hard problem holds up its own chunk only, and a rare stage costs a chunk or two.
6. *Proximal outer steps* for a singular Hessian, then back to 3. for those problems.
7. *Statuses* from the checks on the unscaled data (:mod:`prioqp_jax.qp.certificate`).

Proximal steps. For a singular ``P`` the stages would divide by zero, so the solver takes
proximal-point steps on the primal, as OSQP and ProxQP do::

    z_{j+1} = argmin  1/2 z'Pz + q'z + rho/2 |z - z_j|^2   s.t. the constraints,

each a strictly convex problem (``P + rho I``, linear term ``q - rho z_j``) solved by the
stages as usual, warm-started from the previous step's face. Its fixed points are exactly
the solutions; on polyhedral problems the iteration reaches the optimal face after
finitely many steps and then converges like iterative refinement. It stops when the point
passes the certificate on the *original* problem (``kkt_residual <= tol``), when a step
proves the constraints infeasible (a Farkas ray: feasibility does not depend on ``P``),
after ``prox_steps`` steps (``MAX_ITER``), or when the steps keep their length along one
direction that proves the objective unbounded below (``DUAL_INFEASIBLE``: ``P d = 0``,
``q'd < 0``, and from the step's feasible point neither the curvature ``d'P d`` nor a row
or bound stops the descent before ``|z|_inf = 1 / ulp``:
:func:`prioqp_jax.qp.certificate.unbounded_certificate`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from prioqp_jax.qp.batching import for_lanes
from prioqp_jax.qp.certificate import unbounded_certificate
from prioqp_jax.qp.solution import QPSolution, QPStatus
from prioqp_jax.qp.stages import (
    LaneData,
    LaneResult,
    Settings,
    Stage,
    WarmOutcome,
    empty_result,
    face_of,
    fast_stage,
    join_rows,
    qr_stage,
    safeguard_stage,
    split_rows,
    warm_stage,
)

#: Lanes per chunk of the QR face stage and of the safeguarded stage (at most ``chunk``).
#: They run on few lanes (in a warm-started closed loop: ~10 of 500 teams reach the QR
#: stage and ~0.4 the safeguarded one per step), and a gathered chunk costs its full width
#: whatever number of its slots are real, for as many iterations as its slowest lane: the
#: safeguarded loop over a 64-lane chunk cost 100 ms per call for one or two real lanes.
#: (QR chunks of 16 or 8 lanes left two float32 problems of the l >= 1e-6 family SOLVED
#: with z 1.8e-3 away from DAQP's instead of 1e-4: the batched kernels of narrower batches
#: round differently, and those faces are ill-conditioned.)
QR_CHUNK = 32
SAFEGUARD_CHUNK = 4
#: Primal-dual active-set steps tried from each warm face on the problems it does not
#: finish (:func:`prioqp_jax.qp.stages.next_face`), each on those problems only.
WARM_FACE_STEPS = 2


class SolveSettings(NamedTuple):
    """Static settings of one batched solve (hashable).

    Attributes:
        stages: the stages' :class:`prioqp_jax.qp.stages.Settings`.
        tol: the certificate tolerance (``SOLVED`` needs ``kkt_residual <= tol``).
        chunk: problems per chunk of the fast path.
        prox_steps: proximal outer steps at most (singular Hessians).
    """

    stages: Settings
    tol: float
    chunk: int
    prox_steps: int = 200


class _Loop(NamedTuple):
    lanes: LaneResult
    center: jax.Array  # (B, n) proximal centres
    last_move: jax.Array  # (B,) length of the last proximal step
    outer: jax.Array  # (B,) proximal steps taken
    spent: jax.Array  # (B,) iterations of the finished proximal steps
    unbounded: jax.Array  # (B,) bool


def batched_solve(data: LaneData, init: tuple[QPSolution, ...] | None,
                  s: SolveSettings) -> QPSolution:
    """Solve every problem of ``data`` (each leaf with a leading batch axis ``B``);
    ``init`` (batched, or None for a cold start) holds the warm starts, newest first."""
    cfg = s.stages
    B, n = data.q.shape
    m, p = data.G.shape[1], data.A.shape[1]
    dtype = data.q.dtype
    bound_rows = cfg.bound_rows
    k = p + m + (2 * n if bound_rows else 0)
    chunk = min(s.chunk, B)
    lanes = jax.vmap(lambda st: empty_result(n, k, dtype, st))(
        jnp.full((B,), Stage.FAST, jnp.int32))
    center = jnp.zeros((B, n), dtype)
    if init is not None:
        def start(c: QPSolution) -> LaneResult:
            y = join_rows(c.y_ineq, c.y_eq, c.y_lb, c.y_ub, bound_rows)
            zero = jnp.zeros_like(c.y_lb)
            return lanes._replace(z=c.z, y=y, y_lb=zero if bound_rows else c.y_lb,
                                  y_ub=zero if bound_rows else c.y_ub)

        def attempt(t, carry):
            # 2. the previous faces: the newest batch-wide, then WARM_FACE_STEPS active-set
            # steps from it on the problems it did not finish, then each older face and its
            # steps on the problems still unfinished (those keep the newest as the fast
            # path's warm start)
            lanes, face, moved = carry  # a WarmOutcome of the whole batch
            i, step = t // (1 + WARM_FACE_STEPS), t % (1 + WARM_FACE_STEPS)
            fresh = step == 0
            todo = (t == 0) | ((lanes.stage != Stage.DONE) & (fresh | moved))
            candidate = jax.tree_util.tree_map(lambda a: a[i], candidates)
            face = jax.tree_util.tree_map(lambda c, f: jnp.where(fresh, c, f), candidate, face)
            # (a lane a face does not finish keeps what it had)
            return for_lanes(lambda a: warm_stage(*a[:3], cfg=cfg, kept=a[3]),
                             (data, center, face, lanes), WarmOutcome(lanes, face, moved), todo,
                             chunk)

        # (one loop over the faces, newest first: the warm stage is compiled once; a face
        # is its multipliers only, so besides the kept results the attempts gather, select
        # and write three fields a lane)
        starts = [start(c) for c in init]
        candidates = jax.tree_util.tree_map(lambda *c: jnp.stack(c), *map(face_of, starts))
        lanes = jax.lax.fori_loop(0, len(init) * (1 + WARM_FACE_STEPS), attempt,
                                  WarmOutcome(starts[0], face_of(starts[0]),
                                              jnp.zeros((B,), bool))).result

    def stage(lanes, center, fn, code, size):
        """``fn`` on the problems at stage ``code``, in chunks of ``size``."""
        return for_lanes(jax.vmap(lambda a: fn(*a, cfg=cfg)), (data, center, lanes), lanes,
                         lanes.stage == code, min(chunk, size))

    def body(st: _Loop) -> _Loop:
        busy = st.lanes.stage != Stage.DONE
        # 3.-5. the fast path, the QR face solves, the safeguarded path
        lanes = stage(st.lanes, st.center, fast_stage, Stage.FAST, chunk)
        lanes = stage(lanes, st.center, qr_stage, Stage.QR, QR_CHUNK)
        lanes = stage(lanes, st.center, safeguard_stage, Stage.SAFEGUARD, SAFEGUARD_CHUNK)
        # 6. another proximal step where a singular Hessian's step is not the answer yet
        moved = busy & lanes.singular
        move = jnp.max(jnp.abs(lanes.z - st.center), axis=-1)
        ray = (lanes.z - st.center) / jnp.where(move > 0, move, 1.0)[:, None]
        # (from a point a stage certified: the direction is checked from a feasible point)
        steady = moved & lanes.converged & (st.outer >= 1) & (move >= 0.5 * st.last_move)
        unbounded = for_lanes(
            jax.vmap(lambda a: unbounded_certificate(*a[0], a[1], a[2])), (data, ray, lanes.z),
            jnp.zeros((B,), bool), steady, chunk)
        again = (moved & lanes.converged & ~lanes.infeasible & ~unbounded
                 & (lanes.residual > s.tol) & (move > 0))
        out_of_steps = again & (st.outer + 1 >= s.prox_steps)
        again = again & ~out_of_steps
        # (each proximal step gets the whole iteration budget)
        spent = st.spent + jnp.where(again, lanes.iterations, 0)
        lanes = lanes._replace(
            z=jnp.where(unbounded[:, None], ray, lanes.z),
            converged=lanes.converged & ~out_of_steps,
            iterations=jnp.where(again, 0, lanes.iterations),
            stage=jnp.where(again, Stage.FAST, lanes.stage).astype(jnp.int32))
        return _Loop(lanes, jnp.where(again[:, None], lanes.z, st.center),
                     jnp.where(moved, move, st.last_move),
                     st.outer + (moved & again).astype(jnp.int32), spent,
                     st.unbounded | unbounded)

    zeros = jnp.zeros((B,), jnp.int32)
    st = _Loop(lanes, center, jnp.full((B,), jnp.inf, dtype), zeros, zeros,
               jnp.zeros((B,), bool))
    st = jax.lax.while_loop(lambda st: jnp.any(st.lanes.stage != Stage.DONE), body, st)
    split = partial(split_rows, p=p, m=m, n=n, bound_rows=bound_rows)
    lanes = st.lanes._replace(iterations=st.lanes.iterations + st.spent)
    return _solution(lanes, st.unbounded, st.outer, s, split)


def _solution(lanes: LaneResult, unbounded, outer, s: SolveSettings, split) -> QPSolution:
    """Statuses and the :class:`QPSolution` of the batch (module docstring, step 7)."""
    y_ineq, y_eq, y_lb, y_ub = split(lanes)
    z = lanes.z
    good = lanes.finite & lanes.convex
    solved = lanes.converged & (lanes.residual <= s.tol) & jnp.all(jnp.isfinite(z), axis=-1)
    status = jnp.where(
        ~lanes.finite, QPStatus.NONFINITE_INPUT,
        jnp.where(~lanes.convex, QPStatus.NOT_CONVEX,
                  jnp.where(lanes.infeasible, QPStatus.PRIMAL_INFEASIBLE,
                            jnp.where(unbounded, QPStatus.DUAL_INFEASIBLE,
                                      jnp.where(solved, QPStatus.SOLVED,
                                                jnp.where(lanes.converged, QPStatus.INACCURATE,
                                                          QPStatus.MAX_ITER)))))).astype(jnp.int32)
    keep = good[:, None]

    def clean(a):
        return jnp.where(keep & jnp.isfinite(a), a, 0.0)

    return QPSolution(
        z=clean(z), y_ineq=clean(y_ineq), y_eq=clean(y_eq), y_lb=clean(y_lb),
        y_ub=clean(y_ub), status=status, iterations=(lanes.iterations + outer).astype(jnp.int32),
        kkt_residual=jnp.where(good & jnp.isfinite(lanes.residual) | ~good, jnp.where(
            good, lanes.residual, 0.0), jnp.inf).astype(z.dtype))
