"""How predictable is the next steering command without the image? An analysis probe.

``python -m training.probe_steer --data data/town01 [--stride 4] [--steps 3000]``

It fits small MLPs (2 x 128, Adam, batch 256) on the training episodes, with the same episode
split as ``dgp train perception``. Each maps non-image features to the expert's next steering
command ``next_expert_control[2]``. Two feature sets are compared:

* ``route+speeds``: :func:`services.perception.waypoints.route_vector` (10 points / 20 m) plus
  ``v / 10`` and ``v_ref / 10``, i.e. the perception model's exact state vector;
* ``route+speeds+history``: the same, plus the last 5 yaw rates [rad/s] and accelerations / 5
  from the ego history.

It prints each set's held-out MAE next to the "repeat the current command" baseline. The
perception model cannot do better than these features allow, so this bounds what its steering
head can reach from geometry alone.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

__all__ = ["main"]


def _features(data: str, episodes: list[str], stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from clients.harness.dataset import iter_samples
    from services.perception.waypoints import route_vector, waypoints_to_vehicle

    x, y, rep = [], [], []
    for s in iter_samples(data, episodes, horizon=1, history=6, images=False, stride=stride):
        wp = waypoints_to_vehicle(s.waypoints_xy_m[None], s.ego_state[None, :2], s.ego_state[None, 3]).float()
        h = s.history
        yaw_rate = np.diff(np.unwrap(h[:, 3])) / 0.05
        accel = np.diff(h[:, 2]) / 0.05
        speeds = [s.ego_state[2] / 10.0, s.target_speed_mps / 10.0]
        x.append(np.concatenate([route_vector(wp, 10)[0].numpy(), speeds, yaw_rate, accel / 5.0]))
        y.append(s.next_expert_control[2])
        rep.append(s.expert_control[2])
    return np.asarray(x, np.float32), np.asarray(y, np.float32), np.asarray(rep, np.float32)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the held-out next-steering MAE of each feature set and of the repeat baseline."""
    p = argparse.ArgumentParser(prog="python -m training.probe_steer", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dgp collect folder")
    p.add_argument("--stride", type=int, default=4, help="use every stride-th step")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps per MLP")
    args = p.parse_args(argv)

    import torch

    from clients.harness.dataset import read_manifest, split_episodes

    torch.manual_seed(0)
    train_eps, held_eps = split_episodes(read_manifest(args.data), 0.2, 0)
    xtr, ytr, _ = _features(args.data, train_eps, args.stride)
    xho, yho, rho = _features(args.data, held_eps, args.stride)
    print(f"frames: {len(xtr)} training, {len(xho)} held-out")
    print(f"repeat the current command: held-out MAE {float(np.abs(rho - yho).mean()):.4f}")
    for name, cols in (("route+speeds", slice(0, 22)), ("route+speeds+history", slice(None))):
        xt, yt = torch.tensor(xtr[:, cols]), torch.tensor(ytr)
        width = xt.shape[1]
        net = torch.nn.Sequential(
            torch.nn.Linear(width, 128),
            torch.nn.ReLU(),
            torch.nn.Linear(128, 128),
            torch.nn.ReLU(),
            torch.nn.Linear(128, 1),
        )
        opt = torch.optim.Adam(net.parameters(), 1e-3)
        for _ in range(args.steps):
            i = torch.randint(0, len(xt), (256,))
            loss = (net(xt[i])[:, 0] - yt[i]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = net(torch.tensor(xho[:, cols]))[:, 0].numpy()
        print(f"{name}: held-out MAE {float(np.abs(pred - yho).mean()):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
