"""Episode video: camera view beside a top-down view, route / goals / trajectories drawn in.

A recorder is a :func:`clients.harness.episode.run_episode` hook. Every ``every`` steps it
keeps a cheap *snapshot* (the scene description, the observation and the agent's answer);
frames are only composed (camera rendered if the agent did not need one, top-down drawn) when
they are asked for (:attr:`EpisodeRecorder.frames`, :meth:`EpisodeRecorder.save_gif`), so a
recorder whose frames are never saved costs little. Two modes:

* from the start (default): the first ``max_frames`` snapshots (the per-suite videos);
* ring (``ring=True``, :meth:`EpisodeRecorder.clip`): only the last ``max_frames``, e.g. the
  last 6 s before a failure at every 2nd step (60 frames), plus the final state when the
  episode ends (:meth:`EpisodeRecorder.on_end`). A failure need not be at the end: a car that
  stops for good fails where it stopped (the diagnosis's ``failure_step``), minutes before the
  timeout. So the ring also freezes a copy of itself each time the ego has been below
  ``STUCK_SPEED_MPS`` for ``STUCK_MIN_STEPS`` (the diagnosis's stuck definition): about 1 s
  before the stop and 5 s of standing. ``save_gif(path, failure_step=k)`` writes the copy that
  covers step ``k`` (the ring when it covers it or no copy does).

Drawing: in the top-down view the ego's body is outlined in white, the route is blue, candidate trajectories grey and the chosen
one red; goals are coloured by their log-probability with matplotlib's *viridis* map over the
frame's own log-prob range (dark purple = least likely of the frame, yellow = most likely;
all yellow when they are equal), most likely drawn last; goals without log-probabilities are
yellow. In the camera view the route points are projected onto the ground in blue, the goals
in their colours and the chosen trajectory in red. A caption gives the step, sim time and
ego speed; a red bar on top marks a harness fail-safe (deadline miss), an orange one a
fail-safe control of the services.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clients.harness.agents import AgentStep
from clients.harness.diagnosis import STUCK_MIN_STEPS, STUCK_SPEED_MPS
from services.core.constants import STEP_S

__all__ = ["EpisodeRecorder", "goal_colours"]

ROUTE_RGB = (40, 120, 255)
GOAL_RGB = (255, 220, 0)
CANDIDATE_RGB = (170, 170, 170)
CHOSEN_RGB = (255, 50, 50)
FAIL_SAFE_RGB = (255, 0, 0)
SERVICE_FAIL_SAFE_RGB = (255, 140, 0)
EGO_RGB = (255, 255, 255)
SIM_STEP_S = STEP_S
"""Simulator step [s] (20 Hz; :data:`services.core.constants.STEP_S`)."""


def dots(image: np.ndarray, uv: np.ndarray, rgb, radius: int = 1) -> None:
    """Paint square dots of half-size ``radius`` at finite pixel coordinates ``uv`` ``(M, 2)``
    (in place, vectorised); ``rgb`` is one colour or one ``(3,)`` colour per point."""
    h, w = image.shape[:2]
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    colours = np.broadcast_to(np.asarray(rgb, dtype=np.uint8), (len(uv), 3))
    ok = np.all(np.isfinite(uv), axis=1)
    centre = np.rint(uv[ok]).astype(np.int64)
    colours = colours[ok]
    inside = (centre[:, 0] >= 0) & (centre[:, 0] < w) & (centre[:, 1] >= 0) & (centre[:, 1] < h)
    centre, colours = centre[inside], colours[inside]
    if not len(centre):
        return
    r = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(r, r)
    cols = np.clip(centre[:, 0, None] + du.ravel()[None], 0, w - 1)
    rows = np.clip(centre[:, 1, None] + dv.ravel()[None], 0, h - 1)
    image[rows, cols] = colours[:, None, :]


def _ego_box(ego) -> np.ndarray:
    """``(4, 2)`` world corners of the ego body box from its rear-axle state."""
    from clients.sim.vehicle import EGO_LENGTH_M, EGO_REAR_OVERHANG_M, EGO_WIDTH_M

    c, s = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
    front, rear, half = EGO_LENGTH_M - EGO_REAR_OVERHANG_M, -EGO_REAR_OVERHANG_M, EGO_WIDTH_M / 2.0
    local = np.array([[front, half], [front, -half], [rear, -half], [rear, half]])
    return np.array([ego.x_m, ego.y_m]) + local @ np.array([[c, s], [-s, c]])


def goal_colours(log_prob: np.ndarray | None, k: int) -> np.ndarray:
    """``(k, 3)`` uint8 colours of ``k`` goals: viridis over the range of ``log_prob`` (see the
    module docstring), or all :data:`GOAL_RGB` when ``log_prob`` is None or does not match."""
    if log_prob is None or len(log_prob) != k or k == 0:
        return np.tile(np.array(GOAL_RGB, dtype=np.uint8), (k, 1))
    import matplotlib

    lp = np.asarray(log_prob, dtype=float)
    lo, hi = float(np.min(lp)), float(np.max(lp))
    t = (lp - lo) / (hi - lo) if hi > lo else np.ones_like(lp)
    rgba = matplotlib.colormaps["viridis"](t)
    return (np.asarray(rgba)[:, :3] * 255.0 + 0.5).astype(np.uint8)


@dataclass(frozen=True)
class _Snapshot:
    scene: object  # clients.sim.scene.SceneDescription
    obs: object  # clients.sim.env.Obs
    answer: AgentStep


@dataclass(frozen=True)
class _Views:
    """Maps world ground points [m] to pixels of a frame's camera and of its top-down view."""

    scene: object  # clients.sim.scene.SceneDescription
    ground_z_m: float
    centre_xy_m: tuple[float, float]
    yaw_rad: float
    extent_m: float
    size_px: int

    def to_camera(self, xy: np.ndarray) -> np.ndarray:
        """Camera pixels ``(M, 2)`` of world points ``xy`` [m] on the ground (at the ego's height)."""
        from clients.sim.render import project_points

        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        uv, _ = project_points(
            np.column_stack([xy, np.full(len(xy), self.ground_z_m)]),
            self.scene.camera,
            self.scene.camera_pose,
        )
        return uv

    def to_top(self, xy: np.ndarray) -> np.ndarray:
        """Top-down view pixels of world points ``xy`` [m]."""
        from clients.sim.render.topdown import world_to_topdown

        return world_to_topdown(xy, self.centre_xy_m, self.yaw_rad, self.extent_m, self.size_px)


