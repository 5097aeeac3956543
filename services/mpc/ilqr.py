"""Batched, box-constrained iLQR on the kinematic bicycle, compiled with numba.

For each of K goals ``g`` (states ``[x_m, y_m, speed_mps, yaw_rad]``) from an initial state
``x0`` the solver minimises, over controls ``u_0 .. u_{N-1}`` (``[accel_mps2, steer_rad]``)::

    J(u) = (x_N - g)^T Q (x_N - g) + sum_k u_k^T R u_k + w_lane sum_{k=1..N} e_k^2
    s.t.   x_{k+1} = step(x_k, u_k)          (explicit-Euler bicycle, services.core.bicycle)
           u_min <= u_k <= u_max             (element-wise box)

where ``e_k = n_k . (p_k - r_k)`` is the offset of the position ``p_k = (x_k, y_k)`` from a
*lane reference* ``(r_k, n_k)`` (a point and a unit normal per state, ``lane=`` of :func:`solve`;
the planner places them on the route, :meth:`services.mpc.planner.Planner.lane_reference`): the
running cost that keeps the path in its lane between the start and the goal. The terminal cost
alone leaves the path free, and for a goal just inside a sharp bend, which carries the bend's
heading, the cheapest way to it from a straight approach is an S that first swings to the
outside (models/README.md, "Eighteenth round"). ``w_lane = 0`` (or no ``lane``) drops the term;
it is quadratic in the state, so it adds ``2 w n n^T`` to ``V_xx`` and ``2 w e n`` to ``V_x`` at
each state in the backward pass, and mpc.pytorch takes it as a quadratic cost
(:mod:`services.mpc.reference`).

with diagonal ``Q = diag(q_diag)``, ``R = diag(r_diag)``. The goal's yaw is first unwrapped
relative to the initial yaw, ``g_yaw = x0_yaw + wrap(g_yaw - x0_yaw)``, so the yaw error is a
plain difference.

Algorithm (control-limited DDP/iLQR, Tassa, Mansard & Todorov, ICRA 2014), per problem:

1. Roll out the current controls (clipped into the box), cost ``J``.
2. Backward pass on the local quadratic model: ``Q_uu = 2R + B^T V' B``, ``Q_ux = B^T V' A``,
   ``Q_xx = A^T V' A``, ``Q_u = 2R u + B^T v'``, ``Q_x = A^T v'`` (Gauss-Newton / iLQR), plus,
   with ``second_order`` (default), the dynamics' second derivatives contracted with the
   co-state ``v'`` (full DDP, quadratic convergence near the optimum; needed for goals the
   car cannot reach exactly, where Gauss-Newton converges only linearly). Where the DDP
   ``Q_uu`` is not positive definite (a saturated steer under a large co-state) that step
   uses the Gauss-Newton ``Q_uu``; if a pass still fails, the whole pass is redone in
   Gauss-Newton form. Levenberg-Marquardt regularisation of the value Hessian:
   ``Q~_uu = Q_uu + mu B^T B``, ``Q~_ux = Q_ux + mu B^T A``. The feed-forward step solves the
   box QP ``min_du 0.5 du^T Q~_uu du + Q_u^T du  s.t.  u_min - u_k <= du <= u_max - u_k``,
   exactly for 2-D controls (interior Newton point, else the best of the four clipped edge
   minimisers: the fixed point of Tassa's projected-Newton boxQP). The feedback gain is
   ``-Q~_uu,ff^{-1} Q~_ux`` on the free controls and zero on the clamped ones.
3. Forward pass ``u_k' = clip(u_k + alpha k_k + K_k (x_k' - x_k))`` with a backtracking line
   search over ``alpha in 10^linspace(0, -3, line_search_steps)`` on the true cost, accepting
   the first strict decrease. On failure ``mu`` grows by ``mu_factor`` (from ``mu_min``), on
   success it shrinks (to 0 below ``mu_min``); the solve stops when ``mu > mu_max``.
4. Converged when the accepted step lowers the cost by less than ``tol * J`` or the model's
   predicted decrease is below ``tol * J`` (a stationary point, e.g. a warm start at the
   optimum); otherwise it stops after ``max_iter`` backward passes.

The problem is not convex (S-bends with a saturated steer have several local minima). A cold
solve (no ``u_init``) with ``multi_start`` therefore runs twice, from zero controls and from a
constant pure-pursuit guess (:func:`_pursuit_guess`), and keeps the lower cost; a warm start
(``u_init``) runs once.

The kernels are plain Python functions jitted with ``numba.njit(cache=True)`` lazily on the
first :func:`solve` (or :func:`warmup`), never at import. The bicycle's functions
(``step_scalar``, ``derivative_entries``) are jitted from :mod:`services.core.bicycle`
unchanged. A batch runs one problem per loop iteration, serially or over threads with
``numba.prange`` (``ILQRConfig.parallel``).

>>> import numpy as np
>>> sol = solve(np.array([0.0, 0.0, 5.0, 0.0]), np.array([[10.0, 0.5, 5.0, 0.0]]))
>>> bool(sol.converged[0]) and sol.states.shape == (1, 41, 4)
True
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from services.core import bicycle
from services.core.constants import STEP_S, WHEELBASE_M
from services.core.types import CONTROL_DIM, STATE_DIM, wrap_angle

__all__ = ["ILQRConfig", "ILQRSolution", "objective", "prepare_goals", "solve", "warmup"]


@dataclass(frozen=True)
class ILQRConfig:
    """Problem and solver settings.

    Attributes:
        horizon: number of control steps N (the goal is the state after N steps).
        dt_s: step length [s]; the horizon spans ``horizon * dt_s`` seconds.
        wheelbase_m: bicycle wheelbase L [m].
        q_diag: terminal state weights for ``[x, y, speed, yaw]`` in
            ``[1/m^2, 1/m^2, s^2/m^2, 1/rad^2]``.
        r_diag: per-step control weights for ``[accel, steer]`` in ``[s^4/m^2, 1/rad^2]``.
        u_min, u_max: control box ``[accel_mps2, steer_rad]``; ``u_min < u_max``.
        max_iter: most backward passes per problem and start.
        tol: convergence threshold on the relative cost decrease per iteration.
        mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt regularisation schedule
            (``mu`` is added to the value Hessian, units of ``V_xx``).
        line_search_steps: number of step sizes ``10^linspace(0, -3, n)`` tried per iteration.
        parallel: run the K problems over numba threads (``prange``) instead of serially.
            On the shared 2-core development machine threads lose to the serial loop at
            K <= 64 and are erratic under load (``bench/mpc.py`` reports both), so serial is
            the default.
        second_order: add the dynamics' second derivatives (DDP) to the Gauss-Newton model.
        multi_start: on a cold solve also start from the pure-pursuit guess; keep the better.
        w_lane_per_m2: weight of the running lane cost ``w_lane sum e_k^2`` [1/m^2] (module
            docstring); used only when :func:`solve` is given a ``lane`` reference; 0 turns it off.
    """

    horizon: int = 40
    dt_s: float = STEP_S
    wheelbase_m: float = WHEELBASE_M
    q_diag: tuple[float, float, float, float] = (10.0, 10.0, 1.0, 10.0)
    r_diag: tuple[float, float] = (0.1, 1.0)
    u_min: tuple[float, float] = (-6.0, -0.6)
    u_max: tuple[float, float] = (3.0, 0.6)
    max_iter: int = 50
    tol: float = 1e-6
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 10.0
    line_search_steps: int = 11
    parallel: bool = False
    second_order: bool = True
    multi_start: bool = True
    w_lane_per_m2: float = 0.0

    def __post_init__(self) -> None:
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon}")
        for name in ("dt_s", "wheelbase_m", "tol", "mu_min", "mu_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not (math.isfinite(self.w_lane_per_m2) and self.w_lane_per_m2 >= 0.0):
            raise ValueError(f"w_lane_per_m2 must be >= 0 and finite, got {self.w_lane_per_m2}")
        if not (math.isfinite(self.mu_init) and self.mu_init >= 0.0):
            raise ValueError(f"mu_init must be >= 0, got {self.mu_init}")
        if not (math.isfinite(self.mu_factor) and self.mu_factor > 1.0):
            raise ValueError(f"mu_factor must be > 1, got {self.mu_factor}")
        if self.max_iter < 1 or self.line_search_steps < 1:
            raise ValueError("max_iter and line_search_steps must be >= 1")
        q, r = np.asarray(self.q_diag, float), np.asarray(self.r_diag, float)
        lo, hi = np.asarray(self.u_min, float), np.asarray(self.u_max, float)
        if q.shape != (STATE_DIM,) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError(f"q_diag must be 4 non-negative numbers, got {self.q_diag}")
        if r.shape != (CONTROL_DIM,) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"r_diag must be 2 positive numbers, got {self.r_diag}")
        if lo.shape != (CONTROL_DIM,) or hi.shape != (CONTROL_DIM,) or not np.all(lo < hi):
            raise ValueError(f"need u_min < u_max element-wise, got {self.u_min}, {self.u_max}")
        if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError("control bounds must be finite")
        if hi[1] >= np.pi / 2 or lo[1] <= -np.pi / 2:
            raise ValueError("steer bounds must lie inside (-pi/2, pi/2)")


@dataclass(frozen=True)
class ILQRSolution:
    """Result of a batched solve.

    Attributes:
        states: ``(K, N + 1, 4)`` optimal state trajectories, ``states[:, 0]`` the initial states.
        controls: ``(K, N, 2)`` optimal controls ``[accel_mps2, steer_rad]``, inside the box.
        costs: ``(K,)`` objective ``J`` at the solution.
        iterations: ``(K,)`` iterations (backward passes) used, summed over the starts.
        converged: ``(K,)`` whether the tolerance was met before ``max_iter`` / ``mu_max``.
        goals: ``(K, 4)`` the goals as solved (yaw unwrapped relative to the initial yaw).
        solve_time_ms: wall time of :func:`solve` without the one-off compilation [ms].
    """

    states: np.ndarray
    controls: np.ndarray
    costs: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    goals: np.ndarray
    solve_time_ms: float


# --------------------------------------------------------------------------------------------
# Kernels. Plain Python; `_compile()` replaces these module globals by numba dispatchers, so the
# kernels see each other (and the bicycle) as compiled functions.
# --------------------------------------------------------------------------------------------

_step_scalar = bicycle.step_scalar
_derivative_entries = bicycle.derivative_entries


def _lane_offset(xs, lane, k):  # pragma: no cover - compiled
    """``e_k = n_k . (p_k - r_k)``: the lateral offset of state ``k`` from its lane reference."""
    return (xs[k, 0] - lane[k, 0]) * lane[k, 2] + (xs[k, 1] - lane[k, 1]) * lane[k, 3]


def _lane_derivatives(xs, lane, k, w_lane):  # pragma: no cover - compiled
    """The lane cost ``w e_k^2`` of state ``k``: its Hessian entries ``(xx, xy, yy) = 2 w n n^T``
    and gradient ``(x, y) = 2 w e_k n`` in the position."""
    e = _lane_offset(xs, lane, k)
    nx = lane[k, 2]
    ny = lane[k, 3]
    return (
        2.0 * w_lane * nx * nx,
        2.0 * w_lane * nx * ny,
        2.0 * w_lane * ny * ny,
        2.0 * w_lane * e * nx,
        2.0 * w_lane * e * ny,
    )


def _rollout_cost(x0, g, u, q, r, L, dt, xs, lane, w_lane):  # pragma: no cover - compiled
    n = u.shape[0]
    for i in range(4):
        xs[0, i] = x0[i]
    J = 0.0
    for k in range(n):
        xs[k + 1, 0], xs[k + 1, 1], xs[k + 1, 2], xs[k + 1, 3] = _step_scalar(
            xs[k, 0], xs[k, 1], xs[k, 2], xs[k, 3], u[k, 0], u[k, 1], L, dt
        )
        J += r[0] * u[k, 0] * u[k, 0] + r[1] * u[k, 1] * u[k, 1]
        if w_lane > 0.0:
            e = _lane_offset(xs, lane, k + 1)
            J += w_lane * e * e
    for i in range(4):
        e = xs[n, i] - g[i]
        J += q[i] * e * e
    return J


def _box_qp2(h00, h01, h11, g0, g1, lb0, ub0, lb1, ub1):  # pragma: no cover - compiled
    """Exact minimiser of ``0.5 z^T H z + g^T z`` over ``lb <= z <= ub`` for a 2x2 SPD ``H``.

    Returns ``(ok, z0, z1, free0, free1)``; ``ok`` is False when ``H`` is not positive definite.
    A coordinate is clamped when it sits on a bound with the gradient pointing outwards.
    """
    det = h00 * h11 - h01 * h01
    if h00 <= 0.0 or h11 <= 0.0 or det <= 1e-12 * h00 * h11:
        return False, 0.0, 0.0, False, False
    z0 = (-h11 * g0 + h01 * g1) / det
    z1 = (h01 * g0 - h00 * g1) / det
    if lb0 <= z0 <= ub0 and lb1 <= z1 <= ub1:
        return True, z0, z1, True, True
    best = np.inf
    for e in range(4):
        if e < 2:
            a = lb0 if e == 0 else ub0
            b = min(max(-(g1 + h01 * a) / h11, lb1), ub1)
        else:
            b = lb1 if e == 2 else ub1
            a = min(max(-(g0 + h01 * b) / h00, lb0), ub0)
        f = 0.5 * (h00 * a * a + 2.0 * h01 * a * b + h11 * b * b) + g0 * a + g1 * b
        if f < best:
            best = f
            z0 = a
            z1 = b
    gr0 = h00 * z0 + h01 * z1 + g0
    gr1 = h01 * z0 + h11 * z1 + g1
    free0 = not ((z0 <= lb0 and gr0 > 0.0) or (z0 >= ub0 and gr0 < 0.0))
    free1 = not ((z1 <= lb1 and gr1 > 0.0) or (z1 >= ub1 and gr1 < 0.0))
    return True, z0, z1, free0, free1


def _backward(
    xs, u, g, q, r, umin, umax, L, dt, second_order, mu, Kfb, kff, lane, w_lane
):  # pragma: no cover
    """Backward pass about ``(xs, u)``; fills ``Kfb (N, 2, 4)`` and ``kff (N, 2)``.

    Returns ``(ok, dV1, dV2)``: ``ok`` False when a regularised ``Q_uu`` is not positive
    definite; ``dV1 = sum k^T Q_u`` and ``dV2 = sum 0.5 k^T Q_uu k`` give the model's predicted
    cost change ``alpha dV1 + alpha^2 dV2`` for a step ``alpha``.

    The value function ``V`` (symmetric, 10 entries) and ``v = V_x`` are kept in scalars. The
    products use the sparsity of the bicycle's derivatives (``bicycle.derivative_entries``):
    ``A = I + E`` with ``E`` non-zero only at (0,2), (0,3), (1,2), (1,3), (3,2), ``B`` only at
    (2,0), (3,1), and six non-zero second derivatives (checked against ``bicycle.jacobians`` and
    finite differences in the tests). The running lane cost of state ``k`` (``k >= 1``) adds
    ``2 w n_k n_k^T`` to ``V_xx`` and ``2 w e_k n_k`` to ``V_x`` at ``k``.
    """
    n = u.shape[0]
    v00 = 2.0 * q[0]
    v11 = 2.0 * q[1]
    v22 = 2.0 * q[2]
    v33 = 2.0 * q[3]
    v01 = v02 = v03 = v12 = v13 = v23 = 0.0
    l0 = 2.0 * q[0] * (xs[n, 0] - g[0])
    l1 = 2.0 * q[1] * (xs[n, 1] - g[1])
    l2 = 2.0 * q[2] * (xs[n, 2] - g[2])
    l3 = 2.0 * q[3] * (xs[n, 3] - g[3])
    if w_lane > 0.0:
        dh00, dh01, dh11, dg0, dg1 = _lane_derivatives(xs, lane, n, w_lane)
        v00 += dh00
        v01 += dh01
        v11 += dh11
        l0 += dg0
        l1 += dg1
    dV1 = 0.0
    dV2 = 0.0
    for k in range(n - 1, -1, -1):
        a02, a03, a12, a13, a32, b20, b31, x_vy, x_yy, y_vy, y_yy, w_vd, w_dd = _derivative_entries(
            xs[k, 2], xs[k, 3], u[k, 1], L, dt
        )
        # Columns 2 and 3 of V A (columns 0 and 1 equal V's).
        c20 = v02 + a02 * v00 + a12 * v01 + a32 * v03
        c21 = v12 + a02 * v01 + a12 * v11 + a32 * v13
        c22 = v22 + a02 * v02 + a12 * v12 + a32 * v23
        c23 = v23 + a02 * v03 + a12 * v13 + a32 * v33
        c30 = v03 + a03 * v00 + a13 * v01
        c31 = v13 + a03 * v01 + a13 * v11
        c32 = v23 + a03 * v02 + a13 * v12
        c33 = v33 + a03 * v03 + a13 * v13
        # Q_xx = A^T V A (upper triangle), Q_x = A^T v.
        x00 = v00
        x01 = v01
        x02 = c20
        x03 = c30
        x11 = v11
        x12 = c21
        x13 = c31
        x22 = c22 + a02 * c20 + a12 * c21 + a32 * c23
        x23 = c32 + a02 * c30 + a12 * c31 + a32 * c33
        x33 = c33 + a03 * c30 + a13 * c31
        qx0 = l0
        qx1 = l1
        qx2 = l2 + a02 * l0 + a12 * l1 + a32 * l3
        qx3 = l3 + a03 * l0 + a13 * l1
        # Q_ux = B^T V A (rows b20 (VA)[2, :] and b31 (VA)[3, :]), Q_uu = 2R + B^T V B, Q_u.
        u00 = b20 * v02
        u01 = b20 * v12
        u02 = b20 * c22
        u03 = b20 * c32
        u10 = b31 * v03
        u11 = b31 * v13
        u12 = b31 * c23
        u13 = b31 * c33
        h00 = 2.0 * r[0] + b20 * b20 * v22
        h01 = b20 * b31 * v23
        h11 = 2.0 * r[1] + b31 * b31 * v33
        qu0 = 2.0 * r[0] * u[k, 0] + b20 * l2
        qu1 = 2.0 * r[1] * u[k, 1] + b31 * l3
        if second_order:
            # Full DDP: the dynamics' second derivatives contracted with v = V_x at k + 1
            # (bicycle.contracted_hessians_into, from the same derivative_entries).
            hxx23 = l0 * x_vy + l1 * y_vy
            x23 += hxx23
            x33 += l0 * x_yy + l1 * y_yy
            u12 += l3 * w_vd
            # Q_uu keeps its second-order part only where that stays positive definite; where
            # it does not (a saturated steer under a large co-state) the Gauss-Newton Q_uu is
            # used at this step. For a control clamped in the QP this changes neither K nor V.
            t11 = h11 + l3 * w_dd
            s00 = h00 + mu * b20 * b20
            s11 = t11 + mu * b31 * b31
            if s11 > 0.0 and s00 * s11 - h01 * h01 > 1e-12 * s00 * s11:
                h11 = t11
        # Levenberg-Marquardt on the value Hessian: B^T (V + mu I) B and B^T (V + mu I) A.
        r00 = h00 + mu * b20 * b20
        r01 = h01
        r11 = h11 + mu * b31 * b31
        ok, k0, k1, f0, f1 = _box_qp2(
            r00,
            r01,
            r11,
            qu0,
            qu1,
            umin[0] - u[k, 0],
            umax[0] - u[k, 0],
            umin[1] - u[k, 1],
            umax[1] - u[k, 1],
        )
        if not ok:
            return False, 0.0, 0.0
        w00 = u00
        w01 = u01
        w02 = u02 + mu * b20
        w03 = u03
        w10 = u10
        w11 = u11
        w12 = u12 + mu * b31 * a32
        w13 = u13 + mu * b31
        # Feedback gains on the free controls: -Q~_uu,ff^{-1} Q~_ux,f.
        if f0 and f1:
            det = r00 * r11 - r01 * r01
            i00 = r11 / det
            i01 = -r01 / det
            i11 = r00 / det
        elif f0:
            i00 = 1.0 / r00
            i01 = 0.0
            i11 = 0.0
        elif f1:
            i00 = 0.0
            i01 = 0.0
            i11 = 1.0 / r11
        else:
            i00 = i01 = i11 = 0.0
        K00 = -(i00 * w00 + i01 * w10)
        K01 = -(i00 * w01 + i01 * w11)
        K02 = -(i00 * w02 + i01 * w12)
        K03 = -(i00 * w03 + i01 * w13)
        K10 = -(i01 * w00 + i11 * w10)
        K11 = -(i01 * w01 + i11 * w11)
        K12 = -(i01 * w02 + i11 * w12)
        K13 = -(i01 * w03 + i11 * w13)
        kff[k, 0] = k0
        kff[k, 1] = k1
        Kfb[k, 0, 0] = K00
        Kfb[k, 0, 1] = K01
        Kfb[k, 0, 2] = K02
        Kfb[k, 0, 3] = K03
        Kfb[k, 1, 0] = K10
        Kfb[k, 1, 1] = K11
        Kfb[k, 1, 2] = K12
        Kfb[k, 1, 3] = K13
        hk0 = h00 * k0 + h01 * k1
        hk1 = h01 * k0 + h11 * k1
        dV1 += k0 * qu0 + k1 * qu1
        dV2 += 0.5 * (k0 * hk0 + k1 * hk1)
        # Value function with the unregularised Q (Tassa et al., eq. 11):
        # v = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k,  V = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K.
        g0 = hk0 + qu0
        g1 = hk1 + qu1
        l0 = qx0 + K00 * g0 + K10 * g1 + u00 * k0 + u10 * k1
        l1 = qx1 + K01 * g0 + K11 * g1 + u01 * k0 + u11 * k1
        l2 = qx2 + K02 * g0 + K12 * g1 + u02 * k0 + u12 * k1
        l3 = qx3 + K03 * g0 + K13 * g1 + u03 * k0 + u13 * k1
        # (Q_uu K + Q_ux) columns; V_ij = Q_xx,ij + K_:i . (Q_uu K + Q_ux)_:j + Q_ux,:i . K_:j
        m00 = h00 * K00 + h01 * K10 + u00
        m01 = h00 * K01 + h01 * K11 + u01
        m02 = h00 * K02 + h01 * K12 + u02
        m03 = h00 * K03 + h01 * K13 + u03
        m10 = h01 * K00 + h11 * K10 + u10
        m11 = h01 * K01 + h11 * K11 + u11
        m12 = h01 * K02 + h11 * K12 + u12
        m13 = h01 * K03 + h11 * K13 + u13
        v00 = x00 + K00 * m00 + K10 * m10 + u00 * K00 + u10 * K10
        v01 = x01 + 0.5 * (
            K00 * m01 + K10 * m11 + u00 * K01 + u10 * K11 + K01 * m00 + K11 * m10 + u01 * K00 + u11 * K10
        )
        v02 = x02 + 0.5 * (
            K00 * m02 + K10 * m12 + u00 * K02 + u10 * K12 + K02 * m00 + K12 * m10 + u02 * K00 + u12 * K10
        )
        v03 = x03 + 0.5 * (
            K00 * m03 + K10 * m13 + u00 * K03 + u10 * K13 + K03 * m00 + K13 * m10 + u03 * K00 + u13 * K10
        )
        v11 = x11 + K01 * m01 + K11 * m11 + u01 * K01 + u11 * K11
        v12 = x12 + 0.5 * (
            K01 * m02 + K11 * m12 + u01 * K02 + u11 * K12 + K02 * m01 + K12 * m11 + u02 * K01 + u12 * K11
        )
        v13 = x13 + 0.5 * (
            K01 * m03 + K11 * m13 + u01 * K03 + u11 * K13 + K03 * m01 + K13 * m11 + u03 * K01 + u13 * K11
        )
        v22 = x22 + K02 * m02 + K12 * m12 + u02 * K02 + u12 * K12
        v23 = x23 + 0.5 * (
            K02 * m03 + K12 * m13 + u02 * K03 + u12 * K13 + K03 * m02 + K13 * m12 + u03 * K02 + u13 * K12
        )
        v33 = x33 + K03 * m03 + K13 * m13 + u03 * K03 + u13 * K13
        if w_lane > 0.0 and k >= 1:
            dh00, dh01, dh11, dg0, dg1 = _lane_derivatives(xs, lane, k, w_lane)
            v00 += dh00
            v01 += dh01
            v11 += dh11
            l0 += dg0
            l1 += dg1
    return True, dV1, dV2


def _forward(
    x0, g, xs, u, Kfb, kff, alpha, q, r, umin, umax, L, dt, xs_new, us_new, lane, w_lane
):  # pragma: no cover
    """Closed-loop forward pass with step ``alpha``; returns the true cost of the new rollout."""
    n = u.shape[0]
    for i in range(4):
        xs_new[0, i] = x0[i]
    J = 0.0
    for k in range(n):
        for a in range(2):
            du = alpha * kff[k, a]
            for i in range(4):
                du += Kfb[k, a, i] * (xs_new[k, i] - xs[k, i])
            val = u[k, a] + du
            val = min(max(val, umin[a]), umax[a])
            us_new[k, a] = val
        xs_new[k + 1, 0], xs_new[k + 1, 1], xs_new[k + 1, 2], xs_new[k + 1, 3] = _step_scalar(
            xs_new[k, 0], xs_new[k, 1], xs_new[k, 2], xs_new[k, 3], us_new[k, 0], us_new[k, 1], L, dt
        )
        J += r[0] * us_new[k, 0] * us_new[k, 0] + r[1] * us_new[k, 1] * us_new[k, 1]
        if w_lane > 0.0:
            e = _lane_offset(xs_new, lane, k + 1)
            J += w_lane * e * e
    for i in range(4):
        e = xs_new[n, i] - g[i]
        J += q[i] * e * e
    return J


# Float solver parameters travel in one array, in this order.
_L, _DT, _TOL, _MU0, _MU_MIN, _MU_MAX, _MU_FACTOR, _W_LANE = range(8)


def _solve_one(x0, g, u, xs, q, r, umin, umax, prm, max_iter, second_order, alphas, lane):  # pragma: no cover
    """Solve one problem in place (``u`` is the initial guess on entry, the solution on exit).

    Returns ``(cost, iterations, converged)``.
    """
    n = u.shape[0]
    L = prm[_L]
    dt = prm[_DT]
    tol = prm[_TOL]
    w_lane = prm[_W_LANE]
    Kfb = np.empty((n, 2, 4))
    kff = np.empty((n, 2))
    xs_new = np.empty((n + 1, 4))
    us_new = np.empty((n, 2))
    for k in range(n):
        for a in range(2):
            u[k, a] = min(max(u[k, a], umin[a]), umax[a])
    J = _rollout_cost(x0, g, u, q, r, L, dt, xs, lane, w_lane)
    mu = prm[_MU0]
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        ok, dV1, dV2 = _backward(xs, u, g, q, r, umin, umax, L, dt, second_order, mu, Kfb, kff, lane, w_lane)
        if not ok and second_order:
            # The full-DDP Q_uu is indefinite here (large co-states far from the optimum): take a
            # Gauss-Newton (iLQR) step instead, whose Q_uu >= 2R is always positive definite.
            ok, dV1, dV2 = _backward(xs, u, g, q, r, umin, umax, L, dt, False, mu, Kfb, kff, lane, w_lane)
        if not ok:
            mu = max(mu * prm[_MU_FACTOR], prm[_MU_MIN])
            if mu > prm[_MU_MAX]:
                break
            continue
        if -(dV1 + dV2) <= tol * J:
            converged = True
            break
        accepted = False
        J_new = J
        for alpha in alphas:
            J_new = _forward(
                x0, g, xs, u, Kfb, kff, alpha, q, r, umin, umax, L, dt, xs_new, us_new, lane, w_lane
            )
            if J_new < J:
                accepted = True
                break
        if accepted:
            dJ = J - J_new
            xs[:, :] = xs_new
            u[:, :] = us_new
            J_old = J
            J = J_new
            mu = mu / prm[_MU_FACTOR]
            if mu < prm[_MU_MIN]:
                mu = 0.0
            if dJ <= tol * J_old:
                converged = True
                break
        else:
            mu = max(mu * prm[_MU_FACTOR], prm[_MU_MIN])
            if mu > prm[_MU_MAX]:
                break
    return J, it, converged


def _pursuit_guess(x0, g, umin, umax, L, dt, u):  # pragma: no cover
    """Constant-control guess: the acceleration that covers the straight-line distance to the
    goal in the horizon, ``a = 2 (D - v0 T) / T^2``, and the steer of the circular arc through
    the goal tangent to the initial heading (pure pursuit), ``delta = atan(2 L y_l / D^2)``
    with ``y_l`` the goal's lateral offset in the initial vehicle frame; both clipped."""
    n = u.shape[0]
    t_h = n * dt
    c = math.cos(x0[3])
    s = math.sin(x0[3])
    dx = g[0] - x0[0]
    dy = g[1] - x0[1]
    y_l = -s * dx + c * dy
    d2 = dx * dx + dy * dy
    accel = 2.0 * (math.sqrt(d2) - x0[2] * t_h) / (t_h * t_h)
    steer = math.atan(2.0 * L * y_l / d2) if d2 > 1e-12 else 0.0
    accel = min(max(accel, umin[0]), umax[0])
    steer = min(max(steer, umin[1]), umax[1])
    for k in range(n):
        u[k, 0] = accel
        u[k, 1] = steer


