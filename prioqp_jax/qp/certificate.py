"""The checks behind the statuses, on the returned point, in the caller's units.

Whatever the solver did internally, the final status is decided here on the unscaled data:

* ``SOLVED`` needs :func:`kkt_residual` ``<= tol``: every row, bound, stationarity and
  complementarity condition relative to its own scale (see :class:`QPSolution`);
* ``PRIMAL_INFEASIBLE`` needs :func:`farkas_certificate`: ``y >= 0`` with
  ``G'y + A'y_eq + y_ub - y_lb ~ 0`` and ``h'y + b'y_eq + ub'y_ub - lb'y_lb < 0``;
* ``DUAL_INFEASIBLE`` needs :func:`unbounded_certificate`: a direction ``d`` with
  ``P d ~ 0``, ``A d = 0``, ``q'd < 0``, along which, from a feasible point, neither the
  curvature ``d'P d`` nor a row or bound stops the descent before ``|z|_inf = 1/ulp``.

Every ratio is computed so that a huge or tiny scale cannot overflow into a false pass: an
overflow gives ``inf`` or NaN, which fails every test.
"""

from __future__ import annotations

import jax.numpy as jnp


def _ratio(num, den):
    """``num / den`` elementwise with ``0 / 0 = 0`` and ``x / 0 = inf`` (``x > 0``)."""
    return jnp.where(num == 0, 0.0, num / jnp.where(den > 0, den, 0.0))


def _max(x):
    """Largest entry, NaN counted as infinite."""
    return jnp.max(jnp.where(jnp.isnan(x), jnp.inf, x), initial=0.0)


#: A row's own scale is at least this share of ``|G_i|_inf |z|_inf`` (:func:`_row_violation`).
ROW_SCALE_FLOOR = 1.0 / 64.0
#: A row's violation within this many ulp of ``|G_i|_inf |z|_inf`` is rounding.
ROW_ROUNDING_ULPS = 64.0


def _row_violation(excess, M, rhs, z, largest):
    """Each row's violation ``excess (r,)`` (``>= 0``) relative to the row's own scale: its
    right-hand side and its largest term, ``max(|rhs_i|, max_j |M_ij z_j|)``, but at least
    ``ROW_SCALE_FLOOR`` of ``largest`` (``|M_i|_inf |z|_inf``); 0 within
    ``ROW_ROUNDING_ULPS`` ulp of ``largest``.

    Why the row's own terms: ``|z|_inf`` may be a slack of 1e4 while the row is a safety
    constraint on inputs of 0.5, and ``tol |M_i|_inf |z|_inf`` would then accept a violation
    larger than the row itself. Why the floor: a row whose terms should all be 0 (a
    priority row ``delta_i >= l delta_j`` at ``delta = 0``) holds only to the rounding of the
    point's larger entries, a few hundred ulp of them in float64 (the Monte-Carlo study at
    rest), which against its own terms would be a violation of 100 %."""
    own = jnp.maximum(jnp.abs(rhs), jnp.max(jnp.abs(M) * jnp.abs(z), axis=1, initial=0.0))
    noise = excess <= ROW_ROUNDING_ULPS * jnp.finfo(excess.dtype).eps * largest
    return jnp.where(noise, 0.0, _ratio(excess, jnp.maximum(own, ROW_SCALE_FLOOR * largest)))


