"""The paper's planner solver, mpc.pytorch, behind the same interface as :func:`services.mpc.ilqr.solve`.

The mpc service can plan with it instead of our batched iLQR (``DGP_MPC_SOLVER=mpc-pytorch``), so
that ``dgp bench pipeline --reference-solver mpc-pytorch`` measures the same pipeline with the
paper's solver side by side; ``dgp bench mpc`` compares the two solvers alone.

Problem: ``mpc.MPC`` with the explicit-Euler kinematic bicycle as a torch ``nn.Module``
(analytic Jacobians, ``GradMethods.ANALYTIC``), float64, ``lqr_iter=50``,
``exit_unconverged=False``, ``verbose=0``, otherwise its defaults. mpc.pytorch's horizon ``T``
counts states ``x_0..x_{T-1}`` and gives every step a control, so it runs with ``T = N + 1``:
``u_N`` only carries its own cost and is discarded. Its cost ``sum_t 0.5 tau_t^T C_t tau_t +
c_t^T tau_t`` over ``tau_t = [x_t, u_t]`` matches our ``J = (x_N - g)^T Q (x_N - g) + sum_k
u_k^T R u_k`` up to the constant ``g^T Q g`` with ``C_t = blockdiag(0, 2R)`` for ``t < N``,
``C_N = blockdiag(2Q, 2R)``, ``c_N = [-2 Q g, 0]``, plus, with a lane reference, the running lane
cost of every state ``t >= 1`` (quadratic in ``x_t``, :func:`solve_reference`). The returned
states and costs are those of the controls on our own dynamics (:func:`ilqr.objective`).
"""

from __future__ import annotations

import contextlib
import io
import time
import warnings
from typing import Any

import numpy as np

from services.core import bicycle
from services.mpc import ilqr

__all__ = ["solve", "solve_reference", "torch_bicycle"]


