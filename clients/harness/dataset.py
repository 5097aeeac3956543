"""Expert demonstrations on disk, and a loader that training streams from.

Layout of a data set folder (written by ``dgp collect``)::

    DIR/manifest.json            format version, simulator settings, camera, one entry per episode
    DIR/episodes/<name>.npz      one compressed archive per episode (written atomically)

Arrays of an episode archive, ``T`` steps at ``dt_s`` (0.05 s), index ``t`` = what the agent saw
at step ``t`` and what was done then:

==================  ==============  ===================================================
key                 shape, dtype    meaning
==================  ==============  ===================================================
``images``          (T,H,W,3) u8    front camera RGB (absent with ``--no-images``)
``ego_states``      (T,4) f64       ``[x_m, y_m, speed_mps, yaw_rad]`` (rear axle, world)
``ego_z_m``         (T,) f32        ground height under the rear axle [m]
``ego_pitch_rad``   (T,) f32        body pitch, positive nose down [rad]
``waypoints_xy_m``  (T,P,2) f32     route points ahead (P=20, 2 m apart), world frame
``target_speed_mps`` (T,) f32       speed the route asks for [m/s]
``sim_time_s``      (T,) f64        simulation time [s]
``expert_controls`` (T,3) f32       the clean expert command ``[throttle, brake, steer]`` (labels)
``applied_controls`` (T,3) f32      the command applied (expert + action noise)
``expert_goal_states`` (T,4) f64   optional (``dgp collect --goal-labels-every K``): at every
                                    K-th step, the state the expert reaches ``horizon_steps`` (the
                                    manifest entry's ``goal_labels``) later when it drives from a
                                    copy of that step's simulator; NaN elsewhere and where the copy's
                                    episode ended first (the goal-flow label of on-policy data)
``actors``          (T,A,7) f32     optional (data sets collected since format 1.1): the
                                    A=48 nearest NPC vehicles and pedestrians within 60 m,
                                    ``[x_m, y_m, yaw_rad, length_m, width_m, speed_mps, kind]``
                                    world frame, kind 1 vehicle / 2 pedestrian / 0 padding
                                    (:meth:`clients.sim.env.SimEnv.actor_boxes`; privileged
                                    ground truth for training labels only)
==================  ==============  ===================================================

Future trajectories are the episode's own later states: :func:`iter_samples` slices
``ego_states[t + 1 : t + 1 + horizon]`` rather than storing them twice. The goal of step ``t``
for goal-flow training is ``ego_states[t + horizon]`` in an expert-driven episode, and
``expert_goal_states[t]`` in an on-policy one (``iter_samples(..., goal_labels=True)``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from services.runtime.checkpoints import atomic_replace

__all__ = [
    "FORMAT_VERSION",
    "EPISODE_KEYS",
    "write_episode",
    "read_manifest",
    "write_manifest",
    "load_episode",
    "split_episodes",
    "expert_episodes",
    "goal_labelled_episodes",
    "Sample",
    "iter_samples",
    "iter_interleaved",
]

FORMAT_VERSION = 1
EPISODE_KEYS = (
    "ego_states",
    "ego_z_m",
    "ego_pitch_rad",
    "waypoints_xy_m",
    "target_speed_mps",
    "sim_time_s",
    "expert_controls",
    "applied_controls",
)
"""Arrays every episode archive has (``images`` too unless collected without images)."""


def write_episode(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write one episode archive atomically (temp file in the same folder, then rename)."""
    missing = [k for k in EPISODE_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"episode lacks arrays {missing}")
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"episode arrays differ in length: {lengths}")
    atomic_replace(path, lambda tmp: _savez(tmp, arrays))
    return path


def _savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
        np.savez_compressed(f, **arrays)


def write_manifest(root: Path, manifest: dict) -> None:
    from clients.harness.metrics import atomic_write_json

    atomic_write_json(Path(root) / "manifest.json", manifest)


def add_to_manifest(root: Path, entry: dict | None, town: str) -> dict:
    """Add one episode's ``entry`` (replacing an entry of the same name; None: add none) and its
    ``town`` to the manifest of ``root`` and return the manifest written.

    The manifest is re-read from disk under an exclusive ``flock`` on ``root/.manifest.lock``, so
    several ``dgp collect`` processes may fill one folder at once (two towns on two cores) without
    one overwriting the episodes another added since it started."""
    import fcntl

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            manifest = read_manifest(root) if (root / "manifest.json").exists() else None
            manifest = manifest or {"format_version": FORMAT_VERSION, "town": town, "episodes": []}
            manifest["towns"] = sorted({*manifest.get("towns", [manifest["town"]]), town})
            if entry is not None:
                manifest["episodes"] = [e for e in manifest["episodes"] if e["name"] != entry["name"]]
                manifest["episodes"].append(entry)
                manifest["episodes"].sort(key=lambda e: e["name"])
            write_manifest(root, manifest)
            return manifest
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def read_manifest(root: Path | str) -> dict:
    """The manifest of a data set; ``ValueError`` if absent or of another format version."""
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise ValueError(f"{root} is not a data set (no manifest.json; create one with `dgp collect`)")
    manifest = json.loads(path.read_text())
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format version {manifest.get('format_version')} (this build reads {FORMAT_VERSION})"
        )
    return manifest


