r"""Obstacle occupancy from the camera: a head on perception's bird's-eye-view features.

The head reads the top-down features ``h (B, C_f, X, Y)`` that the perception front end and
its orthographic feature transform already compute for the embedding
(:meth:`PerceptionNet.bev_features`; the perception weights stay frozen) and predicts, per BEV
cell and time channel ``c``, the logit of "a vehicle or pedestrian covers this cell at
``times_s[c]`` after the observation" (:class:`services.core.occupancy.OccupancySpec`; the
default spec is the BEV grid itself at 0, 0.5, 1, 1.5 and 2 s). Architecture: 2 x 2 average
pooling of ``h`` (1 m cells, 40 x 40: :meth:`OccupancyHead.pool`), then (:meth:`OccupancyHead.decode`)
batch norm, a 1x1 convolution to ``hidden`` channels, three residual 3x3 blocks with dilation
1, 2 and 4 (a receptive field of ~30 m at 1 m cells, enough to see a whole car and its lane),
a 1x1 convolution to the ``C`` channels and bilinear upsampling back to ``X x Y``. It costs a
few milliseconds on one CPU core, beside the ~20-40 ms of the front end it shares.

Training (``dgp train occupancy``, :mod:`training.occupancy`): binary cross-entropy against
the simulator's ground-truth boxes at ``t + times_s`` rasterised in the vehicle frame of ``t``
(:func:`services.core.occupancy.rasterize_boxes`). The future channels are therefore the
expected future occupancy given one frame; they blur where motion is uncertain.

The head is saved in its own safetensors checkpoint (format ``dgp.occupancy``) keyed to the
perception model whose features it reads (metadata ``perception_model_version``): a head on
another perception version is refused at load time by the runtime.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

from torch import Tensor, nn
from torch.nn import functional as F

from services.core.occupancy import OccupancySpec
from services.runtime import checkpoints

__all__ = ["CHECKPOINT_FORMAT", "OccupancyHead", "OccupancyHeadConfig", "read_occupancy_info"]

CHECKPOINT_FORMAT = "dgp.occupancy"
CHECKPOINT_FORMAT_VERSION = "1"
_VERSION_PREFIX = "occupancy"


@dataclass(frozen=True)
class OccupancyHeadConfig:
    """Shape of an :class:`OccupancyHead`.

    Attributes:
        in_channels: ``C_f``, channels of perception's BEV features.
        hidden: channels of the head's blocks.
        times_s: the time channels [s] (with the BEV grid they make the :class:`OccupancySpec`).
        x_min_m, x_max_m, y_min_m, y_max_m, resolution_m: the BEV grid (perception's).
    """

    in_channels: int
    hidden: int = 32
    times_s: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    x_min_m: float = 0.0
    x_max_m: float = 40.0
    y_min_m: float = -20.0
    y_max_m: float = 20.0
    resolution_m: float = 0.5

    @property
    def spec(self) -> OccupancySpec:
        """The grid the head predicts."""
        return OccupancySpec(
            self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m, self.resolution_m, tuple(self.times_s)
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["times_s"] = list(self.times_s)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OccupancyHeadConfig:
        d = dict(data)
        d["times_s"] = tuple(float(t) for t in d.get("times_s", cls.times_s))
        return cls(**d)


class OccupancyHead(nn.Module):
    """BEV features ``(B, C_f, X, Y)`` -> occupancy logits ``(B, C, X, Y)`` (module docstring).

    >>> import torch
    >>> head = OccupancyHead(OccupancyHeadConfig(in_channels=8)).eval()
    >>> head(torch.zeros(2, 8, 80, 80)).shape
    torch.Size([2, 5, 80, 80])
    """

    def __init__(self, config: OccupancyHeadConfig) -> None:
        super().__init__()
        self.config = config
        c, h = config.in_channels, config.hidden
        self.norm = nn.BatchNorm2d(c)
        self.reduce = nn.Sequential(nn.Conv2d(c, h, 1, bias=False), nn.BatchNorm2d(h), nn.ReLU())
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(h, h, 3, padding=d, dilation=d, bias=False), nn.BatchNorm2d(h), nn.ReLU())
            for d in (1, 2, 4)
        )
        self.out = nn.Conv2d(h, len(config.times_s), 1)
        self._model_version: str | None = None
        self.perception_model_version = ""

    @staticmethod
    def pool(bev: Tensor) -> Tensor:
        """``(B, C_f, X, Y)`` BEV features -> ``(B, C_f, X / 2, Y / 2)`` (2 x 2 mean, float32)."""
        return F.avg_pool2d(bev.float(), 2)

    def decode(self, pooled: Tensor) -> Tensor:
        """Pooled features (:meth:`pool`) -> logits ``(B, C, X, Y)``."""
        x = self.reduce(self.norm(pooled.float()))
        for block in self.blocks:
            x = x + block(x)
        return F.interpolate(self.out(x), scale_factor=2.0, mode="bilinear", align_corners=False)

    def forward(self, bev: Tensor) -> Tensor:
        return self.decode(self.pool(bev))

    @property
    def model_version(self) -> str:
        """``occupancy-<hash>`` of the config and weights."""
        if self._model_version is None:
            self._model_version = checkpoints.content_version(
                _VERSION_PREFIX, self.config.to_dict(), checkpoints.state_tensors(self)
            )
        return self._model_version

    def save(self, path: str | os.PathLike[str], perception_model_version: str, *, half: bool = True) -> str:
        """Write the head (float16 weights by default) with the perception version it belongs to."""
        version = checkpoints.save_checkpoint(
            path,
            checkpoints.state_tensors(self, half),
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=_VERSION_PREFIX,
            extra_metadata={"perception_model_version": perception_model_version},
        )
        self._model_version = version
        self.perception_model_version = perception_model_version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> OccupancyHead:
        """Load a head written by :meth:`save` (eval mode, float32); verifies its content hash."""
        info = read_occupancy_info(path)
        head = cls(OccupancyHeadConfig.from_dict(info["config"]))
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=_VERSION_PREFIX)
        checkpoints.load_state_into(head, tensors, source=path)
        head._model_version = info["model_version"]
        head.perception_model_version = str(info.get("perception_model_version", ""))
        return head.eval()


def read_occupancy_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of an occupancy checkpoint (``ValueError`` if it is not one)."""
    return checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_FORMAT_VERSION, kind="occupancy"
    )