def _solve_problem(
    x0, g, u, xs, q, r, umin, umax, prm, max_iter, second_order, multi_start, alphas, lane
):  # pragma: no cover
    """Solve from ``u``; with ``multi_start`` also from :func:`_pursuit_guess`, keeping the lower cost."""
    J, it, conv = _solve_one(x0, g, u, xs, q, r, umin, umax, prm, max_iter, second_order, alphas, lane)
    if multi_start:
        u2 = np.empty_like(u)
        xs2 = np.empty_like(xs)
        _pursuit_guess(x0, g, umin, umax, prm[_L], prm[_DT], u2)
        J2, it2, conv2 = _solve_one(
            x0, g, u2, xs2, q, r, umin, umax, prm, max_iter, second_order, alphas, lane
        )
        it += it2
        if J2 < J:
            J = J2
            conv = conv2
            u[:, :] = u2
            xs[:, :] = xs2
    return J, it, conv


def _solve_batch_serial(
    x0s,
    goals,
    us,
    xs,
    costs,
    iters,
    conv,
    q,
    r,
    umin,
    umax,
    prm,
    max_iter,
    second_order,
    multi_start,
    alphas,
    lanes,
):  # pragma: no cover
    for b in range(goals.shape[0]):
        costs[b], iters[b], conv[b] = _solve_problem(
            x0s[b],
            goals[b],
            us[b],
            xs[b],
            q,
            r,
            umin,
            umax,
            prm,
            max_iter,
            second_order,
            multi_start,
            alphas,
            lanes[b],
        )


