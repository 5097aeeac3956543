r"""Obstacle occupancy from the camera: a small network of its own, beside the embedding's.

:class:`OccupancyNet` predicts, per bird's-eye-view cell and time channel ``c``, the logit of
"a vehicle or pedestrian covers this cell at ``times_s[c]`` after the observation"
(:class:`services.core.occupancy.OccupancySpec`; by default perception's BEV grid, 0..40 m
ahead, ±20 m, 0.5 m cells, at 0, 0.5, 1, 1.5 and 2 s). It has its own small image network
because the shipped perception's features, trained to reconstruct the next frame, hardly
localise other road users: a head on those frozen BEV features reached a held-out IoU below
0.1 (models/README.md). Architecture:

1. **Image** ``(B, 3, H, W)`` -> ``input_pool x input_pool`` mean pooling (2 by default, 1:
   the full image) -> four 3x3 conv/BN/ReLU layers (``strides``, default 2, 2, 1, 1;
   ``channels``) -> features at stride ``input_pool * prod(strides)`` of the input (8 by
   default, ``(H/8, W/8)``; the ground from 10 to 40 m ahead spans only ~13 rows of that map:
   depth needs a fine map; a pedestrian 30 m ahead is ~2.5 px wide in the full image),
   -> a 1x1 convolution to ``N_z x C_o`` per-height-layer features ``W_k f``.
2. **OFT** (:class:`services.perception.oft.OrthographicFeatureTransform`) with the
   observation's camera onto the BEV grid, height layers over 0..3 m: ``h (B, C_o, X, Y)``.
3. **BEV head** (:class:`OccupancyHead`): 2 x 2 mean pooling (1 m cells), batch norm, a 1x1
   reduction to ``hidden``, three residual 3x3 blocks (dilation 1, 2, 4: ~30 m of context), a
   1x1 convolution to the ``C`` channels, bilinear upsampling back to ``X x Y``.

Training (``dgp train occupancy``, :mod:`training.occupancy`): binary cross-entropy against the
simulator's ground-truth boxes at ``t + times_s`` rasterised in the vehicle frame of ``t``
(:func:`services.core.occupancy.rasterize_boxes`). The future channels are the expected future
occupancy given one frame; they blur where motion is uncertain.

Checkpoint: one safetensors file (format ``dgp.occupancy``, content-hashed ``model_version``).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from services.core.occupancy import OccupancySpec
from services.perception.oft import BevGrid, OrthographicFeatureTransform
from services.runtime import checkpoints

__all__ = [
    "CHECKPOINT_FORMAT",
    "OccupancyHead",
    "OccupancyHeadConfig",
    "OccupancyNet",
    "OccupancyNetConfig",
    "read_occupancy_info",
]

CHECKPOINT_FORMAT = "dgp.occupancy"
CHECKPOINT_FORMAT_VERSION = "2"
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


@dataclass(frozen=True)
class OccupancyNetConfig:
    """Shape of an :class:`OccupancyNet`.

    Attributes:
        image_height_px, image_width_px: input image size [px].
        input_pool: side of the mean pooling applied to the normalised image first (1: none).
        channels: output channels of the four image conv layers.
        strides: strides of the four image conv layers.
        layer_channels: ``C_o``, features per height layer (and BEV channels).
        voxel_z_max_m, voxel_layers: the OFT's height range 0..z_max [m] and its layers.
        min_depth_m: voxels nearer than this to the camera plane are invisible [m].
        head: the BEV head (its ``in_channels`` must equal ``layer_channels``).
    """

    image_height_px: int = 144
    image_width_px: int = 256
    channels: tuple[int, int, int, int] = (16, 32, 48, 48)
    input_pool: int = 2
    strides: tuple[int, int, int, int] = (2, 2, 1, 1)
    layer_channels: int = 24
    voxel_z_max_m: float = 3.0
    voxel_layers: int = 4
    min_depth_m: float = 0.5
    head: OccupancyHeadConfig = OccupancyHeadConfig(in_channels=24, hidden=16)

    def __post_init__(self) -> None:
        if self.head.in_channels != self.layer_channels:
            raise ValueError(
                f"head.in_channels {self.head.in_channels} != layer_channels {self.layer_channels}"
            )
        if self.image_height_px % 16 or self.image_width_px % 16:
            raise ValueError("image sides must be multiples of 16")
        if self.input_pool < 1 or len(self.strides) != 4 or min(self.strides) < 1:
            raise ValueError(
                f"input_pool {self.input_pool} must be >= 1 and strides {self.strides} four values >= 1"
            )
        if len(self.channels) != 4:
            raise ValueError(f"channels {self.channels} must be four values")

    @property
    def spec(self) -> OccupancySpec:
        """The grid the network predicts."""
        return self.head.spec

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        d["strides"] = list(self.strides)
        d["head"] = self.head.to_dict()
        # The first networks had neither field (2 x 2 pooling, strides 2, 2, 1, 1): leave them
        # out at those values, so that the content hash of such a network stays what it was.
        if d["input_pool"] == 2 and d["strides"] == [2, 2, 1, 1]:
            del d["input_pool"], d["strides"]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OccupancyNetConfig:
        d = dict(data)
        d["channels"] = tuple(int(c) for c in d["channels"])
        d["strides"] = tuple(int(c) for c in d.get("strides", cls.strides))
        d["head"] = OccupancyHeadConfig.from_dict(d["head"])
        return cls(**d)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU())


class OccupancyNet(nn.Module):
    """Camera image + camera -> occupancy logits ``(B, C, X, Y)`` (module docstring).

    >>> import torch
    >>> from services.perception.oft import CameraBatch
    >>> net = OccupancyNet(OccupancyNetConfig()).eval()
    >>> cam = CameraBatch.from_infos([dict(fx_px=128.0, fy_px=128.0, cx_px=127.5, cy_px=71.5,
    ...     width_px=256, height_px=144, mount_x_m=1.5, mount_z_m=1.4)])
    >>> net(torch.zeros(1, 3, 144, 256, dtype=torch.uint8), cam).shape
    torch.Size([1, 5, 80, 80])
    """

    _MEAN = (0.485, 0.456, 0.406)
    _STD = (0.229, 0.224, 0.225)

    def __init__(self, config: OccupancyNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or OccupancyNetConfig()
        c, st = cfg.channels, cfg.strides
        self.image = nn.Sequential(
            _conv(3, c[0], st[0]),
            _conv(c[0], c[1], st[1]),
            _conv(c[1], c[2], st[2]),
            _conv(c[2], c[3], st[3]),
        )
        self.layers = nn.Conv2d(c[3], cfg.voxel_layers * cfg.layer_channels, 1)
        h = cfg.head
        grid = BevGrid(h.x_min_m, h.x_max_m, h.y_min_m, h.y_max_m, h.resolution_m)
        dz = cfg.voxel_z_max_m / cfg.voxel_layers
        self.oft = OrthographicFeatureTransform(
            grid, [k * dz for k in range(cfg.voxel_layers + 1)], cfg.min_depth_m
        )
        self.head = OccupancyHead(cfg.head)
        self.register_buffer("_mean", torch.tensor(self._MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(self._STD).view(1, 3, 1, 1), persistent=False)
        self._model_version: str | None = None

    def bev(self, image: Tensor, camera: Any) -> Tensor:
        """``(B, C_o, X, Y)`` top-down features of ``image`` (uint8 or [0, 1] float)."""
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        x = (x - self._mean) / self._std
        if self.config.input_pool > 1:
            x = F.avg_pool2d(x, self.config.input_pool)
        f = self.layers(self.image(x))
        cfg = self.config
        return self.oft(f.unflatten(1, (cfg.voxel_layers, cfg.layer_channels)), camera)

    def forward(self, image: Tensor, camera: Any) -> Tensor:
        return self.head(self.bev(image, camera))

    @property
    def model_version(self) -> str:
        """``occupancy-<hash>`` of the config and weights."""
        if self._model_version is None:
            self._model_version = checkpoints.content_version(
                _VERSION_PREFIX, self.config.to_dict(), checkpoints.state_tensors(self)
            )
        return self._model_version

    def save(self, path: str | os.PathLike[str], *, half: bool = True) -> str:
        """Write the network (float16 weights by default) atomically; returns its version."""
        version = checkpoints.save_checkpoint(
            path,
            checkpoints.state_tensors(self, half),
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=_VERSION_PREFIX,
        )
        self._model_version = version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> OccupancyNet:
        """Load a network written by :meth:`save` (eval mode, float32); verifies its content hash."""
        info = read_occupancy_info(path)
        net = cls(OccupancyNetConfig.from_dict(info["config"]))
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=_VERSION_PREFIX)
        checkpoints.load_state_into(net, tensors, source=path)
        net._model_version = info["model_version"]
        return net.eval()


def read_occupancy_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of an occupancy checkpoint (``ValueError`` if it is not one)."""
    return checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_FORMAT_VERSION, kind="occupancy"
    )
