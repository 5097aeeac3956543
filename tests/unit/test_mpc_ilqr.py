"""Box-constrained iLQR: agreement with an independent solver, bounds, optimality, warm starts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from services.mpc import ilqr
from services.mpc.ilqr import ILQRConfig, objective, solve


def _torch_objective(x0: np.ndarray, goal: np.ndarray, cfg: ILQRConfig, lane: np.ndarray | None = None):
    """Single-shooting objective J(u) and its gradient by torch autograd (independent of iLQR);
    ``lane (N + 1, 4)`` adds the running lane cost ``w sum_k (n_k . (p_k - r_k))^2``."""
    L, dt = cfg.wheelbase_m, cfg.dt_s
    q = torch.tensor(cfg.q_diag, dtype=torch.float64)
    r = torch.tensor(cfg.r_diag, dtype=torch.float64)
    g = torch.tensor(ilqr.prepare_goals(x0, goal[None])[0], dtype=torch.float64)
    ref = None if lane is None else torch.tensor(lane, dtype=torch.float64)

    def fun(flat: np.ndarray) -> tuple[float, np.ndarray]:
        u = torch.tensor(flat.reshape(cfg.horizon, 2), dtype=torch.float64, requires_grad=True)
        x, y, v, yaw = (torch.tensor(float(c), dtype=torch.float64) for c in x0)
        J = torch.zeros((), dtype=torch.float64)
        for k in range(cfg.horizon):
            x, y, v, yaw = (
                x + dt * v * torch.cos(yaw),
                y + dt * v * torch.sin(yaw),
                v + dt * u[k, 0],
                yaw + dt * v * torch.tan(u[k, 1]) / L,
            )
            if ref is not None:
                e = (x - ref[k + 1, 0]) * ref[k + 1, 2] + (y - ref[k + 1, 1]) * ref[k + 1, 3]
                J = J + cfg.w_lane_per_m2 * e * e
        err = torch.stack([x, y, v, yaw]) - g
        J = J + (q * err * err).sum() + (r * u * u).sum()
        (grad,) = torch.autograd.grad(J, u)
        return float(J.detach()), grad.numpy().ravel().copy()

    return fun


def _lbfgsb(
    x0: np.ndarray, goal: np.ndarray, cfg: ILQRConfig, lane: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    fun = _torch_objective(x0, goal, cfg, lane)
    bounds = [(cfg.u_min[0], cfg.u_max[0]), (cfg.u_min[1], cfg.u_max[1])] * cfg.horizon
    res = minimize(
        fun,
        np.zeros(2 * cfg.horizon),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": 20000, "maxfun": 40000, "ftol": 1e-15, "gtol": 1e-11},
    )
    return float(res.fun), res.x.reshape(cfg.horizon, 2)


X0 = np.array([3.0, -2.0, 6.0, 0.4])


def _goals_ahead(x0: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Goals given in the initial vehicle frame ``[forward_m, left_m, speed_mps, dyaw_rad]``."""
    c, s = np.cos(x0[3]), np.sin(x0[3])
    out = np.empty_like(local)
    out[:, 0] = x0[0] + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = x0[1] + s * local[:, 0] + c * local[:, 1]
    out[:, 2] = local[:, 2]
    out[:, 3] = x0[3] + local[:, 3]
    return out


def test_agrees_with_lbfgsb_on_small_problems() -> None:
    cfg = ILQRConfig(horizon=15)
    goals = _goals_ahead(
        X0,
        np.array(
            [
                [5.0, 0.4, 6.5, 0.1],  # gentle, bounds inactive
                [4.0, -0.8, 4.0, -0.2],  # braking and turning right
                [9.0, 0.0, 8.0, 0.0],  # far: acceleration saturates at u_max
            ]
        ),
    )
    sol = solve(X0, goals, cfg)
    assert sol.converged.all()
    for i, goal in enumerate(goals):
        ref_cost, ref_u = _lbfgsb(X0, goal, cfg)
        assert sol.costs[i] <= ref_cost * (1 + 1e-3)
        assert sol.costs[i] == pytest.approx(ref_cost, rel=1e-5)
        np.testing.assert_allclose(sol.controls[i], ref_u, atol=2e-3)
    # the third problem really exercises the box
    assert np.isclose(sol.controls[2, :, 0], cfg.u_max[0]).sum() >= 5


