"""``dgp predict-goals``: ask the HTTP gateway for goal hypotheses (and a plan) for one image.

    dgp predict-goals --image frame.png --waypoints route.csv --speed 5 --num-goals 8 --plan

``--waypoints``: a JSON list of ``[x, y]`` pairs (or ``{"waypoints": [...]}``), or two columns per
line (CSV or whitespace), in the vehicle frame unless ``--pose X Y YAW`` says where the ego is.
Prints a table of goals (most likely first), the plan's first command and the timings, or the
raw JSON answer with ``--json``. Exit status: 0 ok, 1 the gateway refused or failed, 2 bad
arguments or files.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

__all__ = ["build_parser", "main", "format_prediction"]


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``dgp predict-goals``."""
    p = argparse.ArgumentParser(
        prog="dgp predict-goals",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="environment: DGP_GATEWAY_URL (default http://127.0.0.1:8080), DGP_GATEWAY_API_KEY",
    )
    p.add_argument("--image", required=True, type=Path, help="PNG or JPEG file of the front camera")
    p.add_argument("--waypoints", required=True, type=Path, help="route file: JSON [[x, y], ...] or CSV")
    p.add_argument("--speed", type=float, default=0.0, help="ego speed [m/s] (default 0)")
    p.add_argument("--target-speed", type=float, default=None, help="speed the route asks for [m/s]")
    p.add_argument("--num-goals", type=int, default=None, help="goals K (default: the gateway's)")
    p.add_argument("--plan", action="store_true", help="also plan a trajectory with the MPC")
    p.add_argument(
        "--camera", type=Path, default=None, help="JSON file of the camera info (default: simulator's)"
    )
    p.add_argument(
        "--pose",
        type=float,
        nargs=3,
        metavar=("X_M", "Y_M", "YAW_RAD"),
        default=None,
        help="ego pose in the waypoints' frame (default 0 0 0: waypoints in the vehicle frame)",
    )
    p.add_argument("--url", default=os.environ.get("DGP_GATEWAY_URL", "http://127.0.0.1:8080"))
    p.add_argument(
        "--api-key",
        default=os.environ.get("DGP_GATEWAY_API_KEY") or None,
        help="the gateway's API key (default: $DGP_GATEWAY_API_KEY, else the key file a local "
        "gateway keeps, ~/.config/dgp/gateway-api-key)",
    )
    p.add_argument("--multipart", action="store_true", help="upload the file as multipart/form-data")
    p.add_argument("--timeout", type=float, default=10.0, help="request timeout [s] (default 10)")
    p.add_argument("--json", action="store_true", help="print the gateway's JSON answer")
    return p


def format_prediction(pred: object) -> str:
    """A human-readable summary of a :class:`~clients.http.client.Prediction`."""
    from clients.http.client import Prediction

    assert isinstance(pred, Prediction)
    versions = ", ".join(f"{k} {v}" for k, v in pred.model_version.items())
    lines = [
        f"{len(pred.goals)} goals, horizon {pred.horizon_s:.2f} s ({versions}); request {pred.request_id}"
    ]
    lines.append(
        f"{'#':>3} {'s_m':>8} {'d_m':>7} {'v_mps':>7} {'dyaw':>7} {'x_m':>8} {'y_m':>8} {'yaw':>7} {'log_p':>8}"
    )
    for i, g in enumerate(pred.goals):
        lines.append(
            f"{i:>3} {g.s_m:8.2f} {g.d_m:7.2f} {g.speed_mps:7.2f} {g.dyaw_rad:7.3f} "
            f"{g.x_m:8.2f} {g.y_m:8.2f} {g.yaw_rad:7.3f} {g.log_prob:8.2f}"
        )
    if pred.plan is not None:
        c = pred.plan.control
        admissible = sum(cand.admissible for cand in pred.plan.candidates)
        lines.append(
            f"plan: candidate {pred.plan.chosen} of {len(pred.plan.candidates)} ({admissible} admissible), "
            f"{pred.plan.iterations} iterations, converged {pred.plan.converged}; first command "
            f"throttle {c.throttle:.3f} brake {c.brake:.3f} steer {c.steer:+.3f} "
            f"({c.accel_mps2:+.2f} m/s^2, {c.steer_rad:+.3f} rad)"
        )
    lines.append("timings: " + ", ".join(f"{k} {v:.1f} ms" for k, v in pred.timings_ms.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``dgp predict-goals``; returns the exit status."""
    args = build_parser().parse_args(argv)
    from clients.http.client import GatewayClient, GatewayError, load_waypoints

    try:
        waypoints = load_waypoints(args.waypoints)
        image = args.image.read_bytes()
        camera = json.loads(args.camera.read_text()) if args.camera is not None else None
    except (OSError, ValueError) as exc:
        print(f"dgp predict-goals: {exc}", file=sys.stderr)
        return 2
    try:
        api_key = args.api_key
        if api_key is None:
            from services.runtime.api_key_file import default_api_key_path, read_api_key_file

            api_key = read_api_key_file(default_api_key_path())
        with GatewayClient(args.url, api_key=api_key, timeout_s=args.timeout) as client:
            pred = client.predict_goals(
                image,
                waypoints,
                args.speed,
                multipart=args.multipart,
                num_goals=args.num_goals,
                plan=args.plan,
                target_speed_mps=args.target_speed,
                camera=camera,
                ego_pose=tuple(args.pose) if args.pose is not None else None,
            )
    except GatewayError as exc:
        print(f"dgp predict-goals: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # e.g. a camera file with unknown fields
        print(f"dgp predict-goals: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(pred.raw, indent=2) if args.json else format_prediction(pred))
    return 0


if __name__ == "__main__":
    sys.exit(main())