def load_episode(root: Path | str, name: str, *, images: bool = True) -> dict[str, np.ndarray]:
    """All arrays of episode ``name`` (``images`` skipped when ``images=False``)."""
    with np.load(Path(root) / "episodes" / f"{name}.npz") as archive:
        return {k: archive[k] for k in archive.files if images or k != "images"}


def split_episodes(
    manifest: dict, holdout_fraction: float = 0.2, seed: int = 0
) -> tuple[list[str], list[str]]:
    """Split the episodes (not the frames) into ``(train, held_out)`` names, reproducibly.

    At least one episode is held out when there are two or more."""
    names = sorted(e["name"] for e in manifest["episodes"])
    if not names:
        raise ValueError("data set has no episodes")
    rng = np.random.default_rng(seed)
    order = [names[i] for i in rng.permutation(len(names))]
    n_hold = int(round(holdout_fraction * len(names)))
    if len(names) >= 2:
        n_hold = min(max(n_hold, 1), len(names) - 1)
    else:
        n_hold = 0
    return sorted(order[n_hold:]), sorted(order[:n_hold])


def expert_episodes(manifest: dict) -> tuple[dict, list[str]]:
    """``(manifest with only the expert-driven episodes, names of the others)``.

    An episode's ``driver`` (``dgp collect --driver``; absent in data sets collected before it
    existed, which the expert drove) says whose future its later states are. Training that
    imitates the episode's own future (goal flow: the goal of step ``t`` is ``ego_states[t +
    horizon]``) must see the expert's only; on-policy episodes (``driver: "dgp"``) carry valid
    labels for the rest (ground-truth actors, the expert's command at each state)."""
    keep = [e for e in manifest["episodes"] if e.get("driver", "expert") == "expert"]
    others = sorted(e["name"] for e in manifest["episodes"] if e.get("driver", "expert") != "expert")
    return {**manifest, "episodes": keep}, others


def goal_labelled_episodes(manifest: dict, horizon: int) -> list[str]:
    """Names of the episodes not driven by the expert that carry expert goal labels
    (``expert_goal_states``) at ``horizon`` steps: on-policy data a goal flow of that horizon can
    learn from (the DAgger aggregate)."""
    return sorted(
        e["name"]
        for e in manifest["episodes"]
        if e.get("driver", "expert") != "expert"
        and (e.get("goal_labels") or {}).get("horizon_steps") == horizon
    )


@dataclass(frozen=True)
class Sample:
    """One training example at step ``t`` of an episode.

    Attributes:
        episode, t: where it comes from.
        image, next_image: camera frames at ``t`` and ``t + 1`` (None without images).
        ego_state: ``(4,)`` state at ``t``; ``history``: ``(H, 4)`` states ``t - H + 1 .. t``
            (padded with the first state).
        waypoints_xy_m: ``(P, 2)`` route ahead at ``t``.
        target_speed_mps: route speed at ``t``.
        future_states: ``(horizon, 4)`` states ``t + 1 .. t + horizon``.
        goal_state: ``(4,)`` the state ``horizon`` steps ahead (= ``future_states[-1]``).
        expert_control, next_expert_control: ``(3,)`` labels at ``t`` and ``t + 1``.
        next_speed_mps: speed at ``t + 1``.
        last_control: ``(3,)`` the command applied at ``t - 1`` (``applied_controls[t - 1]``, what
            the observation's ``last_control`` carries live); zeros at ``t = 0``.
    """

    episode: str
    t: int
    image: np.ndarray | None
    next_image: np.ndarray | None
    ego_state: np.ndarray
    history: np.ndarray
    waypoints_xy_m: np.ndarray
    target_speed_mps: float
    future_states: np.ndarray
    goal_state: np.ndarray
    expert_control: np.ndarray
    next_expert_control: np.ndarray
    next_speed_mps: float
    last_control: np.ndarray


def _spaced(steps: np.ndarray, stride: int) -> np.ndarray:
    """The increasing ``steps`` thinned greedily so that kept ones are at least ``stride`` apart
    (labels every 6 steps with stride 6 keep all of them; with stride 12, every other)."""
    kept: list[int] = []
    for t in steps:
        if not kept or t - kept[-1] >= stride:
            kept.append(int(t))
    return np.asarray(kept, dtype=np.int64)