def kkt_residual(P, q, G, h, A, b, lb, ub, z, y_ineq, y_eq, y_lb, y_ub, *, bounds=True):
    """The largest relative KKT violation of ``(z, y)`` (``QPSolution.kkt_residual``).

    A row's violation is measured against its own scale ``max(|h_i|, max_j |G_ij z_j|)``
    (at least ``|G_i|_inf |z|_inf / 64``: :func:`_row_violation`), a bound's against its
    own ``max(|lb_j|, |z_j|)`` (``ub`` alike), complementarity and stationarity against the
    terms' magnitudes (see the comments below).

    Rows with ``h = +inf`` and infinite bounds are absent. Args are one problem's data
    (``P (n,)`` or ``(n, n)``, ``q (n,)``, ``G (m, n)``, ``h (m,)``, ``A (p, n)``, ``b (p,)``,
    ``lb, ub (n,)``) and its point and multipliers; ``bounds=False`` (static) skips the
    bound terms of a problem without bounds.
    """
    zinf = jnp.max(jnp.abs(z), initial=0.0)
    if P.ndim == 1:
        Pz = P * z
        Pz_terms = jnp.abs(Pz)
    else:  # (the terms' magnitudes: P z itself may cancel to ~0)
        Pz = P @ z
        Pz_terms = jnp.abs(P) @ jnp.abs(z)
    Gn = jnp.max(jnp.abs(G), axis=1, initial=0.0)
    stat = Pz + q + G.T @ y_ineq
    # each stationarity component against its own terms too, once it is above the rounding
    # of the largest terms (a variable whose terms are all small against the others' must
    # still be stationary: P = diag(1, 1e-12), q = (1, 1e-12) at z_2 = 0 is off by 1e-12
    # against a scale of 1, by 100 % of its own terms; a slack that should be 0 and is
    # 1e-8 in float32 is rounding)
    stat_terms = Pz_terms + jnp.abs(q) + jnp.abs(G).T @ jnp.abs(y_ineq)
    scale = jnp.maximum(jnp.max(Pz_terms, initial=0.0), jnp.max(jnp.abs(q), initial=0.0))
    scale = jnp.maximum(scale, jnp.max(Gn * jnp.abs(y_ineq), initial=0.0))
    parts = []
    if A.shape[0]:
        An = jnp.max(jnp.abs(A), axis=1, initial=0.0)
        stat = stat + A.T @ y_eq
        stat_terms = stat_terms + jnp.abs(A).T @ jnp.abs(y_eq)
        scale = jnp.maximum(scale, jnp.max(An * jnp.abs(y_eq), initial=0.0))
        parts.append(_row_violation(jnp.abs(A @ z - b), A, b, z, An * zinf))
    if bounds:
        stat = stat + y_ub - y_lb
        stat_terms = stat_terms + jnp.abs(y_ub) + jnp.abs(y_lb)
        scale = jnp.maximum(scale, jnp.maximum(jnp.max(jnp.abs(y_ub), initial=0.0),
                                               jnp.max(jnp.abs(y_lb), initial=0.0)))
    # rows: violation, complementarity (the smaller of the relative slack and the relative
    # multiplier, for a row with a multiplier), sign; an absent row must carry none
    present = h < jnp.inf
    h0 = jnp.where(present, h, 0.0)
    Gz, largest = G @ z, Gn * zinf
    slack = _ratio(h0 - Gz, jnp.maximum(jnp.abs(h0), largest))
    mult = _ratio(Gn * y_ineq, scale)
    over = _row_violation(jnp.maximum(Gz - h0, 0.0), G, h0, z, largest)
    rows = jnp.maximum(over, jnp.where(y_ineq != 0, jnp.minimum(jnp.abs(mult), jnp.abs(slack)),
                                       0.0))
    rows = jnp.maximum(rows, -mult)
    parts.append(jnp.where(present, rows, jnp.where(y_ineq != 0, jnp.inf, 0.0)))
    if bounds:
        for bound, y, sign in ((ub, y_ub, 1.0), (lb, y_lb, -1.0)):
            has = jnp.abs(bound) < jnp.inf
            b0 = jnp.where(has, bound, 0.0)
            gap = sign * (b0 - z)
            sl = _ratio(gap, jnp.maximum(jnp.abs(b0), zinf))
            # a violation against the bound's own scale (|z|_inf may be a slack of 1e4
            # while the bound is a speed limit of 0.06); complementarity, like the rows',
            # against the point's
            over = _ratio(jnp.maximum(-gap, 0.0), jnp.maximum(jnp.abs(b0), jnp.abs(z)))
            mu = _ratio(y, scale)
            val = jnp.maximum(jnp.maximum(over, -mu),
                              jnp.where(y != 0, jnp.minimum(jnp.abs(mu), jnp.abs(sl)), 0.0))
            parts.append(jnp.where(has, val, jnp.where(y != 0, jnp.inf, 0.0)))
    parts.append(_ratio(jnp.max(jnp.abs(stat), initial=0.0), scale)[None])
    rounding = jnp.abs(stat) <= 64 * jnp.finfo(stat.dtype).eps * scale
    parts.append(jnp.where(rounding, 0.0, _ratio(jnp.abs(stat), stat_terms)))
    res = _max(jnp.concatenate(parts))
    return jnp.where(jnp.all(jnp.isfinite(z)), res, jnp.inf)