def _solve_batch_parallel(
    x0s,
    goals,
    us,
    xs,
    costs,
    iters,
    conv,
    q,
    r,
    umin,
    umax,
    prm,
    max_iter,
    second_order,
    multi_start,
    alphas,
    lanes,
):  # pragma: no cover
    for b in _prange(goals.shape[0]):
        costs[b], iters[b], conv[b] = _solve_problem(
            x0s[b],
            goals[b],
            us[b],
            xs[b],
            q,
            r,
            umin,
            umax,
            prm,
            max_iter,
            second_order,
            multi_start,
            alphas,
            lanes[b],
        )


_prange = range
_COMPILE_LOCK = threading.Lock()
_COMPILED = False


def _compile() -> None:
    """Jit the kernels (numba, ``cache=True``) once, on first use."""
    global _COMPILED
    if _COMPILED:
        return
    with _COMPILE_LOCK:
        if _COMPILED:
            return
        import numba

        mod = globals()
        mod["_prange"] = numba.prange
        inline = dict(cache=True, inline="always")
        mod["_step_scalar"] = numba.njit(**inline)(bicycle.step_scalar)
        mod["_derivative_entries"] = numba.njit(**inline)(bicycle.derivative_entries)
        mod["_lane_offset"] = numba.njit(**inline)(_lane_offset)
        mod["_lane_derivatives"] = numba.njit(**inline)(_lane_derivatives)
        for name in (
            "_rollout_cost",
            "_box_qp2",
            "_backward",
            "_forward",
            "_solve_one",
            "_pursuit_guess",
            "_solve_problem",
            "_solve_batch_serial",
        ):
            mod[name] = numba.njit(cache=True, error_model="numpy")(mod[name])
        mod["_solve_batch_parallel"] = numba.njit(cache=True, error_model="numpy", parallel=True)(
            _solve_batch_parallel
        )
        _COMPILED = True


