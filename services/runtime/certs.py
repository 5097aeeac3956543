"""``dgp certs``: make the local certificate authority and the role certificates of the secured
bus (:mod:`services.runtime.security`).

    dgp certs                          # into ~/.config/dgp/certs (kept: an existing CA is reused)
    dgp certs --out certs --host router --host 10.0.0.5
    dgp certs --force                  # a new CA and new certificates for every role
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Make the certificates; returns 0, or 2 when the folder cannot be written."""
    from services.runtime.security import ROLES, default_certs_dir, make_certs

    p = argparse.ArgumentParser(
        prog="dgp certs",
        description="Make a local CA and one certificate per role (router, services, harness, "
        "supervisor, drill) for the secured bus, plus the router's access-control list.",
        epilog=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=None, help=f"folder (default {default_certs_dir()})")
    p.add_argument(
        "--host",
        action="append",
        default=None,
        help="a name or address the router is reached by, repeatable (default localhost, 127.0.0.1, router)",
    )
    p.add_argument("--days", type=int, default=365, help="validity of the role certificates (default 365)")
    p.add_argument("--force", action="store_true", help="a new CA and new certificates for every role")
    p.add_argument(
        "--ca-dir",
        type=Path,
        default=None,
        help="keep the CA's key here instead of in --out (compose: --out is shared with every container)",
    )
    p.add_argument(
        "--group-readable",
        action="store_true",
        help="keys mode 0640 (containers that share the group), not 0600",
    )
    p.add_argument(
        "--router-listen",
        default="tls/0.0.0.0:7447",
        help="the listen endpoint written into router.json5 (default tls/0.0.0.0:7447)",
    )
    args = p.parse_args(argv)
    out = args.out or default_certs_dir()
    hosts = args.host or ["localhost", "127.0.0.1", "router"]
    try:
        written = make_certs(
            out,
            hosts=hosts,
            days=args.days,
            force=args.force,
            ca_dir=args.ca_dir,
            group_readable=args.group_readable,
            router_listen=args.router_listen,
        )
    except OSError as exc:
        print(f"dgp certs: cannot write {out}: {exc}", file=sys.stderr)
        return 2
    made = sorted(
        w.name if w.parent == out else str(w)
        for w in written
        if w.name not in ("router-acl.json5", "router.json5")
    )
    print(f"dgp certs: {out}: {', '.join(made) if made else 'all certificates already there'}")
    print(f"  roles: {', '.join(ROLES)}; router configuration (official zenoh image): {out / 'router.json5'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