def farkas_certificate(G, h, A, b, lb, ub, y_ineq, y_eq, y_lb, y_ub):
    """True when ``(y_ineq, y_eq, y_lb, y_ub)`` proves ``Gz <= h, Az = b, lb <= z <= ub``
    infeasible: nonnegative where it must be, ``|G'y + A'y_eq + y_ub - y_lb|_inf`` at most
    ``sqrt(ulp)`` of the largest sum of its terms' magnitudes, and ``h'y + b'y_eq +
    ub'y_ub - lb'y_lb`` negative by more than ``64 ulp`` of the sum of its terms'
    magnitudes (so that rounding cannot account for it). Absent rows and bounds must carry
    no multiplier.

    Every feasible ``z`` would satisfy ``r'z >= gap`` (``r = G'y + A'y_eq + y_ub - y_lb``,
    ``gap = h'y + ...`` above), so a nonzero ``r`` proves infeasibility only for the ``z``
    with ``|r'z| < -gap``. A component of ``r`` on a variable with the matching bound (``r_j
    > 0`` and ``lb_j`` finite, or ``r_j < 0`` and ``ub_j`` finite) is absorbed exactly into
    that bound's multiplier (the gap changes by ``-lb_j r_j`` or ``-ub_j r_j``); on the
    other variables the certificate must also rule out every ``|z|_inf < 1 / sqrt(ulp)``:
    ``sum |r_j| <= sqrt(ulp) |gap|``. (A controller QP's free slacks can be ~1e2 where
    its inputs are ~1: a residual of 1.9e-4 on a slack's column, small against the largest
    column's terms, does not prove a gap of -0.076.)"""
    dtype = y_ineq.dtype
    ulp = jnp.finfo(dtype).eps
    present = h < jnp.inf
    has_ub, has_lb = ub < jnp.inf, lb > -jnp.inf
    r = G.T @ y_ineq + A.T @ y_eq + y_ub - y_lb
    terms = jnp.abs(G).T @ jnp.abs(y_ineq) + jnp.abs(A).T @ jnp.abs(y_eq) + jnp.abs(y_ub) \
        + jnp.abs(y_lb)
    h0, ub0, lb0 = (jnp.where(present, h, 0.0), jnp.where(has_ub, ub, 0.0),
                    jnp.where(has_lb, lb, 0.0))
    gap = h0 @ y_ineq + b @ y_eq + ub0 @ y_ub - lb0 @ y_lb
    gap_terms = (jnp.abs(h0) @ jnp.abs(y_ineq) + jnp.abs(b) @ jnp.abs(y_eq)
                 + jnp.abs(ub0) @ jnp.abs(y_ub) + jnp.abs(lb0) @ jnp.abs(y_lb))
    signs = jnp.all(y_ineq >= 0) & jnp.all(y_lb >= 0) & jnp.all(y_ub >= 0)
    absent = (jnp.any(~present & (y_ineq != 0)) | jnp.any(~has_ub & (y_ub != 0))
              | jnp.any(~has_lb & (y_lb != 0)))
    small = jnp.max(jnp.abs(r), initial=0.0) <= jnp.sqrt(ulp) * jnp.max(terms, initial=0.0)
    negative = gap < -64 * ulp * gap_terms
    finite = jnp.isfinite(gap) & jnp.all(jnp.isfinite(r))
    # the residual absorbed by bounds, and what is left on the other variables
    to_lb, to_ub = (r > 0) & has_lb, (r < 0) & has_ub
    gap_bounded = gap - jnp.where(to_lb, lb0, jnp.where(to_ub, ub0, 0.0)) @ r
    rest = jnp.sum(jnp.where(to_lb | to_ub, 0.0, jnp.abs(r)))
    radius = (gap_bounded < 0) & (rest <= jnp.sqrt(ulp) * -gap_bounded)
    return signs & ~absent & small & negative & finite & radius


