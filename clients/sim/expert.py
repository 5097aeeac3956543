"""Expert autopilot with privileged state: the demonstrator and the upper-bound agent.

Per step, from :meth:`SimEnv.privileged`:

* Lateral: path tracking of the rear axle on the route's lane centre line,
  ``delta = atan(L kappa)``, ``kappa = kappa_ref cos(e) / (1 - kappa_ref d) - d / l^2 - 2 sin(e) / l``
  with the route curvature ``kappa_ref`` previewed by ``v (tau_steer + 0.1 s)``, the lateral
  offset ``d``, the heading error ``e`` and the decay length ``l = 4 + 0.3 v`` m (critically
  damped error dynamics; unlike pure pursuit it does not cut corners).
* Longitudinal: the Intelligent Driver Model towards ``v_ref``, the route's speed profile
  (limits and curves ahead, ``a_lat <= 2 m/s^2``), against the nearest obstacle ahead in the
  route corridor: NPC vehicles and pedestrians (current and 1 s-ahead positions) whose route
  offset ``|d|`` is within their half width + 1.35 m (pedestrians also when alongside the
  car), stop points 1 m before occupied crosswalks, before the next junction lane the ego has
  no ticket for, and before a conflict zone where an earlier ticket has priority (see
  :mod:`clients.sim.junctions`; roundabout entries yield the same way).
* Actuation: the physical command ``(a, delta)`` is inverted through the hidden actuation
  model (:meth:`ActuationParams.inverse`, compensating drag, rolling resistance and grade).
* ``noise_std`` adds Gaussian noise to the normalised steer (``sigma``) and to the
  throttle-minus-brake command (``sigma / 2``), for recovery data.

>>> from clients.sim.env import SimEnv
>>> env = SimEnv("town01", 0, 0, render=False)
>>> obs = env.reset()
>>> control = Expert(env).act(obs)
"""

from __future__ import annotations

import math

import numpy as np

from clients.sim.builder import CROSSWALK_WIDTH_M
from clients.sim.pedestrians import PED_WIDTH_M
from services.core.types import NormalisedControl

__all__ = ["Expert"]