def torch_bicycle(wheelbase_m: float, dt_s: float) -> Any:
    """The explicit-Euler kinematic bicycle as a torch module with analytic ``grad_input``."""
    import torch

    class EulerBicycle(torch.nn.Module):
        """Explicit-Euler kinematic bicycle for mpc.pytorch, with analytic ``grad_input``."""

        def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            v, yaw = x[:, 2], x[:, 3]
            return torch.stack(
                [
                    x[:, 0] + dt_s * v * torch.cos(yaw),
                    x[:, 1] + dt_s * v * torch.sin(yaw),
                    v + dt_s * u[:, 0],
                    yaw + dt_s * v * torch.tan(u[:, 1]) / wheelbase_m,
                ],
                dim=1,
            )

        def grad_input(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            n = x.shape[0]
            v, yaw = x[:, 2], x[:, 3]
            A = torch.eye(4, dtype=x.dtype).repeat(n, 1, 1)
            A[:, 0, 2] = dt_s * torch.cos(yaw)
            A[:, 0, 3] = -dt_s * v * torch.sin(yaw)
            A[:, 1, 2] = dt_s * torch.sin(yaw)
            A[:, 1, 3] = dt_s * v * torch.cos(yaw)
            A[:, 3, 2] = dt_s * torch.tan(u[:, 1]) / wheelbase_m
            B = torch.zeros(n, 4, 2, dtype=x.dtype)
            B[:, 2, 0] = dt_s
            B[:, 3, 1] = dt_s * v / (wheelbase_m * torch.cos(u[:, 1]) ** 2)
            return A, B

    return EulerBicycle()


def solve_reference(
    x0: np.ndarray, goals: np.ndarray, cfg: ilqr.ILQRConfig, lane: np.ndarray | None = None
) -> tuple[np.ndarray, float, int]:
    """Solve with mpc.pytorch; returns ``(controls (K, N, 2), wall_ms, warnings_printed)``.

    ``x0`` holds the ``(K, 4)`` initial states; ``goals`` must already have their yaw unwrapped
    relative to them (:func:`ilqr.prepare_goals`). ``lane`` (``(K, N + 1, 4)``, as for
    :func:`ilqr.solve`) adds the running lane cost ``w (n_t . (p_t - r_t))^2`` at every state
    ``t >= 1`` as the quadratic ``p^T (2 w n n^T) p / 2 - 2 w (n . r) n^T p``.
    """
    import torch
    from mpc import mpc

    k, n = goals.shape[0], cfg.horizon
    t = n + 1
    dt = torch.float64
    q = torch.tensor(cfg.q_diag, dtype=dt)
    r = torch.tensor(cfg.r_diag, dtype=dt)
    C = torch.zeros(t, k, 6, 6, dtype=dt)
    C[:, :, 4:, 4:] = torch.diag(2.0 * r)
    C[-1, :, :4, :4] = torch.diag(2.0 * q)
    c = torch.zeros(t, k, 6, dtype=dt)
    c[-1, :, :4] = -2.0 * q * torch.as_tensor(goals, dtype=dt)
    if lane is not None and cfg.w_lane_per_m2 > 0.0:
        ref = torch.as_tensor(np.asarray(lane, dtype=float), dtype=dt).transpose(0, 1)  # (T, K, 4)
        normal, point = ref[1:, :, 2:], ref[1:, :, :2]
        w = cfg.w_lane_per_m2
        C[1:, :, :2, :2] += 2.0 * w * normal[..., :, None] * normal[..., None, :]
        c[1:, :, :2] += -2.0 * w * (normal * point).sum(-1, keepdim=True) * normal
    u_lower = torch.tensor(cfg.u_min, dtype=dt).expand(t, k, 2).contiguous()
    u_upper = torch.tensor(cfg.u_max, dtype=dt).expand(t, k, 2).contiguous()
    dynamics = torch_bicycle(cfg.wheelbase_m, cfg.dt_s)
    x_init = torch.as_tensor(x0, dtype=dt)
    controller = mpc.MPC(
        n_state=4,
        n_ctrl=2,
        T=t,
        u_lower=u_lower,
        u_upper=u_upper,
        lqr_iter=50,
        grad_method=mpc.GradMethods.ANALYTIC,
        exit_unconverged=False,
        verbose=0,
    )
    captured = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(captured), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torch.lu deprecation inside mpc.pytorch
        _, u, _ = controller(x_init, mpc.QuadCost(C, c), dynamics)
    wall_ms = (time.perf_counter() - t0) * 1e3
    controls = u.detach().numpy().transpose(1, 0, 2)[:, :n].copy()
    return controls, wall_ms, captured.getvalue().count("LQR Warning")


def solve(
    x0: np.ndarray,
    goals: np.ndarray,
    config: ilqr.ILQRConfig | None = None,
    u_init: np.ndarray | None = None,
    lane: np.ndarray | None = None,
) -> ilqr.ILQRSolution:
    """:func:`ilqr.solve`'s interface with mpc.pytorch as the solver (module docstring); ``u_init``
    is ignored (mpc.pytorch starts from its own guess), ``iterations`` is its ``lqr_iter`` bound
    and ``converged`` is not known (``False``); ``lane`` as for :func:`ilqr.solve`."""
    cfg = config or ilqr.ILQRConfig()
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be 4 finite values, got {x0}")
    t0 = time.perf_counter()
    g = ilqr.prepare_goals(x0, np.asarray(goals, dtype=float))
    controls, _, _ = solve_reference(np.repeat(x0[None], len(g), axis=0), g, cfg, lane)
    controls = np.clip(controls, cfg.u_min, cfg.u_max)
    states = bicycle.rollout(x0, controls, cfg.wheelbase_m, cfg.dt_s)
    costs = ilqr.objective(x0, g, controls, cfg, lane)
    k = len(g)
    return ilqr.ILQRSolution(
        states=states,
        controls=controls,
        costs=costs,
        iterations=np.full(k, 50, dtype=np.int64),
        converged=np.zeros(k, dtype=bool),
        goals=g,
        solve_time_ms=(time.perf_counter() - t0) * 1e3,
    )
