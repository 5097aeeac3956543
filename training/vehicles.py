"""``dgp train vehicles``: the image vehicle detector (:class:`~services.perception.vehicles.VehicleNet`).

The same data, training and evaluation as ``dgp train pedestrians`` (:mod:`training.pedestrians`,
whose flags it takes) with ``--target vehicles``: the label of a vehicle is the point of its
footprint nearest the camera, and ``--out`` defaults to ``models/vehicles.safetensors``.

Example::

    dgp train vehicles --data data/peds --steps 6000 --max-frames 24000 --threads 2
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from training import pedestrians

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; flags after the defaults win (argparse keeps the last value)."""
    given = list(sys.argv[1:] if argv is None else argv)
    defaults = ["--target", "vehicles", "--out", "models/vehicles.safetensors"]
    return pedestrians.main([*defaults, *given], prog="dgp train vehicles")


if __name__ == "__main__":
    raise SystemExit(main())