def _view_centre(ego, extent_m: float) -> tuple[float, float]:
    """World centre [m] of a top-down view of side ``extent_m`` [m]: a quarter of it ahead of the ego."""
    ahead = extent_m / 4.0  # the view's centre is this far ahead of the ego [m]
    return (
        ego.x_m + ahead * np.cos(ego.yaw_rad),
        ego.y_m + ahead * np.sin(ego.yaw_rad),
    )


def _boxes_near(boxes, centre_xy_m: tuple[float, float], extent_m: float):
    """The ``boxes`` whose centre is within ``extent_m`` [m] of ``centre_xy_m`` on both axes."""
    from clients.sim.scene import Boxes

    if not len(boxes.centers_xyz_m):
        return boxes
    near = np.flatnonzero(np.abs(boxes.centers_xyz_m[:, :2] - np.asarray(centre_xy_m)).max(axis=1) < extent_m)
    return Boxes(
        boxes.centers_xyz_m[near],
        boxes.sizes_lwh_m[near],
        boxes.yaws_rad[near],
        boxes.colors_rgb[near],
    )


def _render_top(scene, obs, views: _Views) -> np.ndarray:
    """The top-down view (ground, the actor boxes near the ego, the route) as an RGB array."""
    from dataclasses import replace

    from clients.sim.render import Polyline, render_topdown

    return render_topdown(
        replace(scene, boxes=_boxes_near(scene.boxes, views.centre_xy_m, views.extent_m)),
        views.centre_xy_m,
        yaw_rad=views.yaw_rad,
        extent_m=views.extent_m,
        size_px=views.size_px,
        overlays=[Polyline(obs.waypoints_xy_m, ROUTE_RGB, 2)],
    )


