"""Episode video: camera view beside a top-down view, route / goals / trajectories drawn in.

Frames are kept every ``every`` steps (up to ``max_frames``) and written as an animated GIF.
In the top-down view the route is blue, goals yellow, candidate trajectories grey and the
chosen one red; in the camera view the route points are projected onto the ground in blue and
the chosen trajectory in red.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.harness.agents import AgentStep

__all__ = ["EpisodeRecorder"]

ROUTE_RGB = (40, 120, 255)
GOAL_RGB = (255, 220, 0)
CANDIDATE_RGB = (170, 170, 170)
CHOSEN_RGB = (255, 50, 50)


def _dots(image: np.ndarray, uv: np.ndarray, rgb: tuple[int, int, int], radius: int = 1) -> None:
    """Paint square dots of half-size ``radius`` at finite pixel coordinates ``uv`` (in place)."""
    h, w = image.shape[:2]
    for u, v in uv[np.all(np.isfinite(uv), axis=1)]:
        iu, iv = int(round(u)), int(round(v))
        if 0 <= iu < w and 0 <= iv < h:
            image[max(iv - radius, 0) : iv + radius + 1, max(iu - radius, 0) : iu + radius + 1] = rgb


class EpisodeRecorder:
    """Collects frames through :func:`clients.harness.episode.run_episode`'s ``hook``.

    Args:
        every: keep one frame every ``every`` steps.
        max_frames: stop keeping frames after this many.
        topdown_extent_m: side of the top-down crop [m].
    """

    def __init__(self, every: int = 2, max_frames: int = 300, topdown_extent_m: float = 50.0) -> None:
        self.every = every
        self.max_frames = max_frames
        self.topdown_extent_m = topdown_extent_m
        self.frames: list[np.ndarray] = []
        self._step = 0

    def __call__(self, env, obs, answer: AgentStep) -> None:
        step = self._step
        self._step += 1
        if step % self.every or len(self.frames) >= self.max_frames:
            return
        self.frames.append(self.compose(env, obs, answer))

    def compose(self, env, obs, answer: AgentStep) -> np.ndarray:
        """One frame: camera (H x W) and a top-down view (H x H) side by side."""
        from clients.sim.render import Points, Polyline, project_points, render_camera, render_topdown

        scene = env.scene_description()
        camera = obs.image if obs.image is not None else render_camera(scene)
        camera = camera.copy()
        h = camera.shape[0]
        ground_z = obs.ego_z_m
        route3 = np.column_stack([obs.waypoints_xy_m, np.full(len(obs.waypoints_xy_m), ground_z)])
        uv, _ = project_points(route3, scene.camera, scene.camera_pose)
        _dots(camera, uv, ROUTE_RGB)
        overlays = [Polyline(obs.waypoints_xy_m, ROUTE_RGB, 2)]
        if answer.trajectories_xy_m is not None:
            for k, traj in enumerate(answer.trajectories_xy_m):
                if k != answer.chosen:
                    overlays.append(Polyline(traj, CANDIDATE_RGB, 1))
            if 0 <= answer.chosen < len(answer.trajectories_xy_m):
                chosen = answer.trajectories_xy_m[answer.chosen]
                overlays.append(Polyline(chosen, CHOSEN_RGB, 2))
                uv, _ = project_points(
                    np.column_stack([chosen, np.full(len(chosen), ground_z)]), scene.camera, scene.camera_pose
                )
                _dots(camera, uv, CHOSEN_RGB)
        if answer.goals_xy_m is not None:
            overlays.append(Points(answer.goals_xy_m, GOAL_RGB, 2.0))
        top = render_topdown(
            scene,
            (obs.ego.x_m, obs.ego.y_m),
            yaw_rad=obs.ego.yaw_rad,
            extent_m=self.topdown_extent_m,
            size_px=h,
            overlays=overlays,
        )
        if answer.fail_safe:
            camera[:4, :] = (255, 0, 0)
        return np.concatenate([camera, top], axis=1)

    def save_gif(self, path: Path | str, fps: float = 10.0) -> Path | None:
        """Write the kept frames as an animated GIF; returns the path, or None without frames."""
        if not self.frames:
            return None
        from PIL import Image

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f) for f in self.frames]
        images[0].save(
            path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=False
        )
        return path
