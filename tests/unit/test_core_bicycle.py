"""Kinematic bicycle: analytic Jacobians, closed-form motion, vectorised rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.bicycle import BicycleParams, contracted_hessians_into, jacobians, rollout, step

L = 2.7


def _central_fd(fun, z: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        cols.append((fun(z + dz) - fun(z - dz)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_match_central_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    state = np.array([rng.normal(0, 20), rng.normal(0, 20), rng.uniform(-2, 15), rng.uniform(-np.pi, np.pi)])
    control = np.array([rng.uniform(-6, 3), rng.uniform(-0.6, 0.6)])
    dt = 0.05
    A, B = jacobians(state, control, L, dt)
    A_fd = _central_fd(lambda s: step(s, control, L, dt), state)
    B_fd = _central_fd(lambda u: step(state, u, L, dt), control)
    assert A.shape == (4, 4) and B.shape == (4, 2)
    np.testing.assert_allclose(A, A_fd, atol=1e-8)
    np.testing.assert_allclose(B, B_fd, atol=1e-8)


@pytest.mark.parametrize("seed", range(3))
def test_contracted_hessians_match_differences_of_jacobians(seed: int) -> None:
    """sum_i lam_i d2 x'_i / dz2 equals the derivative of lam^T [A B] in z = (x, u)."""
    rng = np.random.default_rng(10 + seed)
    state = np.array([rng.normal(), rng.normal(), rng.uniform(-2, 15), rng.uniform(-np.pi, np.pi)])
    control = np.array([rng.uniform(-6, 3), rng.uniform(-0.6, 0.6)])
    lam = rng.normal(size=4)
    dt = 0.05
    Hxx, Hux, Huu = np.empty((4, 4)), np.empty((2, 4)), np.empty((2, 2))
    contracted_hessians_into(state, control, L, dt, lam, Hxx, Hux, Huu)

    def grad_lam(z: np.ndarray) -> np.ndarray:
        A, B = jacobians(z[:4], z[4:], L, dt)
        return np.concatenate([lam @ A, lam @ B])

    H_fd = _central_fd(grad_lam, np.concatenate([state, control]))
    np.testing.assert_allclose(Hxx, H_fd[:4, :4], atol=1e-7)
    np.testing.assert_allclose(Hux, H_fd[4:, :4], atol=1e-7)
    np.testing.assert_allclose(Huu, H_fd[4:, 4:], atol=1e-7)


def test_jacobian_sparsity_used_by_the_ilqr_kernel() -> None:
    """The iLQR backward pass relies on A - I and B being non-zero only at these entries."""
    rng = np.random.default_rng(5)
    mask_a = np.zeros((4, 4), bool)
    mask_a[[0, 0, 1, 1, 3], [2, 3, 2, 3, 2]] = True
    mask_b = np.zeros((4, 2), bool)
    mask_b[[2, 3], [0, 1]] = True
    for _ in range(10):
        state = np.concatenate([rng.normal(size=2) * 50, [rng.uniform(-5, 20)], [rng.uniform(-4, 4)]])
        A, B = jacobians(state, np.array([rng.uniform(-6, 3), rng.uniform(-0.6, 0.6)]), L, 0.05)
        assert np.all((A - np.eye(4))[~mask_a] == 0.0) and np.all(B[~mask_b] == 0.0)


def test_step_known_values() -> None:
    nxt = step(np.array([1.0, 2.0, 4.0, np.pi / 2]), np.array([2.0, 0.0]), L, 0.5)
    np.testing.assert_allclose(nxt, [1.0, 4.0, 5.0, np.pi / 2], atol=1e-12)


def test_straight_line_constant_accel_converges_to_closed_form() -> None:
    """Zero steer, constant accel: x(T) = v0 T + a T^2 / 2; Euler error is O(dt)."""
    v0, a, yaw, T = 5.0, 1.5, 0.3, 2.0
    errors = []
    for n in (50, 500, 5000):
        states = rollout(np.array([0.0, 0.0, v0, yaw]), np.tile([a, 0.0], (n, 1)), L, T / n)
        dist = v0 * T + 0.5 * a * T**2
        end = states[-1]
        np.testing.assert_allclose(end[2], v0 + a * T, atol=1e-9)
        assert end[3] == pytest.approx(yaw)
        # Motion stays on the heading line.
        assert abs(-math.sin(yaw) * end[0] + math.cos(yaw) * end[1]) < 1e-9
        errors.append(abs(math.hypot(end[0], end[1]) - dist))
    assert errors[2] < 1e-3
    assert errors[0] / errors[2] == pytest.approx(100.0, rel=0.05)  # first order in dt


def test_constant_steer_converges_to_circle() -> None:
    """Constant speed and steer: a circle of radius L / tan(delta) at yaw rate v tan(delta) / L."""
    v, delta, T = 8.0, 0.2, 3.0
    radius = L / math.tan(delta)
    omega = v / radius
    x_exact = np.array([radius * math.sin(omega * T), radius * (1 - math.cos(omega * T)), v, omega * T])
    errors = []
    for n in (100, 1000, 10000):
        end = rollout(np.array([0.0, 0.0, v, 0.0]), np.tile([0.0, delta], (n, 1)), L, T / n)[-1]
        assert end[3] == pytest.approx(omega * T, rel=1e-12)  # yaw is exact for constant speed
        errors.append(np.linalg.norm(end[:2] - x_exact[:2]))
    assert errors[2] < 2e-3
    assert errors[0] > 5 * errors[1] > 25 * errors[2]


def test_rollout_equals_repeated_step_batched() -> None:
    rng = np.random.default_rng(3)
    x0 = np.column_stack([rng.normal(size=(3, 2)) * 10, rng.uniform(0, 12, 3), rng.uniform(-np.pi, np.pi, 3)])
    controls = np.column_stack([rng.uniform(-6, 3, 3 * 7), rng.uniform(-0.6, 0.6, 3 * 7)]).reshape(3, 7, 2)
    states = rollout(x0, controls, L, 0.05)
    assert states.shape == (3, 8, 4)
    for b in range(3):
        x = x0[b]
        np.testing.assert_array_equal(states[b, 0], x)
        for k in range(7):
            x = step(x, controls[b, k], L, 0.05)
            np.testing.assert_allclose(states[b, k + 1], x, rtol=0, atol=1e-12)


def test_rollout_broadcasts_one_state_over_many_sequences() -> None:
    controls = np.zeros((5, 4, 2))
    controls[:, :, 0] = np.arange(5)[:, None]
    states = rollout(np.array([0.0, 0.0, 1.0, 0.0]), controls, L, 0.1)
    assert states.shape == (5, 5, 4)
    np.testing.assert_allclose(states[:, -1, 2], 1.0 + 0.4 * np.arange(5))


def test_rollout_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError):
        rollout(np.zeros(3), np.zeros((4, 2)), L, 0.1)
    with pytest.raises(ValueError):
        rollout(np.zeros(4), np.zeros((4, 3)), L, 0.1)


def test_params_validate() -> None:
    assert BicycleParams().wheelbase_m == 2.7 and BicycleParams().dt_s == 0.05
    with pytest.raises(ValueError):
        BicycleParams(wheelbase_m=0.0)
    with pytest.raises(ValueError):
        BicycleParams(dt_s=float("nan"))