def _arc_lane(x0: np.ndarray, radius_m: float, k: int, n: int, speed_mps: float, dt: float) -> np.ndarray:
    """A lane reference ``(k, n + 1, 4)`` on a left arc of ``radius_m`` tangent to the start pose,
    one point per state at constant speed, with the arc's unit normals (to the left)."""
    t = np.arange(n + 1) * dt
    phi = speed_mps * t / radius_m
    c, s = np.cos(x0[3]), np.sin(x0[3])
    local_x, local_y = radius_m * np.sin(phi), radius_m * (1.0 - np.cos(phi))
    px = x0[0] + c * local_x - s * local_y
    py = x0[1] + s * local_x + c * local_y
    heading = x0[3] + phi
    lane = np.stack([px, py, -np.sin(heading), np.cos(heading)], axis=-1)
    return np.broadcast_to(lane, (k, n + 1, 4)).copy()


def test_the_lane_cost_agrees_with_lbfgsb_and_with_the_objective() -> None:
    """With a running lane cost the solution is still the constrained optimum (an independent
    single-shooting L-BFGS-B on the torch objective) and ``objective(..., lane)`` is its cost."""
    cfg = ILQRConfig(horizon=15, w_lane_per_m2=2.0)
    goals = _goals_ahead(X0, np.array([[5.0, 0.9, 6.5, 0.35], [4.0, -0.6, 4.0, -0.2]]))
    lane = _arc_lane(X0, 12.0, len(goals), cfg.horizon, 6.0, cfg.dt_s)
    sol = solve(X0, goals, cfg, lane=lane)
    assert sol.converged.all()
    np.testing.assert_allclose(sol.costs, objective(X0, goals, sol.controls, cfg, lane), rtol=1e-12)
    for i, goal in enumerate(goals):
        ref_cost, ref_u = _lbfgsb(X0, goal, cfg, lane[i])
        assert sol.costs[i] <= ref_cost * (1 + 1e-3)
        assert sol.costs[i] == pytest.approx(ref_cost, rel=1e-5)
        np.testing.assert_allclose(sol.controls[i], ref_u, atol=2e-3)
    # the term is really there: without it the same controls cost less, and the optimum differs
    plain = ILQRConfig(horizon=15)
    assert np.all(objective(X0, goals, sol.controls, plain) < sol.costs)
    assert not np.allclose(solve(X0, goals, plain).controls, sol.controls, atol=1e-3)


@pytest.mark.parametrize(
    ("x_start_m", "into_bend_m", "speed_mps"),
    [
        (4.0, 2.0, 8.0),  # a goal just inside the bend, 10 m ahead: an S out to the right first
        (0.0, 6.0, 7.0),  # a goal deep in the bend, 18 m ahead: the chord cuts the corner
    ],
)
def test_the_lane_cost_keeps_a_bend_in_its_lane(
    x_start_m: float, into_bend_m: float, speed_mps: float
) -> None:
    """What the lane cost is for: from a straight approach to a sharp left bend (R = 8 m), a goal
    on the route with the route's heading. The terminal cost alone leaves the path free between:
    it swings out of the lane line or cuts the corner by metres; with the lane cost along the
    route (the planner's schedule: constant acceleration to the goal's arc length) it stays near."""
    from services.core.spline import CubicSplinePath

    straight = np.column_stack([np.arange(-10.0, 12.0, 1.0), np.zeros(22)])
    phi = np.linspace(0.0, np.pi / 2, 14)[1:]
    bend = np.column_stack([12.0 + 8.0 * np.sin(phi), 8.0 * (1.0 - np.cos(phi))])
    path = CubicSplinePath(np.vstack([straight, bend]))
    x0 = np.array([x_start_m, 0.0, speed_mps, 0.0])
    s0 = float(path.to_frenet(x0[:2])[0])
    s_goal = float(path.to_frenet(np.array([12.0, 0.0]))[0]) + into_bend_m
    goal_xy = path.position(s_goal)
    goals = np.array([[goal_xy[0], goal_xy[1], 5.0, float(path.heading(s_goal))]])
    cfg = ILQRConfig(w_lane_per_m2=0.5)
    horizon_s = cfg.horizon * cfg.dt_s
    t = np.arange(cfg.horizon + 1) * cfg.dt_s
    accel = 2.0 * (s_goal - s0 - speed_mps * horizon_s) / horizon_s**2
    s_ref = s0 + speed_mps * t + 0.5 * accel * t * t
    tangent = path.tangent(s_ref)
    lane = np.concatenate([path.position(s_ref), np.stack([-tangent[:, 1], tangent[:, 0]], -1)], -1)[None]
    _, d_plain = path.to_frenet(solve(x0, goals, ILQRConfig()).states[0, :, :2])
    _, d_lane = path.to_frenet(solve(x0, goals, cfg, lane=lane).states[0, :, :2])
    assert np.abs(d_plain).max() > 1.0
    assert np.abs(d_lane).max() < min(0.5, 0.5 * np.abs(d_plain).max())


