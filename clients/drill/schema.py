"""Schema drill: schemathesis generates requests from the gateway's own OpenAPI document for
every operation and sends them to the running gateway.

Claims, per operation: no 5xx that the operation does not document (a 502/503/504 is
documented: a service down or slow), every 4xx/5xx answer in the error envelope
``{"error": {"code", "message"}}``, and every answer conforming to the schema's documented
responses (schemathesis's ``status_code_conformance``, ``content_type_conformance`` and
``response_schema_conformance``).
"""

from __future__ import annotations

import time
from typing import Any

from clients.drill.report import DrillReport

__all__ = ["run_schema"]


def run_schema(
    url: str, *, api_key: str | None = None, max_examples: int = 100, seed: int = 0
) -> DrillReport:
    """Run the drill against the gateway at ``url`` (module docstring)."""
    import schemathesis

    headers = {"X-API-Key": api_key} if api_key else {}
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json", headers=headers)
    report = DrillReport("schema")
    for result in schema.get_all_operations():
        _drill_operation(result.ok(), url, headers, max_examples, seed, report)
    return report


def _drill_operation(
    op: Any, url: str, headers: dict[str, str], max_examples: int, seed: int, report: DrillReport
) -> None:
    """Generate and send ``max_examples`` requests of one operation; add its claims to ``report``."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hypothesis_seed
    from schemathesis import checks as st_checks

    conformance = [
        st_checks.status_code_conformance,
        st_checks.content_type_conformance,
        st_checks.response_schema_conformance,
    ]
    label = f"{op.method.upper()} {op.path}"
    documented = {str(code) for code in op.definition.raw.get("responses", {})}
    counts: dict[str, int] = {}
    bad_5xx: list[str] = []
    bad_envelope: list[str] = []
    nonconforming: list[str] = []

    @hypothesis_seed(seed)
    @settings(
        max_examples=max_examples,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=op.as_strategy())
    def check(case: Any) -> None:
        response = case.call(base_url=url, headers=headers, timeout=30)
        status = response.status_code
        counts[str(status)] = counts.get(str(status), 0) + 1
        if status >= 500 and str(status) not in documented and "5XX" not in documented:
            bad_5xx.append(f"{status}: {response.text[:120]}")
        if status >= 400:
            try:
                err = response.json()["error"]
                ok = isinstance(err.get("code"), str) and isinstance(err.get("message"), str)
            except (ValueError, KeyError, TypeError, AttributeError):
                ok = False
            if not ok:
                bad_envelope.append(f"{status}: {response.text[:120]}")
        try:
            case.validate_response(response, checks=conformance)
        except Exception as exc:  # schemathesis raises its own failure types
            if len(nonconforming) < 5:
                nonconforming.append(f"{status}: {str(exc).strip().splitlines()[0][:160]}")

    t0 = time.perf_counter()
    check()
    wall = time.perf_counter() - t0
    total = sum(counts.values())
    report.tried.append(
        f"{label}: {total} generated requests in {wall:.1f} s, statuses {dict(sorted(counts.items()))}"
    )
    report.figures[label] = {"requests": total, "statuses": counts, "wall_s": round(wall, 2)}
    report.check(f"{label}: no undocumented 5xx", not bad_5xx, "; ".join(bad_5xx[:3]) or f"{total} requests")
    report.check(
        f"{label}: every error in the error envelope", not bad_envelope, "; ".join(bad_envelope[:3]) or "all"
    )
    report.check(
        f"{label}: every answer conforms to the documented responses",
        not nonconforming,
        "; ".join(nonconforming[:3]) or "all",
    )