def _draw_candidates(draw, views: _Views, answer: AgentStep) -> np.ndarray | None:
    """Draw the candidate trajectories but the chosen one (grey, top-down); return the chosen ``(T, 2)``."""
    trajectories = answer.trajectories_xy_m
    chosen = None
    if trajectories is not None and len(trajectories):
        trajectories = np.asarray(trajectories, dtype=float)
        px = views.to_top(trajectories).tolist()
        for k, line in enumerate(px):
            if k != answer.chosen and len(line) >= 2:
                draw.line([tuple(p) for p in line], fill=CANDIDATE_RGB, width=1)
        if 0 <= answer.chosen < len(trajectories):
            chosen = trajectories[answer.chosen]
    return chosen


def _draw_goals(draw, camera: np.ndarray, views: _Views, answer: AgentStep) -> None:
    """Draw the goals in their log-prob colours, most likely last, top-down and on the ``camera``."""
    if answer.goals_xy_m is None or not len(answer.goals_xy_m):
        return
    goals = np.asarray(answer.goals_xy_m, dtype=float).reshape(-1, 2)
    lp = answer.goal_log_prob
    colours = goal_colours(lp, len(goals))
    order = np.argsort(lp, kind="stable") if lp is not None and len(lp) == len(goals) else None
    if order is not None:
        goals, colours = goals[order], colours[order]
    for (a, b), c in zip(views.to_top(goals).tolist(), colours.tolist(), strict=True):
        draw.ellipse((a - 2.0, b - 2.0, a + 2.0, b + 2.0), fill=tuple(c))
    dots(camera, views.to_camera(goals), colours)


def _draw_caption(draw, obs, height_px: int) -> None:
    """Write the step, sim time [s] and ego speed [m/s] at the bottom left, on a black box."""
    caption = f"step {obs.step}  t {obs.step * SIM_STEP_S:.2f} s  v {obs.ego.speed_mps:.1f} m/s"
    at = (3, height_px - 13)
    draw.rectangle(draw.textbbox(at, caption), fill=(0, 0, 0))
    draw.text(at, caption, fill=(255, 255, 255))


def _mark_fail_safe(frame: np.ndarray, answer: AgentStep, width_px: int) -> None:
    """Paint the fail-safe bar over the top of the camera half (red: harness, orange: services)."""
    if answer.fail_safe:
        frame[:4, :width_px] = FAIL_SAFE_RGB
    elif answer.service_fail_safe:
        frame[:4, :width_px] = SERVICE_FAIL_SAFE_RGB