def test_lane_reference_shapes_are_checked() -> None:
    goals = _goals_ahead(X0, np.array([[5.0, 0.0, 6.0, 0.0]]))
    cfg = ILQRConfig(horizon=10, w_lane_per_m2=1.0)
    with pytest.raises(ValueError, match="lane must have shape"):
        solve(X0, goals, cfg, lane=np.zeros((1, 10, 4)))
    bad = np.zeros((1, 11, 4))
    bad[0, 3, 0] = np.nan
    with pytest.raises(ValueError, match="lane must be finite"):
        solve(X0, goals, cfg, lane=bad)
    with pytest.raises(ValueError, match="w_lane_per_m2"):
        ILQRConfig(w_lane_per_m2=-1.0)


def test_controls_respect_the_box_exactly() -> None:
    rng = np.random.default_rng(7)
    cfg = ILQRConfig(horizon=20)
    k = 24
    x0 = np.array([0.0, 0.0, 10.0, 0.0])
    goals = np.column_stack(
        [rng.uniform(-5, 40, k), rng.uniform(-15, 15, k), rng.uniform(-5, 25, k), rng.uniform(-3, 3, k)]
    )
    sol = solve(x0, goals, cfg)
    lo, hi = np.array(cfg.u_min), np.array(cfg.u_max)
    assert np.all(sol.controls >= lo) and np.all(sol.controls <= hi)
    assert np.any(sol.controls == lo) and np.any(sol.controls == hi)  # bounds are active, not violated
    # reported states are the rollout of the reported controls, and costs match the objective
    np.testing.assert_allclose(sol.states[:, 0], np.broadcast_to(x0, (k, 4)))
    np.testing.assert_allclose(sol.costs, objective(x0, goals, sol.controls, cfg), rtol=1e-12)


def test_unconstrained_solution_is_stationary() -> None:
    cfg = ILQRConfig(horizon=12, u_min=(-50.0, -1.2), u_max=(50.0, 1.2), tol=1e-12)
    goal = _goals_ahead(X0, np.array([[4.0, 0.3, 6.0, 0.1]]))[0]
    sol = solve(X0, goal[None], cfg)
    assert np.all(np.abs(sol.controls[0, :, 0]) < 40) and np.all(np.abs(sol.controls[0, :, 1]) < 1.0)
    fun = _torch_objective(X0, goal, cfg)
    _, grad0 = fun(np.zeros(2 * cfg.horizon))
    _, grad = fun(sol.controls[0].ravel())
    assert np.linalg.norm(grad) <= 1e-7 * np.linalg.norm(grad0)


def test_warm_start_from_solution_converges_at_once() -> None:
    cfg = ILQRConfig(horizon=30)
    goals = _goals_ahead(X0, np.array([[12.0, 1.5, 7.0, 0.2], [8.0, -2.0, 3.0, -0.3], [14.0, 0.0, 9.0, 0.0]]))
    cold = solve(X0, goals, cfg)
    warm = solve(X0, goals, cfg, u_init=cold.controls)
    assert np.all(warm.iterations <= 2) and warm.converged.all()
    assert np.all(warm.costs <= cold.costs * (1 + 1e-9))
    assert cold.iterations.min() > 2


