"""The HTTP gateway: ``POST /v1/predict-goals`` over the zenoh services (import the submodules).

* :mod:`.settings` — ``GatewaySettings`` (``DGP_GATEWAY_*``: bind address, API key, limits, timeouts).
* :mod:`.schemas`  — pydantic request/response models and the error body.
* :mod:`.images`   — base64 and PNG/JPEG/raw-RGB decoding with size checks.
* :mod:`.pipeline` — the bus side: perception -> goal-flow -> mpc queries, readiness.
* :mod:`.app`      — ``create_app``: routes, limits, API key, error handlers, ``/metrics``.
* :mod:`.service`  — ``dgp serve gateway`` (uvicorn).
"""

__all__: list[str] = []