class EpisodeRecorder:
    """Collects snapshots through :func:`clients.harness.episode.run_episode`'s ``hook``.

    Args:
        every: keep one snapshot every ``every`` steps.
        max_frames: how many to keep (the first ones, or the last ones with ``ring``).
        topdown_extent_m: side of the top-down crop [m], heading up, the ego a quarter of it
            behind the centre (so three quarters of the view are ahead).
        ring: keep the last ``max_frames`` (a ring buffer) instead of the first.
    """

    needs_camera = False
    """The recorder renders the camera itself for the frames it composes."""

    def __init__(
        self, every: int = 2, max_frames: int = 300, topdown_extent_m: float = 50.0, ring: bool = False
    ) -> None:
        if every < 1 or max_frames < 1:
            raise ValueError("every and max_frames must be >= 1")
        self.every = every
        self.max_frames = max_frames
        self.topdown_extent_m = topdown_extent_m
        self.ring = ring
        self._snaps: deque[_Snapshot] = deque(maxlen=max_frames if ring else None)
        self._step = 0
        self._last: AgentStep | None = None
        self._frames: list[np.ndarray] | None = None
        self._slow_steps = 0
        self._frozen: deque[list[_Snapshot]] = deque(maxlen=4)

    @classmethod
    def clip(cls, seconds: float = 6.0, every: int = 2, topdown_extent_m: float = 50.0) -> EpisodeRecorder:
        """A ring recorder of the last ``seconds`` [s] of an episode, one frame every ``every`` steps."""
        frames = max(1, round(seconds / (every * SIM_STEP_S)))
        return cls(every=every, max_frames=frames, topdown_extent_m=topdown_extent_m, ring=True)

    # ------------------------------------------------------------------ hook
    def __call__(self, env, obs, answer: AgentStep) -> None:
        step = self._step
        self._step += 1
        self._last = answer
        if self.ring:
            ego = getattr(obs, "ego", None)  # observations without an ego state never count as stopped
            slow = ego is not None and ego.speed_mps < STUCK_SPEED_MPS
            self._slow_steps = self._slow_steps + 1 if slow else 0
        if not (step % self.every or (not self.ring and len(self._snaps) >= self.max_frames)):
            self._snaps.append(_Snapshot(env.scene_description(), obs, answer))
            self._frames = None
        if self.ring and self._slow_steps == STUCK_MIN_STEPS + 1:
            self._frozen.append(list(self._snaps))

    def on_end(self, env, obs) -> None:
        """Keep the final state (e.g. the collision) with the last answer (ring mode only)."""
        if self.ring and self._last is not None:
            self._snaps.append(_Snapshot(env.scene_description(), obs, self._last))
            self._frames = None

    def __len__(self) -> int:
        return len(self._snaps)

    # --------------------------------------------------------------- frames
    @property
    def frames(self) -> list[np.ndarray]:
        """The kept snapshots composed into frames (composed once, then cached)."""
        if self._frames is None:
            self._frames = [self.compose_snapshot(s) for s in self._snaps]
        return self._frames

    def compose(self, env, obs, answer: AgentStep) -> np.ndarray:
        """One frame of the current state of ``env``: see :meth:`compose_snapshot`."""
        return self.compose_snapshot(_Snapshot(env.scene_description(), obs, answer))

    def compose_snapshot(self, snap: _Snapshot) -> np.ndarray:
        """One frame: camera (H x W) and a top-down view (H x H) side by side.

        The top-down ground and actor boxes come from :func:`clients.sim.render.render_topdown`
        (given only the boxes near the ego); candidates, goals and the chosen trajectory are
        transformed in one vectorised call and drawn here."""
        from PIL import Image, ImageDraw

        from clients.sim.render import render_camera

        scene, obs, answer = snap.scene, snap.obs, snap.answer
        camera = obs.image if obs.image is not None else render_camera(scene)
        camera = np.array(camera, dtype=np.uint8, copy=True)
        h = camera.shape[0]
        centre = _view_centre(obs.ego, self.topdown_extent_m)
        views = _Views(scene, obs.ego_z_m, centre, obs.ego.yaw_rad, self.topdown_extent_m, h)
        dots(camera, views.to_camera(obs.waypoints_xy_m), ROUTE_RGB)
        image = Image.fromarray(_render_top(scene, obs, views))
        draw = ImageDraw.Draw(image)
        draw.polygon([tuple(p) for p in views.to_top(_ego_box(obs.ego)).tolist()], outline=EGO_RGB)
        chosen = _draw_candidates(draw, views, answer)
        _draw_goals(draw, camera, views, answer)
        if chosen is not None:
            draw.line([tuple(p) for p in views.to_top(chosen).tolist()], fill=CHOSEN_RGB, width=2)
            dots(camera, views.to_camera(chosen), CHOSEN_RGB)
        _draw_caption(draw, obs, h)
        frame = np.concatenate([camera, np.asarray(image)], axis=1)
        _mark_fail_safe(frame, answer, camera.shape[1])
        return frame

    def _covering(self, failure_step: int | None) -> list[_Snapshot] | None:
        """The frozen copy whose steps cover ``failure_step`` when the ring does not (module docstring)."""
        if failure_step is None or not self._snaps or self._snaps[0].obs.step <= failure_step:
            return None
        for snaps in reversed(self._frozen):
            if snaps and snaps[0].obs.step <= failure_step <= snaps[-1].obs.step:
                return snaps
        return None

    def save_gif(self, path: Path | str, fps: float = 10.0, failure_step: int | None = None) -> Path | None:
        """Write the kept frames as an animated GIF; returns the path, or None without frames.

        ``failure_step``: the step the clip should show (ring mode): the frozen stuck copy that
        covers it if the ring has moved past it."""
        covering = self._covering(failure_step)
        frames = self.frames if covering is None else [self.compose_snapshot(s) for s in covering]
        if not frames:
            return None
        from PIL import Image

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f) for f in frames]
        tmp = path.with_name(f".{path.name}.tmp")
        images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / fps),
            loop=0,
            optimize=False,
        )
        tmp.replace(path)
        return path
