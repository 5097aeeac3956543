"""HTTP client of the DGP gateway (nothing is imported eagerly).

* :mod:`.client` — :class:`~clients.http.client.GatewayClient` (typed, httpx), the response
  dataclasses and :func:`~clients.http.client.load_waypoints`.
* :mod:`.cli`    — ``dgp predict-goals --image F --waypoints F [--speed] [--num-goals] [--plan] ...``.
"""

__all__: list[str] = []
