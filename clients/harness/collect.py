"""``dgp collect``: expert demonstrations on the training town for the learned parts.

The privileged expert drives sampled ``town01`` routes. With ``--noise-std`` the *applied*
command gets temporally correlated noise (an Ornstein–Uhlenbeck process per channel,
``n' = -n / tau + sigma sqrt(2 / tau) xi``, stationary std ``sigma``) so the data shows
recoveries, while the *recorded label* stays the clean expert command. Format and loader:
:mod:`clients.harness.dataset`. Finished episodes are kept: a rerun resumes. A second training
town may be collected into the same folder: episode names carry their town
(``town01_hills_00007``) and the manifest's ``towns`` lists every town in it.

**On-policy data** (``--driver dgp``, the DAgger idea of Ross et al. 2011 and "learning by
cheating"): the learned DGP agent drives (in process, exactly as ``dgp trace`` drives it, the
shipped models and planner defaults), and the record keeps what a label needs at the states *it*
visits: the simulator's ground-truth ``actors`` (the occupancy network's labels) and the expert's
command at that state (``expert_controls``), while ``applied_controls`` is the agent's. Such
episodes may share a folder with demonstrations: each manifest entry says ``driver: "dgp"``; their own
future is the agent's, not an expert's, so goal-flow training does not imitate it
(:func:`clients.harness.dataset.expert_episodes`); instead every 6th step carries the expert's
goal label (``--goal-labels-every``: the state the expert reaches 40 steps later when it drives a
copy of the simulator from there, :func:`expert_goal_label`), which goal-flow training takes
with ``--on-policy`` (the DAgger aggregate). An expert demonstration never gets close to a
crossing pedestrian or a standing car; the learned agent does, which is what the near range of
the occupancy network lacks (models/README.md, "Eleventh round").

Examples::

    dgp collect --town town01 --episodes 40 --out data/town01
    dgp collect --town town01 --episodes 2 --max-steps 200 --out /tmp/tiny --noise-std 0
    dgp collect --town town01 --episodes 80 --out data/mix            # flat and sloping roads:
    dgp collect --town town01_hills --episodes 50 --out data/mix      # the occupancy network's data
    dgp collect --town town01 --episodes 120 --out data/gf-mix        # town01 and dense traffic:
    dgp collect --town town01_busy --episodes 60 --seed-start 200 --successes-only --out data/gf-mix
    dgp collect --driver dgp --town town01_busy --episodes 24 --seed-start 300 --out data/onpolicy
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.harness.dataset import EPISODE_KEYS, FORMAT_VERSION, add_to_manifest, write_episode

if TYPE_CHECKING:
    from clients.sim.env import SimEnv

__all__ = ["DRIVERS", "main", "collect_episode", "OrnsteinUhlenbeck"]

GOAL_LABEL_HORIZON_STEPS = 40
"""Horizon of the expert goal labels [steps]: the goal flow's (``dgp train goal-flow --horizon``)."""
DEFAULT_GOAL_LABELS_EVERY = 6
"""Goal labels on every this many steps of an on-policy episode (goal-flow training's stride)."""

DRIVERS = ("expert", "dgp")
"""Who drives a collected episode: the privileged expert, or the learned DGP agent (on-policy)."""


class OrnsteinUhlenbeck:
    """Exact discretisation of an OU process with stationary std ``sigma`` and time constant
    ``tau_s``: ``n_{k+1} = a n_k + sigma sqrt(1 - a^2) xi``, ``a = exp(-dt / tau)``."""

    def __init__(self, sigma: float, tau_s: float, dt_s: float, dims: int, rng: np.random.Generator) -> None:
        self.sigma = sigma
        self.a = math.exp(-dt_s / tau_s)
        self.rng = rng
        self.state = np.zeros(dims)

    def __call__(self) -> np.ndarray:
        self.state = self.a * self.state + self.sigma * math.sqrt(1 - self.a**2) * self.rng.standard_normal(
            len(self.state)
        )
        return self.state


def expert_goal_label(env: SimEnv, horizon_steps: int) -> np.ndarray:
    """The state ``[x_m, y_m, speed_mps, yaw_rad]`` the expert reaches ``horizon_steps`` steps
    from ``env``'s current state, driving a copy of the simulator (``env`` is not touched; the
    copy does not render); NaN when the copy's episode ends within those steps. For an episode
    the expert drives without noise this is exactly ``ego_states[t + horizon_steps]``: the
    goal-flow label of step ``t``, now also for states the expert would not have visited."""
    from clients.sim.expert import Expert

    twin = copy.deepcopy(env)
    twin.render = False
    expert = Expert(twin, noise_std=0.0)
    obs = None
    for _ in range(horizon_steps):
        obs, info = twin.step(expert.act(obs))
        if info.done:
            return np.full(4, np.nan)
    assert obs is not None
    return obs.ego.as_array()


