"""Camera and top-down renderers for the built-in simulator.

* :mod:`~clients.sim.render.geometry`: camera maths (frames, projection, pixel rays, vehicle mount);
  pure numpy, shared with the perception model's OFT.
* :mod:`~clients.sim.render.camera`: :func:`render_camera` (numba kernels, compiled on first use).
* :mod:`~clients.sim.render.topdown`: :func:`render_topdown` for reports and GIFs.
* :mod:`~clients.sim.render.synthetic`: synthetic road scenes for tests and benchmarks.

Nothing heavy is imported here: numba is imported the first time a frame is rendered.
"""

from clients.sim.render.camera import render_camera, render_camera_and_depth
from clients.sim.render.geometry import (
    camera_pose_from_vehicle,
    pixel_rays_world,
    project_points,
    rotation_world_from_body,
    world_to_camera,
)
from clients.sim.render.topdown import Points, Polyline, render_topdown

__all__ = [
    "Points",
    "Polyline",
    "camera_pose_from_vehicle",
    "pixel_rays_world",
    "project_points",
    "render_camera",
    "render_camera_and_depth",
    "render_topdown",
    "rotation_world_from_body",
    "world_to_camera",
]