def iter_samples(
    root: Path | str,
    episodes: list[str] | None = None,
    *,
    horizon: int = 40,
    history: int = 10,
    images: bool = True,
    stride: int = 1,
    shuffle_seed: int | None = None,
    goal_labels: bool = False,
) -> Iterator[Sample]:
    """Stream samples episode by episode (one archive in memory at a time).

    Steps without ``horizon`` future states are skipped. With ``shuffle_seed`` the episode
    order and the step order within each episode are shuffled reproducibly. With
    ``goal_labels`` an episode that has ``expert_goal_states`` yields only its labelled steps
    (at least ``stride`` steps apart, up to the second-to-last step) with ``goal_state`` the label;
    their ``future_states`` are the episode's own (the driver's, up to ``horizon`` of them).
    """
    manifest = read_manifest(root)
    names = episodes if episodes is not None else sorted(e["name"] for e in manifest["episodes"])
    rng = np.random.default_rng(shuffle_seed) if shuffle_seed is not None else None
    if rng is not None:
        names = [names[i] for i in rng.permutation(len(names))]
    for name in names:
        ep = load_episode(root, name, images=images)
        states = ep["ego_states"]
        n = len(states)
        labels = ep.get("expert_goal_states") if goal_labels else None
        if labels is not None:
            labelled = np.flatnonzero(np.all(np.isfinite(labels), axis=1))
            steps = _spaced(labelled[labelled < n - 1], stride)
        else:
            steps = np.arange(0, n - horizon, stride)
        if rng is not None:
            steps = rng.permutation(steps)
        has_images = images and "images" in ep
        applied = ep["applied_controls"]
        no_control = np.zeros(3, dtype=applied.dtype)
        for t in steps:
            t = int(t)
            h0 = max(t - history + 1, 0)
            hist = states[h0 : t + 1]
            if len(hist) < history:
                hist = np.concatenate([np.repeat(hist[:1], history - len(hist), axis=0), hist])
            future = states[t + 1 : t + 1 + horizon]
            yield Sample(
                episode=name,
                t=t,
                image=ep["images"][t] if has_images else None,
                next_image=ep["images"][t + 1] if has_images else None,
                ego_state=states[t],
                history=hist,
                waypoints_xy_m=ep["waypoints_xy_m"][t],
                target_speed_mps=float(ep["target_speed_mps"][t]),
                future_states=future,
                goal_state=labels[t] if labels is not None else future[-1],
                expert_control=ep["expert_controls"][t],
                next_expert_control=ep["expert_controls"][t + 1],
                next_speed_mps=float(states[t + 1, 2]),
                last_control=applied[t - 1] if t > 0 else no_control,
            )


def iter_interleaved(
    root: Path | str,
    episodes: list[str],
    rng: np.random.Generator,
    *,
    mix_episodes: int = 16,
    horizon: int = 40,
    history: int = 10,
    images: bool = True,
    stride: int = 1,
) -> Iterator[Sample]:
    """One epoch of samples **interleaved across episodes**, for training minibatches.

    ``mix_episodes`` episodes are open at a time, each streaming its steps in a shuffled order
    (:func:`iter_samples` with a seed drawn from ``rng``). Every sample comes from a randomly
    chosen open episode; an exhausted one is replaced by the next in a shuffled order. Every
    step of every episode is yielded exactly once. Images are copies, so a sample kept in a
    shuffle buffer does not keep its whole decoded episode (~165 MB) alive.

    Streaming episode after episode would put one episode's frames (one lighting, one place) in
    every minibatch. Batch-norm statistics in training (per batch) and inference (running
    averages) would then differ by exactly the per-episode look the network learns to
    normalise away.
    """
    order = iter([episodes[i] for i in rng.permutation(len(episodes))])
    active: list[Iterator[Sample]] = []

    def open_next() -> None:
        name = next(order, None)
        if name is not None:
            seed = int(rng.integers(2**31))
            stream = iter_samples(
                root,
                [name],
                horizon=horizon,
                history=history,
                images=images,
                stride=stride,
                shuffle_seed=seed,
            )
            active.append(iter(stream))

    for _ in range(max(1, int(mix_episodes))):
        open_next()
    while active:
        i = int(rng.integers(len(active)))
        sample = next(active[i], None)
        if sample is None:
            active.pop(i)
            open_next()
            continue
        yield replace(
            sample,
            image=None if sample.image is None else sample.image.copy(),
            next_image=None if sample.next_image is None else sample.next_image.copy(),
        )