def prepare_goals(x0: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Goals with yaw unwrapped relative to the initial yaw: ``x0_yaw + wrap(g_yaw - x0_yaw)``.

    Args:
        x0: ``(4,)`` or ``(K, 4)`` initial states.
        goals: ``(K, 4)`` goal states.
    """
    g = np.array(goals, dtype=float, copy=True)
    yaw0 = np.broadcast_to(np.asarray(x0, dtype=float)[..., 3], g.shape[:1])
    g[:, 3] = yaw0 + wrap_angle(g[:, 3] - yaw0)
    return g


def objective(
    x0: np.ndarray,
    goals: np.ndarray,
    controls: np.ndarray,
    config: ILQRConfig | None = None,
    lane: np.ndarray | None = None,
) -> np.ndarray:
    """The objective ``J`` of control sequences on the true dynamics (numpy rollout).

    Args:
        x0: ``(4,)`` or ``(K, 4)`` initial states.
        goals: ``(K, 4)`` goal states (yaw unwrapped as in :func:`solve`).
        controls: ``(K, N, 2)`` controls; they are evaluated as given (not clipped).
        config: weights, ``dt_s`` and ``wheelbase_m``.
        lane: the lane reference of :func:`solve` (its running cost is added when given and
            ``config.w_lane_per_m2 > 0``).

    Returns:
        ``(K,)`` costs.
    """
    cfg = config or ILQRConfig()
    controls = np.asarray(controls, dtype=float)
    if controls.ndim != 3:
        raise ValueError(f"controls must be (K, N, 2), got {controls.shape}")
    x0, goals, controls = _validate(x0, goals, controls, cfg, horizon=controls.shape[1])
    g = prepare_goals(x0, goals)
    states = bicycle.rollout(x0, controls, cfg.wheelbase_m, cfg.dt_s)
    err = states[:, -1] - g
    q = np.asarray(cfg.q_diag)
    r = np.asarray(cfg.r_diag)
    cost = np.einsum("ki,i,ki->k", err, q, err) + np.einsum("kni,i,kni->k", controls, r, controls)
    lane = _validate_lane(lane, goals.shape[0], controls.shape[1])
    if lane is not None and cfg.w_lane_per_m2 > 0.0:
        e = np.einsum("kni,kni->kn", states[:, 1:, :2] - lane[:, 1:, :2], lane[:, 1:, 2:])
        cost = cost + cfg.w_lane_per_m2 * np.sum(e * e, axis=1)
    return cost


def _validate_lane(lane: np.ndarray | None, k: int, n: int) -> np.ndarray | None:
    """``lane`` as a ``(K, N + 1, 4)`` float array ``[r_x, r_y, n_x, n_y]`` (``ValueError`` otherwise)."""
    if lane is None:
        return None
    lane = np.asarray(lane, dtype=float)
    if lane.shape != (k, n + 1, 4):
        raise ValueError(f"lane must have shape (K={k}, N+1={n + 1}, 4), got {lane.shape}")
    if not np.all(np.isfinite(lane)):
        raise ValueError("lane must be finite")
    return lane


def _validate(
    x0: np.ndarray, goals: np.ndarray, u_init: np.ndarray | None, cfg: ILQRConfig, horizon: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    goals = np.asarray(goals, dtype=float)
    if goals.ndim != 2 or goals.shape[1] != STATE_DIM or goals.shape[0] < 1:
        raise ValueError(f"goals must have shape (K>=1, 4), got {goals.shape}")
    k = goals.shape[0]
    x0 = np.asarray(x0, dtype=float)
    if x0.shape == (STATE_DIM,):
        x0 = np.broadcast_to(x0, (k, STATE_DIM))
    elif x0.shape != (k, STATE_DIM):
        raise ValueError(f"x0 must have shape (4,) or (K={k}, 4), got {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 must be finite")
    if not np.all(np.isfinite(goals)):
        raise ValueError("goals must be finite")
    n = cfg.horizon if horizon is None else horizon
    if u_init is not None:
        u_init = np.asarray(u_init, dtype=float)
        if u_init.shape == (n, CONTROL_DIM):
            u_init = np.broadcast_to(u_init, (k, n, CONTROL_DIM))
        elif u_init.shape != (k, n, CONTROL_DIM):
            raise ValueError(f"u_init must have shape (N={n}, 2) or (K={k}, N, 2), got {u_init.shape}")
        if not np.all(np.isfinite(u_init)):
            raise ValueError("u_init must be finite")
    return x0, goals, u_init


def solve(
    x0: np.ndarray,
    goals: np.ndarray,
    config: ILQRConfig | None = None,
    u_init: np.ndarray | None = None,
    lane: np.ndarray | None = None,
) -> ILQRSolution:
    """Solve K goal-reaching problems with box-constrained iLQR.

    Args:
        x0: ``(4,)`` initial state shared by all problems, or ``(K, 4)`` one per problem,
            ``[x_m, y_m, speed_mps, yaw_rad]``.
        goals: ``(K, 4)`` goal states ``[x_m, y_m, speed_mps, yaw_rad]`` for ``x_N``.
        config: problem and solver settings (default :class:`ILQRConfig`).
        u_init: initial controls ``(N, 2)`` (shared) or ``(K, N, 2)``; clipped into the box.
            Default zeros (a cold start).
        lane: ``(K, N + 1, 4)`` lane reference ``[r_x_m, r_y_m, n_x, n_y]`` per state (a point
            and a unit normal; row 0 is not used) for the running lane cost, weighted by
            ``config.w_lane_per_m2``; None (or a zero weight): no running cost.

    Returns:
        :class:`ILQRSolution`.

    Raises:
        ValueError: on wrong shapes or non-finite inputs.
    """
    cfg = config or ILQRConfig()
    _compile()
    t0 = time.perf_counter()
    x0, goals, u_init = _validate(x0, goals, u_init, cfg)
    k, n = goals.shape[0], cfg.horizon
    g = prepare_goals(x0, goals)
    x0s = np.ascontiguousarray(x0, dtype=float)
    lane = _validate_lane(lane, k, n)
    w_lane = float(cfg.w_lane_per_m2) if lane is not None else 0.0
    lanes = np.ascontiguousarray(lane) if lane is not None else np.zeros((k, 1, 4))
    us = np.zeros((k, n, CONTROL_DIM)) if u_init is None else np.array(u_init, dtype=float, order="C")
    xs = np.empty((k, n + 1, STATE_DIM))
    costs = np.empty(k)
    iters = np.empty(k, dtype=np.int64)
    conv = np.empty(k, dtype=np.bool_)
    alphas = 10.0 ** np.linspace(0.0, -3.0, cfg.line_search_steps)
    kernel = _solve_batch_parallel if cfg.parallel else _solve_batch_serial
    prm = np.array(
        [cfg.wheelbase_m, cfg.dt_s, cfg.tol, cfg.mu_init, cfg.mu_min, cfg.mu_max, cfg.mu_factor, w_lane],
        dtype=float,
    )
    kernel(
        x0s,
        g,
        us,
        xs,
        costs,
        iters,
        conv,
        np.asarray(cfg.q_diag, dtype=float),
        np.asarray(cfg.r_diag, dtype=float),
        np.asarray(cfg.u_min, dtype=float),
        np.asarray(cfg.u_max, dtype=float),
        prm,
        int(cfg.max_iter),
        bool(cfg.second_order),
        bool(cfg.multi_start and u_init is None),
        alphas,
        lanes,
    )
    elapsed_ms = (time.perf_counter() - t0) * 1e3
    return ILQRSolution(
        states=xs,
        controls=us,
        costs=costs,
        iterations=iters,
        converged=conv,
        goals=g,
        solve_time_ms=elapsed_ms,
    )


def warmup(config: ILQRConfig | None = None) -> None:
    """Compile (or load from numba's on-disk cache) the kernels ``config`` uses; one tiny solve."""
    solve(np.array([0.0, 0.0, 1.0, 0.0]), np.array([[2.0, 0.0, 1.0, 0.0]]), config)