def unbounded_certificate(P, q, G, h, A, b, lb, ub, d, z):
    """True when the direction ``d (n,)`` from the feasible point ``z (n,)`` proves the
    objective unbounded below: along ``z + t d`` the objective decreases, and neither its
    curvature nor a row or bound stops it before ``|t d|_inf = 1 / ulp`` (4.5e15 in
    float64, 8.4e6 in float32). (That ``z`` is feasible is the caller's to certify.)

    * ``|P d| <= sqrt(ulp) |P| |d|_inf`` and ``q'd < -sqrt(ulp) |q|_inf |d|_inf``;
    * the curvature: the objective along ``t d`` is ``t q'd + t^2/2 d'Pd`` (plus a linear
      term from ``z``), least at ``t* = -q'd / d'Pd``: ``d'Pd <= ulp (-q'd) |d|_inf``, or
      ``d'Pd`` within ``64 ulp`` of its terms ``|d|'|P||d|`` (rounding: a dense ``P``'s null
      direction; a diagonal ``P``'s terms are ``d'Pd`` itself);
    * an inequality row or bound that ``d`` moves towards (``G_i d > 0``) blocks it at ``t =
      s_i / G_i d`` (``s_i`` its slack at ``z``): ``G_i d <= ulp s_i |d|_inf``, or, for a row
      active at ``z`` (``s_i`` within ``sqrt(ulp)`` of its scale, where a positive
      ``G_i d`` may be the rounding of ``d``), ``G_i d <= sqrt(ulp) |G_i| |d|_inf``;
    * equality rows: ``|A d| <= sqrt(ulp) |A_i| |d|_inf``.

    ``|P d|`` small alone passes the positive definite ``P = diag(1e6, 1e-6)`` along
    ``e_2`` (minimizer ``z_2 = 1e6`` for ``q = -e_2``), and ``G d`` small against ``|G|``
    alone passes the row ``z_1 + 1e-9 z_2 <= 1`` with ``z_1 >= -1``, which stops ``e_2`` at
    ``z_2 = 2e9``."""
    ulp = jnp.finfo(d.dtype).eps
    tol = jnp.sqrt(ulp)
    dinf = jnp.max(jnp.abs(d), initial=0.0)
    Pd = P * d if P.ndim == 1 else P @ d
    Pn = jnp.max(jnp.abs(P), initial=0.0) if P.ndim == 1 else jnp.max(
        jnp.sum(jnp.abs(P), axis=1), initial=0.0)
    ok = jnp.max(jnp.abs(Pd), initial=0.0) <= tol * Pn * dinf
    descent = -(q @ d)
    ok &= descent > tol * jnp.max(jnp.abs(q), initial=0.0) * dinf
    curvature = d @ Pd
    # (within the rounding of its own terms it is zero: a dense P's null direction)
    terms = jnp.abs(d) @ (jnp.abs(P) * jnp.abs(d) if P.ndim == 1 else jnp.abs(P) @ jnp.abs(d))
    ok &= jnp.isfinite(curvature) & (curvature <= ulp * descent * dinf + 64 * ulp * terms)

    def unblocked(toward, slack, size, scale):
        """Constraints ``a_i'z <= c_i`` with ``toward = a_i'd``, slack ``c_i - a_i'z`` at
        ``z``, ``size = |a_i|_inf`` and ``scale = max(|c_i|, |a_i|'|z|)`` (their terms)."""
        active = slack <= tol * scale
        return (toward <= ulp * slack * dinf) | (active & (toward <= tol * size * dinf))

    present = h < jnp.inf
    h0 = jnp.where(present, h, 0.0)
    Gn = jnp.max(jnp.abs(G), axis=1, initial=0.0)
    row_terms = jnp.maximum(jnp.abs(h0), jnp.abs(G) @ jnp.abs(z))
    ok &= jnp.all(jnp.where(present, unblocked(G @ d, h0 - G @ z, Gn, row_terms), True))
    An = jnp.max(jnp.abs(A), axis=1, initial=0.0)
    ok &= jnp.all(jnp.abs(A @ d) <= tol * An * dinf)
    has_ub, has_lb = ub < jnp.inf, lb > -jnp.inf
    ub0, lb0 = jnp.where(has_ub, ub, 0.0), jnp.where(has_lb, lb, 0.0)
    one = jnp.ones_like(d)
    ok &= jnp.all(jnp.where(has_ub, unblocked(d, ub0 - z, one,
                                              jnp.maximum(jnp.abs(ub0), jnp.abs(z))), True))
    ok &= jnp.all(jnp.where(has_lb, unblocked(-d, z - lb0, one,
                                              jnp.maximum(jnp.abs(lb0), jnp.abs(z))), True))
    return ok & (dinf > 0) & jnp.all(jnp.isfinite(d))