def test_multi_start_keeps_the_better_local_minimum() -> None:
    cfg = ILQRConfig(horizon=40)
    rng = np.random.default_rng(3)
    k = 32
    x0 = np.array([0.0, 0.0, 11.0, 0.0])
    goals = np.column_stack(
        [rng.uniform(12, 20, k), rng.uniform(-3.5, 3.5, k), rng.uniform(5, 12, k), rng.uniform(-0.5, 0.5, k)]
    )
    both = solve(x0, goals, cfg)
    zero_only = solve(x0, goals, replace(cfg, multi_start=False))
    assert np.all(both.costs <= zero_only.costs * (1 + 1e-9))
    assert np.any(both.costs < 0.99 * zero_only.costs)  # the second start matters on S-bends


def test_goal_yaw_is_unwrapped_relative_to_start() -> None:
    cfg = ILQRConfig(horizon=20)
    x0 = np.array([0.0, 0.0, 5.0, np.pi - 0.05])
    goal = np.array([[-8.0, 0.5, 5.0, np.pi - 0.1]])
    a = solve(x0, goal, cfg)
    b = solve(x0, goal + np.array([0.0, 0.0, 0.0, 2 * np.pi]), cfg)
    c = solve(x0, goal + np.array([0.0, 0.0, 0.0, -4 * np.pi]), cfg)
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-12)
    np.testing.assert_allclose(a.controls, c.controls, atol=1e-12)
    assert a.goals[0, 3] == pytest.approx(np.pi - 0.1)


def test_per_problem_initial_states_and_parallel_kernel_agree() -> None:
    cfg = ILQRConfig(horizon=15)
    x0s = np.array([[0.0, 0.0, 4.0, 0.0], [10.0, 5.0, 8.0, 1.0], [-3.0, 2.0, 0.0, -2.0]])
    goals = np.array([[7.0, 1.0, 5.0, 0.1], [18.0, 9.0, 8.0, 1.2], [-2.0, 1.0, 2.0, -2.2]])
    batch = solve(x0s, goals, cfg)
    for i in range(3):
        single = solve(x0s[i], goals[i : i + 1], cfg)
        np.testing.assert_allclose(batch.controls[i], single.controls[0], atol=1e-12)
    par = solve(x0s, goals, replace(cfg, parallel=True))
    np.testing.assert_allclose(par.controls, batch.controls, atol=1e-12)


@pytest.mark.parametrize(
    ("x0", "goals", "u_init", "match"),
    [
        (np.zeros(3), np.zeros((2, 4)), None, "x0"),
        (np.zeros((3, 4)), np.zeros((2, 4)), None, "x0"),
        (np.zeros(4), np.zeros((2, 3)), None, "goals"),
        (np.zeros(4), np.zeros((0, 4)), None, "goals"),
        (np.array([0.0, np.nan, 0.0, 0.0]), np.zeros((2, 4)), None, "finite"),
        (np.zeros(4), np.full((2, 4), np.inf), None, "finite"),
        (np.zeros(4), np.zeros((2, 4)), np.zeros((39, 2)), "u_init"),
        (np.zeros(4), np.zeros((2, 4)), np.full((40, 2), np.nan), "finite"),
    ],
)
def test_bad_input_raises(x0, goals, u_init, match) -> None:
    with pytest.raises(ValueError, match=match):
        solve(x0, goals, ILQRConfig(), u_init=u_init)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"horizon": 0},
        {"dt_s": -0.1},
        {"u_min": (3.0, -0.6), "u_max": (3.0, 0.6)},
        {"u_max": (3.0, 1.6)},
        {"r_diag": (0.0, 1.0)},
        {"q_diag": (1.0, 1.0, 1.0)},
        {"tol": float("nan")},
        {"mu_factor": 1.0},
    ],
)
def test_bad_config_raises(kwargs) -> None:
    with pytest.raises(ValueError):
        ILQRConfig(**kwargs)
