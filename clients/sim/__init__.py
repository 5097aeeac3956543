"""Built-in simulator "CARNOVEL-lite" (docs/design.md §2).

Entry point: :class:`clients.sim.env.SimEnv` (``reset() -> Obs``, ``step(control) -> (Obs, StepInfo)``,
``scene_description()``, ``privileged()``) and the expert :class:`clients.sim.expert.Expert`.

Modules, bottom-up: ``geometry`` (polylines, Frenet projection, SAT boxes), ``terrain``,
``network`` (lanes and lookups), ``builder`` (junctions, roundabouts, sidewalks from a road
graph), ``towns`` and ``suites`` (layouts, fixed routes, traffic ranges, weathers), ``route``
(planner and route frame), ``vehicle`` (ego with the hidden actuation model), ``traffic`` and
``junctions`` (NPC vehicles), ``pedestrians``, ``raster`` (ground texture and event rasters),
``events``, ``world`` (one episode), ``env``, ``expert`` (measured with ``dgp eval --agent expert``); the camera
renderer lives in ``render`` and renders a :class:`clients.sim.scene.SceneDescription`.
Nothing here is imported eagerly.
"""
