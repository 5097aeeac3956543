"""How predictable are the next steering command and speed without the image? An analysis probe.

``python -m training.probe_steer --data data/town01 [--stride 2] [--steps 15000]``

It fits small MLPs (2 x 256, Adam with cosine decay, batch 256, standardised inputs) on the
training episodes, with the same episode split as ``dgp train perception``. Each maps
non-image features to the expert's next steering command ``next_expert_control[2]`` (and, in a
second fit, to the next speed as a residual on the current one). The feature sets:

* ``route vector + speeds``: the encoder's state vector (:func:`route_vector`: 10 points / 20 m,
  ``v / 10``, ``v_ref / 10``);
* ``geometry + speeds``: the decoder's dynamics context ``q``
  (:meth:`PerceptionNet.dynamics_context`) without the last command and the ego history;
* ``+ last command``: with ``Observation.last_control`` (the command applied at ``t - 1``);
* ``+ ego history``: also with the ego history's heading and speed changes;
* ``full q``: also with the route vector.

It prints each set's held-out MAE next to the "repeat the current value" baselines. This bounds
what the decoder's heads can reach from the context alone, and shows what each input adds.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

__all__ = ["main"]


def _features(data: str, episodes: list[str], stride: int) -> dict[str, np.ndarray]:
    import torch

    from clients.harness.dataset import iter_samples
    from services.perception.model import PerceptionConfig, PerceptionNet
    from services.perception.waypoints import route_vector, waypoints_to_vehicle
    from training.perception import SAMPLE_HISTORY

    net = PerceptionNet(PerceptionConfig(), load_pretrained=False)
    samples = list(
        iter_samples(data, episodes, horizon=1, history=SAMPLE_HISTORY, images=False, stride=stride)
    )
    if not samples:
        raise ValueError(f"no samples in {data} for episodes {episodes}")
    ego = np.stack([s.ego_state for s in samples]).astype(np.float64)
    wp = waypoints_to_vehicle(np.stack([s.waypoints_xy_m for s in samples]), ego[:, :2], ego[:, 3]).float()
    speed = torch.tensor(ego[:, 2], dtype=torch.float32)
    target = torch.tensor([s.target_speed_mps for s in samples], dtype=torch.float32)
    q = net.dynamics_context(
        wp,
        speed,
        target,
        torch.from_numpy(np.stack([s.last_control for s in samples]).astype(np.float32)),
        torch.from_numpy(np.stack([s.history for s in samples])),
    )
    state = torch.cat([route_vector(wp, 10), speed[:, None] / 10.0, target[:, None] / 10.0], dim=1)
    return {
        "state": state.numpy(),
        "q": q.numpy(),
        "next_steer": np.array([s.next_expert_control[2] for s in samples], np.float32),
        "steer": np.array([s.expert_control[2] for s in samples], np.float32),
        "next_speed": np.array([s.next_speed_mps for s in samples], np.float32),
        "speed": ego[:, 2].astype(np.float32),
    }


def _fit(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, steps: int) -> np.ndarray:
    import torch

    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt, yt = torch.tensor((x_train - mu) / sd), torch.tensor(y_train)
    net = torch.nn.Sequential(
        torch.nn.Linear(xt.shape[1], 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 1),
    )
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    scale = float(yt.std()) + 1e-6
    for _ in range(steps):
        i = torch.randint(0, len(xt), (256,))
        loss = ((net(xt[i])[:, 0] - yt[i]) / scale).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return net(torch.tensor((x_test - mu) / sd))[:, 0].numpy()


def main(argv: Sequence[str] | None = None) -> int:
    """Print the held-out next-steering and next-speed MAE of each feature set and the baselines."""
    p = argparse.ArgumentParser(prog="python -m training.probe_steer", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dgp collect folder")
    p.add_argument("--stride", type=int, default=2, help="use every stride-th training step")
    p.add_argument("--test-stride", type=int, default=4, help="use every n-th held-out step")
    p.add_argument("--steps", type=int, default=15000, help="Adam steps per MLP")
    args = p.parse_args(argv)

    import torch

    from clients.harness.dataset import read_manifest, split_episodes
    from services.perception.model import PerceptionConfig

    torch.manual_seed(0)
    cfg = PerceptionConfig()
    train_eps, held_eps = split_episodes(read_manifest(args.data), 0.2, 0)
    tr = _features(args.data, train_eps, args.stride)
    ho = _features(args.data, held_eps, args.test_stride)
    print(f"frames: {len(tr['q'])} training, {len(ho['q'])} held-out")
    print(
        f"repeat the current value: steer MAE {float(np.abs(ho['steer'] - ho['next_steer']).mean()):.4f}, "
        f"speed MAE {float(np.abs(ho['speed'] - ho['next_speed']).mean()):.4f} m/s"
    )
    k = cfg.context_history
    geometry = list(range(4 + 2 * k, cfg.context_dim - 2 * cfg.context_route_points))
    sets = {
        "route vector + speeds": ("state", slice(None)),
        "geometry + speeds": ("q", [0, 1, *geometry]),
        "+ last command": ("q", [0, 1, 2, 3, *geometry]),
        "+ ego history (the shipped q without its route vector)": ("q", list(range(0, geometry[-1] + 1))),
        "full q (+ route vector)": ("q", slice(None)),
    }
    for name, (key, cols) in sets.items():
        xtr, xho = tr[key][:, cols], ho[key][:, cols]
        steer = _fit(xtr, tr["next_steer"], xho, args.steps)
        dv = _fit(xtr, tr["next_speed"] - tr["speed"], xho, args.steps)
        print(
            f"{name}: steer MAE {float(np.abs(steer - ho['next_steer']).mean()):.4f}, "
            f"speed MAE {float(np.abs(ho['speed'] + dv - ho['next_speed']).mean()):.4f} m/s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