class Expert:
    """Privileged route-following autopilot.

    Args:
        env: the :class:`~clients.sim.env.SimEnv` it drives (read through ``env.privileged()``).
        noise_std: action-noise standard deviation (normalised units); 0 for clean driving.
        seed: seed of the noise generator.
        speed_scale: multiplier on the route speed profile.
    """

    a_max = 2.0
    b = 3.0
    T = 1.2
    s0_vehicle = 2.5
    s0_stop = 1.0

    def __init__(self, env, noise_std: float = 0.0, seed: int = 0, speed_scale: float = 1.0):
        self.env = env
        self.noise_std = noise_std
        self.rng = np.random.default_rng(seed)
        self.speed_scale = speed_scale
        self.last_reason = ""

    # ----------------------------------------------------------------- act
    def act(self, obs=None) -> NormalisedControl:
        """The command for the current step (``obs`` is accepted for the agent interface)."""
        pv = self.env.privileged()
        ego, route = pv.ego, pv.route
        s = pv.route_s_m
        L = pv.actuation.wheelbase_m
        # Lateral: curvature feed-forward (previewed over the steering lag) plus feedback on the
        # rear axle's offset d and heading error e: kappa = kappa_ref cos(e) / (1 - kappa_ref d) - k1 d - k2 sin(e).
        e = math.remainder(ego.yaw - route.heading_at(s), 2.0 * math.pi)
        d = pv.route_d_m
        k_ref = route.curvature_at(s + ego.v * (pv.actuation.steer_tau_s + 0.1))
        lc = 4.0 + 0.3 * ego.v  # error decay length [m]
        kappa = k_ref * math.cos(e) / max(1.0 - k_ref * d, 0.5) - d / lc**2 - 2.0 * math.sin(e) / lc
        delta = math.atan(L * kappa)
        # Longitudinal.
        v_ref = max(route.speed_at(s) * self.speed_scale, 0.5)
        gap, v_lead, s0, self.last_reason = self._nearest_obstacle(pv)
        a = self._idm(ego.v, v_ref, gap, v_lead, s0)
        control = pv.actuation.inverse(a, delta, ego.v, ego.grade())
        if self.noise_std > 0.0:
            control = self._noisy(control)
        return control

    def _idm(self, v: float, v0: float, gap: float, v_lead: float, s0: float) -> float:
        free = 1.0 - (v / v0) ** 4
        inter = 0.0
        if math.isfinite(gap):
            s_star = s0 + max(0.0, v * self.T + v * (v - v_lead) / (2.0 * math.sqrt(self.a_max * self.b)))
            inter = (s_star / max(gap, 0.05)) ** 2
        a = self.a_max * (free - inter)
        if gap < 0.3:
            a = min(a, -4.0)
        return min(max(a, -8.0), self.a_max)

    def _noisy(self, c: NormalisedControl) -> NormalisedControl:
        steer = float(np.clip(c.steer + self.rng.normal(0.0, self.noise_std), -1.0, 1.0))
        tb = c.throttle - c.brake + self.rng.normal(0.0, self.noise_std / 2.0)
        return NormalisedControl(
            throttle=float(np.clip(tb, 0.0, 1.0)), brake=float(np.clip(-tb, 0.0, 1.0)), steer=steer
        )

    # ----------------------------------------------------------- obstacles
    def _nearest_obstacle(self, pv) -> tuple[float, float, float, str]:
        """``(gap [m] from the front bumper, obstacle speed along the route, standstill gap s0, reason)``."""
        ego, route = pv.ego, pv.route
        s = pv.route_s_m
        front = s + ego.front_offset_m()
        best = (math.inf, 0.0, self.s0_vehicle, "")
        tr = pv.traffic
        # Junction lanes: stop before one without a ticket; yield inside one where an earlier ticket
        # has not cleared a conflict zone.
        for lane, s0, s1, _after in route.junctions:
            if s1 < front:
                continue
            if s0 - front > 60.0:
                break
            if lane not in pv.ego_tickets:
                if s0 >= front - 0.3:
                    best = (s0 - front - 1.0, 0.0, self.s0_stop, f"junction {lane}")
                break
            stop = s0 + tr.ego_stop_on(lane) - 0.5
            if math.isfinite(stop) and stop > front - 0.5:
                best = (stop - front, 0.0, self.s0_stop, f"yield {lane}")
                break
        if tr.n:
            near = np.flatnonzero(np.hypot(tr.xy[:, 0] - ego.x, tr.xy[:, 1] - ego.y) < 60.0)
            if len(near):
                so, do, _ = route.project_many(tr.xy[near], s - 10.0, s + 70.0)
                ahead = (so - tr.length[near] / 2.0 > front - 1.0) & (
                    np.abs(do) < tr.width[near] / 2.0 + 1.35
                )
                for k in np.flatnonzero(ahead):
                    i = near[k]
                    gap = so[k] - tr.length[i] / 2.0 - front
                    if gap < best[0]:
                        v_along = tr.v[i] * math.cos(tr.yaw[i] - route.heading_at(so[k]))
                        best = (gap, max(v_along, 0.0), self.s0_vehicle, f"vehicle {i}")
        pd = pv.pedestrians
        # Occupied crosswalks on the route: stop before them, as the NPCs do.
        for cw, s_cw in pv.route_crosswalks.items():
            stop = s_cw - CROSSWALK_WIDTH_M / 2.0 - 1.0
            if pd.occupancy[cw] > 0 and front - 0.5 < stop < front + 60.0 and stop - front < best[0]:
                best = (stop - front, 0.0, self.s0_stop, f"crosswalk {cw}")
        if pd.n:
            near = np.flatnonzero(np.hypot(pd.xy[:, 0] - ego.x, pd.xy[:, 1] - ego.y) < 40.0)
            if len(near):
                moving = pd.mode[near] != 1
                vel = (
                    np.stack([np.cos(pd.yaw[near]), np.sin(pd.yaw[near])], axis=1)
                    * (pd.speed[near] * moving)[:, None]
                )
                pts = np.concatenate([pd.xy[near], pd.xy[near] + vel * 1.0])
                so, do, _ = route.project_many(pts, s - 10.0, s + 50.0)
                m = len(near)
                rear = s - (ego.length_m - ego.front_offset_m())
                inside = (np.abs(do) < PED_WIDTH_M / 2.0 + 1.35) & (so > rear - 0.5)
                hit = inside[:m] | inside[m:]
                for k in np.flatnonzero(hit):
                    gap = max(min(so[k], so[k + m]) - front - 0.5, 0.0)
                    if gap < best[0]:
                        best = (gap, 0.0, 3.0, f"pedestrian {near[k]}")
        return best
