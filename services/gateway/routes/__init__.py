"""The gateway's routes, one router per resource: :mod:`.predict` (``POST /v1/predict-goals``),
:mod:`.health` (``/v2/health/live``, ``/v2/health/ready``) and :mod:`.metrics` (``/metrics``);
their paths are in :mod:`.paths`. Each reads the shared state through
:mod:`services.gateway.dependencies`."""
