"""The service shell every DGP service runs in (import the submodules; nothing is loaded here).

* :mod:`.settings`   — ``ServiceSettings`` from ``DGP_<SERVICE>_*`` environment variables.
* :mod:`.bus`        — zenoh session factory (client/router, explicit endpoints, no multicast).
* :mod:`.topics`     — the one registry of key expressions and their QoS.
* :mod:`.codec`      — protobuf <-> ``services.core`` values, with validation (``DecodeError``).
* :mod:`.errors`     — service exceptions and ``Error`` reports.
* :mod:`.liveliness` — ``dgp/v1/alive/<service>/<instance>`` tokens, queries, health check.
* :mod:`.metrics`    — per-service Prometheus counters and stage histograms.
* :mod:`.loop`       — ``ServiceSpec``, the latest-only ``ServiceLoop``, ``Service``, ``run_service``.
* :mod:`.checkpoints` — atomic writes and the safetensors checkpoint layout (hash-checked).
* :mod:`.router`     — ``dgp serve router``; :mod:`.supervisor` — ``dgp up``.
"""
