"""Kinematic bicycle model about the rear-axle centre, discretised by explicit Euler.

Continuous time, state ``[x_m, y_m, speed_mps, yaw_rad]``, control ``[accel_mps2, steer_rad]``::

    x'   = v cos(yaw)
    y'   = v sin(yaw)
    v'   = a
    yaw' = v tan(delta) / L

with ``L`` the wheelbase [m]. The discrete model used by the planner (and by the reference
solver in ``bench/mpc.py``) is one explicit-Euler step of length ``dt_s`` [s]::

    x_{k+1} = x_k + dt * f(x_k, u_k)

so the position update uses the speed and yaw at the *start* of the step. The speed is not
clipped: a negative speed means reversing, and the model stays smooth in every variable.

The scalar-style functions (:func:`step_scalar`, :func:`step`, :func:`step_into`,
:func:`derivative_entries`, :func:`jacobians`, :func:`jacobians_into`,
:func:`contracted_hessians_into`) use only plain float maths on floats, tuples and small numpy
arrays so that ``numba.njit`` compiles them unchanged (the iLQR kernels in
``services.mpc.ilqr`` do); this module itself never imports numba.
:func:`rollout` is the vectorised numpy version for batches.

>>> import numpy as np
>>> x = step(np.array([0.0, 0.0, 10.0, 0.0]), np.array([1.0, 0.0]), 2.7, 0.1)
>>> x.tolist()
[1.0, 0.0, 10.1, 0.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.core.constants import STEP_S, WHEELBASE_M

__all__ = [
    "BicycleParams",
    "contracted_hessians_into",
    "derivative_entries",
    "jacobians",
    "jacobians_into",
    "rollout",
    "step",
    "step_into",
    "step_scalar",
]


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of the discrete kinematic bicycle.

    Attributes:
        wheelbase_m: distance between the axles ``L`` [m].
        dt_s: explicit-Euler step length [s].
    """

    wheelbase_m: float = WHEELBASE_M
    dt_s: float = STEP_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wheelbase_m) and self.wheelbase_m > 0.0):
            raise ValueError(f"wheelbase_m must be positive, got {self.wheelbase_m}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f"dt_s must be positive, got {self.dt_s}")


def step_scalar(
    x_m: float,
    y_m: float,
    speed_mps: float,
    yaw_rad: float,
    accel_mps2: float,
    steer_rad: float,
    wheelbase_m: float,
    dt_s: float,
) -> tuple[float, float, float, float]:
    """One explicit-Euler step on scalars; returns the next ``(x_m, y_m, speed_mps, yaw_rad)``."""
    return (
        x_m + dt_s * speed_mps * math.cos(yaw_rad),
        y_m + dt_s * speed_mps * math.sin(yaw_rad),
        speed_mps + dt_s * accel_mps2,
        yaw_rad + dt_s * speed_mps * math.tan(steer_rad) / wheelbase_m,
    )


def step_into(
    state: np.ndarray, control: np.ndarray, wheelbase_m: float, dt_s: float, out: np.ndarray
) -> None:
    """One explicit-Euler step written into ``out`` (shape ``(4,)``); no allocation."""
    out[0], out[1], out[2], out[3] = step_scalar(
        state[0], state[1], state[2], state[3], control[0], control[1], wheelbase_m, dt_s
    )


def step(state: np.ndarray, control: np.ndarray, wheelbase_m: float, dt_s: float) -> np.ndarray:
    """Next state ``x_{k+1} = x_k + dt_s * f(x_k, u_k)``.

    Args:
        state: ``(4,)`` ``[x_m, y_m, speed_mps, yaw_rad]``.
        control: ``(2,)`` ``[accel_mps2, steer_rad]``.
        wheelbase_m: ``L`` [m].
        dt_s: step length [s].

    Returns:
        ``(4,)`` next state (float64).
    """
    out = np.empty(4)
    step_into(state, control, wheelbase_m, dt_s, out)
    return out


def derivative_entries(
    speed_mps: float, yaw_rad: float, steer_rad: float, wheelbase_m: float, dt_s: float
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float, float]:
    """The non-trivial first and second derivatives of :func:`step`, sharing one set of trig calls.

    With ``c = cos(yaw)``, ``s = sin(yaw)``, ``t = tan(delta)``, ``sec2 = 1 + t^2 = 1 / cos(delta)^2``,
    returns the 13-tuple::

        a02 = dx'/dv   = dt c       a03 = dx'/dyaw = -dt v s
        a12 = dy'/dv   = dt s       a13 = dy'/dyaw =  dt v c
        a32 = dyaw'/dv = dt t / L
        b20 = dv'/da   = dt         b31 = dyaw'/ddelta = dt v sec2 / L
        x_vy = d2x'/dv dyaw = -dt s            x_yy = d2x'/dyaw2 = -dt v c
        y_vy = d2y'/dv dyaw =  dt c            y_yy = d2y'/dyaw2 = -dt v s
        w_vd = d2yaw'/dv ddelta = dt sec2 / L  w_dd = d2yaw'/ddelta2 = 2 dt v t sec2 / L

    Every other entry of ``A - I``, ``B`` and the second derivatives is zero.
    """
    c = math.cos(yaw_rad)
    s = math.sin(yaw_rad)
    t = math.tan(steer_rad)
    sec2 = 1.0 + t * t
    v = speed_mps
    return (
        dt_s * c,
        -dt_s * v * s,
        dt_s * s,
        dt_s * v * c,
        dt_s * t / wheelbase_m,
        dt_s,
        dt_s * v * sec2 / wheelbase_m,
        -dt_s * s,
        -dt_s * v * c,
        dt_s * c,
        -dt_s * v * s,
        dt_s * sec2 / wheelbase_m,
        2.0 * dt_s * v * t * sec2 / wheelbase_m,
    )


def jacobians_into(
    state: np.ndarray, control: np.ndarray, wheelbase_m: float, dt_s: float, A: np.ndarray, B: np.ndarray
) -> None:
    """Analytic Jacobians of :func:`step` written into ``A`` ``(4, 4)`` and ``B`` ``(4, 2)``.

    ``A = d x_{k+1} / d x_k = I + dt * df/dx`` and ``B = d x_{k+1} / d u_k = dt * df/du`` with::

        df/dx = [[0, 0, cos(yaw), -v sin(yaw)],
                 [0, 0, sin(yaw),  v cos(yaw)],
                 [0, 0, 0,         0         ],
                 [0, 0, tan(d)/L,  0         ]]
        df/du = [[0, 0], [0, 0], [1, 0], [0, v / (L cos(d)^2)]]
    """
    a02, a03, a12, a13, a32, b20, b31, _, _, _, _, _, _ = derivative_entries(
        state[2], state[3], control[1], wheelbase_m, dt_s
    )
    for i in range(4):
        for j in range(4):
            A[i, j] = 0.0
        A[i, i] = 1.0
        B[i, 0] = 0.0
        B[i, 1] = 0.0
    A[0, 2] = a02
    A[0, 3] = a03
    A[1, 2] = a12
    A[1, 3] = a13
    A[3, 2] = a32
    B[2, 0] = b20
    B[3, 1] = b31


def jacobians(
    state: np.ndarray, control: np.ndarray, wheelbase_m: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians ``(A (4, 4), B (4, 2))`` of :func:`step` at ``(state, control)``.

    See :func:`jacobians_into` for the formulas.
    """
    A = np.empty((4, 4))
    B = np.empty((4, 2))
    jacobians_into(state, control, wheelbase_m, dt_s, A, B)
    return A, B


def contracted_hessians_into(
    state: np.ndarray,
    control: np.ndarray,
    wheelbase_m: float,
    dt_s: float,
    lam: np.ndarray,
    Hxx: np.ndarray,
    Hux: np.ndarray,
    Huu: np.ndarray,
) -> None:
    """Second derivatives of :func:`step` contracted with a co-state ``lam`` ``(4,)``.

    Writes ``Hxx = sum_i lam_i d^2 x'_i / dx^2`` ``(4, 4)``, ``Hux = sum_i lam_i d^2 x'_i / du dx``
    ``(2, 4)`` and ``Huu = sum_i lam_i d^2 x'_i / du^2`` ``(2, 2)`` (the terms full DDP adds to
    iLQR's Gauss-Newton model); the entries are listed in :func:`derivative_entries`.
    """
    _, _, _, _, _, _, _, x_vy, x_yy, y_vy, y_yy, w_vd, w_dd = derivative_entries(
        state[2], state[3], control[1], wheelbase_m, dt_s
    )
    for i in range(4):
        for j in range(4):
            Hxx[i, j] = 0.0
        Hux[0, i] = 0.0
        Hux[1, i] = 0.0
    Hxx[2, 3] = lam[0] * x_vy + lam[1] * y_vy
    Hxx[3, 2] = Hxx[2, 3]
    Hxx[3, 3] = lam[0] * x_yy + lam[1] * y_yy
    Hux[1, 2] = lam[3] * w_vd
    Huu[0, 0] = 0.0
    Huu[0, 1] = 0.0
    Huu[1, 0] = 0.0
    Huu[1, 1] = lam[3] * w_dd


def rollout(x0: np.ndarray, controls: np.ndarray, wheelbase_m: float, dt_s: float) -> np.ndarray:
    """Vectorised rollout of the discrete bicycle over a control sequence.

    Args:
        x0: ``(..., 4)`` initial states.
        controls: ``(..., N, 2)`` controls; the leading axes broadcast against ``x0``'s.
        wheelbase_m: ``L`` [m].
        dt_s: step length [s].

    Returns:
        ``(..., N + 1, 4)`` states, ``[..., 0, :]`` equal to ``x0``.

    >>> rollout(np.zeros(4), np.ones((3, 2)) * [1.0, 0.0], 2.7, 0.5)[:, 2].tolist()
    [0.0, 0.5, 1.0, 1.5]
    """
    x0 = np.asarray(x0, dtype=float)
    controls = np.asarray(controls, dtype=float)
    if x0.shape[-1:] != (4,):
        raise ValueError(f"x0 must end in a state axis of 4, got shape {x0.shape}")
    if controls.ndim < 2 or controls.shape[-1] != 2:
        raise ValueError(f"controls must be (..., N, 2), got shape {controls.shape}")
    batch = np.broadcast_shapes(x0.shape[:-1], controls.shape[:-2])
    n = controls.shape[-2]
    controls = np.broadcast_to(controls, (*batch, n, 2))
    states = np.empty((*batch, n + 1, 4))
    states[..., 0, :] = x0
    tan_delta = np.tan(controls[..., 1]) / wheelbase_m
    for k in range(n):
        x, y, v, yaw = (states[..., k, i] for i in range(4))
        states[..., k + 1, 0] = x + dt_s * v * np.cos(yaw)
        states[..., k + 1, 1] = y + dt_s * v * np.sin(yaw)
        states[..., k + 1, 2] = v + dt_s * controls[..., k, 0]
        states[..., k + 1, 3] = yaw + dt_s * v * tan_delta[..., k]
    return states