ROW_KEYS = ("images", *EPISODE_KEYS, "actors")
"""The per-step arrays of a collected episode (the dataset format), in the order they are written."""


def _perturbed(clean: Any, n_steer: float, n_long: float) -> Any:
    """The expert's command with action noise: ``n_long`` on ``throttle - brake`` (split back
    into throttle and brake) and ``n_steer`` on the steer, each clipped to its range."""
    from services.core.types import NormalisedControl

    longitudinal = clean.throttle - clean.brake + n_long
    return NormalisedControl(
        throttle=float(np.clip(longitudinal, 0.0, 1.0)),
        brake=float(np.clip(-longitudinal, 0.0, 1.0)),
        steer=float(np.clip(clean.steer + n_steer, -1.0, 1.0)),
    )


def _record(rows: dict[str, list], obs: Any, actors: Any, clean: Any, applied: Any, images: bool) -> None:
    """Append one step (the observation, the actors' boxes, both commands) to ``rows``."""
    if images:
        rows["images"].append(obs.image)
    rows["ego_states"].append(obs.ego.as_array())
    rows["ego_z_m"].append(obs.ego_z_m)
    rows["ego_pitch_rad"].append(obs.ego_pitch_rad)
    rows["waypoints_xy_m"].append(obs.waypoints_xy_m)
    rows["target_speed_mps"].append(obs.target_speed_mps)
    rows["sim_time_s"].append(obs.sim_time_s)
    rows["expert_controls"].append((clean.throttle, clean.brake, clean.steer))
    rows["applied_controls"].append((applied.throttle, applied.brake, applied.steer))
    rows["actors"].append(actors)


def collect_episode(
    town: str,
    route_seed: int,
    *,
    images: bool = True,
    noise_std: float = 0.0,
    noise_tau_s: float = 0.6,
    max_steps: int | None = None,
    driver: str = "expert",
    goal_labels_every: int = 0,
    goal_label_horizon: int = GOAL_LABEL_HORIZON_STEPS,
) -> tuple[dict[str, np.ndarray], dict]:
    """Drive one episode with the expert (``driver="expert"``) or the learned DGP agent
    (``"dgp"``: the expert still labels every state, the agent's command is applied, no action
    noise); returns ``(arrays, info)`` (see the dataset format). With ``goal_labels_every = K >
    0`` every K-th step also gets :func:`expert_goal_label` at ``goal_label_horizon`` steps
    (``expert_goal_states``)."""
    from clients.sim.env import SimEnv
    from clients.sim.expert import Expert

    if driver not in DRIVERS:
        raise ValueError(f"driver must be one of {DRIVERS}, got {driver!r}")
    if driver == "dgp" and not images:
        raise ValueError("the dgp driver needs images (its perception reads the camera)")
    env = SimEnv(town, route_seed, route_seed, render=images, max_steps=max_steps)
    obs = env.reset()
    expert = Expert(env, noise_std=0.0)
    agent = None
    if driver == "dgp":
        from clients.harness.trace import InProcessAgent

        agent = InProcessAgent()
    noise = OrnsteinUhlenbeck(noise_std, noise_tau_s, env.dt_s, 2, np.random.default_rng(route_seed + 7919))
    rows: dict[str, list] = {k: [] for k in ROW_KEYS}
    labels: list[np.ndarray] = []
    info = None
    while True:
        clean = expert.act(obs)
        applied = clean
        if agent is not None:
            applied = agent.act(obs).control
        elif noise_std > 0:
            applied = _perturbed(clean, *noise())
        _record(rows, obs, env.actor_boxes(), clean, applied, images)
        if goal_labels_every > 0:
            due = obs.step % goal_labels_every == 0
            labels.append(expert_goal_label(env, goal_label_horizon) if due else np.full(4, np.nan))
        obs, info = env.step(applied)
        if info.done:
            break
    dtypes = {"images": np.uint8, "ego_states": np.float64, "sim_time_s": np.float64}
    arrays = {k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in rows.items() if v}
    if labels:
        arrays["expert_goal_states"] = np.asarray(labels, dtype=np.float64)
    meta = {
        "termination": info.reason,
        "steps": len(rows["ego_states"]),
        "distance_m": float(info.distance_m),
        "collisions": int(info.collisions),
        "lane_invasions": int(info.lane_invasions),
        "camera": asdict(env.camera),
        "dt_s": env.dt_s,
        "driver": driver,
    }
    if goal_labels_every > 0:
        meta["goal_labels"] = {"every": goal_labels_every, "horizon_steps": goal_label_horizon}
    return arrays, meta


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="dgp collect",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--town", default="town01", help="training town (default town01)")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes (sampled routes)")
    p.add_argument("--out", type=Path, required=True, help="data set folder")
    p.add_argument(
        "--seed-start", type=int, default=0, help="seed of the first route (route i uses seed start+i)"
    )
    p.add_argument(
        "--noise-std", type=float, default=0.1, help="action-noise std on the applied command (0: none)"
    )
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default 1500)")
    p.add_argument("--no-images", action="store_true", help="skip the camera (state-only data, much faster)")
    p.add_argument(
        "--successes-only",
        action="store_true",
        help="keep only the episodes the expert finished (drop its timeouts and collisions: a "
        "demonstration that deadlocks teaches standing still)",
    )
    p.add_argument(
        "--driver",
        choices=DRIVERS,
        default="expert",
        help="who drives: the privileged expert (demonstrations), or the learned DGP agent "
        "(on-policy data: ground-truth actors and the expert's command at the states the agent "
        "visits, and the expert's goal every --goal-labels-every steps; no action noise; for the "
        "occupancy network and `dgp train goal-flow --on-policy`). Several collects may fill one "
        "--out folder at once (the manifest is updated under a lock)",
    )
    p.add_argument(
        "--goal-labels-every",
        type=int,
        default=None,
        help="every K-th step also gets the expert's goal label: the state the expert reaches "
        "--goal-label-horizon steps later driving a copy of the simulator from there "
        f"(default {DEFAULT_GOAL_LABELS_EVERY} with --driver dgp, 0 = none with the expert, whose "
        "own future is its label)",
    )
    p.add_argument(
        "--goal-label-horizon",
        type=int,
        default=GOAL_LABEL_HORIZON_STEPS,
        help=f"steps ahead of the goal labels (default {GOAL_LABEL_HORIZON_STEPS}, the goal flow's --horizon)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    if args.noise_std < 0:
        p.error("--noise-std must be >= 0")
    if args.goal_labels_every is None:
        args.goal_labels_every = DEFAULT_GOAL_LABELS_EVERY if args.driver == "dgp" else 0
    if args.goal_labels_every < 0 or args.goal_label_horizon < 1:
        p.error("--goal-labels-every must be >= 0 and --goal-label-horizon >= 1")
    if args.driver == "dgp" and args.no_images:
        p.error("--driver dgp needs the camera (the agent sees only its observation): drop --no-images")
    if args.driver == "dgp" and args.successes_only:
        p.error("--successes-only keeps expert demonstrations; on-policy data keeps its failures")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    from tqdm import tqdm

    from clients.sim.suites import SUITES

    if args.town not in SUITES:
        print(f"dgp collect: unknown town {args.town!r}", file=sys.stderr)
        return 2
    out: Path = args.out
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else None
    if manifest is not None and manifest.get("format_version") != FORMAT_VERSION:
        print(
            f"dgp collect: {out} holds format {manifest.get('format_version')}, not {FORMAT_VERSION}",
            file=sys.stderr,
        )
        return 2
    manifest = manifest or {"format_version": FORMAT_VERSION, "town": args.town, "episodes": []}
    # a second town may join the folder (a mixed training set); each episode's name carries its town
    manifest["towns"] = sorted({*manifest.get("towns", [manifest["town"]]), args.town})
    done = {e["name"] for e in manifest["episodes"]}
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    bar = tqdm(seeds, unit="ep", disable=args.quiet, dynamic_ncols=True)
    dropped: list[str] = []
    for seed in bar:
        name = f"{args.town}_{seed:05d}"
        if name in done and (out / "episodes" / f"{name}.npz").exists():
            continue
        bar.set_description(name)
        arrays, meta = collect_episode(
            args.town,
            seed,
            images=not args.no_images,
            noise_std=args.noise_std if args.driver == "expert" else 0.0,
            max_steps=args.max_steps,
            driver=args.driver,
            goal_labels_every=args.goal_labels_every,
            goal_label_horizon=args.goal_label_horizon,
        )
        if args.successes_only and meta["termination"] != "success":
            dropped.append(f"{name} ({meta['termination']})")
            continue
        write_episode(out / "episodes" / f"{name}.npz", arrays)
        entry = {
            "name": name,
            "route_seed": seed,
            "noise_std": args.noise_std if args.driver == "expert" else 0.0,
            "images": not args.no_images,
            **meta,
        }
        # re-read under a lock: other collects may share `out`
        manifest = add_to_manifest(out, entry, args.town)
        bar.set_postfix(steps=meta["steps"], end=meta["termination"])
    if dropped:
        manifest = add_to_manifest(out, None, args.town)  # the towns list, even if every episode was dropped
        print(f"dgp collect: dropped {len(dropped)} the expert did not finish: {', '.join(dropped)}")
    frames = sum(e["steps"] for e in manifest["episodes"])
    print(f"dgp collect: {len(manifest['episodes'])} episodes, {frames} frames in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
