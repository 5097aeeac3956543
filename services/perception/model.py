r"""Obstacle-aware perception (docs/design.md §1.1): front camera + route -> embedding m in R^256.

Pipeline (shapes for the default :class:`PerceptionConfig`, batch ``B``):

1. **Front end.** ImageNet-normalised RGB ``(B, 3, 144, 256)`` -> torchvision ResNet-18 ->
   ``layer2/3/4`` (strides 8/16/32) -> FPN-style lateral 1x1 convolutions to ``C_resnet``
   channels, upsampled and summed at stride 8, 3x3 smoothing -> ``F (B, C_resnet, 18, 32)``.
2. **Self-attention maps.** ``C_attn`` maps ``A = W_a F`` (1x1 conv) gate values ``V = W_v F``:
   ``sigmoid(A) * V`` (or ``H W softmax_{u,v}(A) * V``); ``f = [gated V, F]`` has
   ``C_f = C_attn + C_resnet`` channels.
3. **OFT** (:mod:`.oft`). Voxels of a ``80 x 80`` BEV grid (x forward 0..40 m, y lateral
   -20..20 m, 0.5 m cells) in ``N_z`` height layers over 0..3 m average ``f`` over their
   projected rectangles (integral images), using each sample's camera intrinsics and mount; the
   learned height collapse ``h = ReLU(BN(sum_k W_k g_k))`` is applied, exactly, as a 1x1
   convolution ``W_k f`` before the transform (the box average is linear) ->
   ``h (B, C_f, 80, 80)``.
4. **Route channel** (:mod:`.waypoints`): one-hot grid of the interpolated vehicle-frame
   waypoints, stacked: ``(B, C_f + 1, 80, 80)``.
5. **Ego state vector** ``c = [v / s_v, v_ref / s_v]`` (the observation's speed and the route's
   target speed) and the **route vector** (the first ``P_r = 10`` vehicle-frame waypoints
   ``/ 20 m``, :func:`.waypoints.route_vector`): ``s = [route vector, c]`` (``2 P_r + 2``
   values) through a small MLP. The grid places the route to within a cell; the vector carries
   the lateral offset and heading that the steering depends on, exactly. (An addition to the
   paper's inputs: a single frame carries no speed, and the next speed and steering the VAE
   reconstructs depend on it.)
6. **Encoder.** Four stride-2 3x3 conv/BN/ReLU blocks (80 -> 5), flatten, concatenated with
   the state MLP's features, MLP -> VAE mean and log-variance in ``R^256``; the embedding is the
   mean.
7. **VAE heads** (pre-training only), a conditional VAE decoder ``p(x' | z, q)``: it maps a
   latent ``z`` to the *next* frame at reduced resolution ``(B, 3, 36, 64)`` in [0, 1], and
   ``[z, q]`` (an MLP, 2 x ``dynamics_hidden``) to the next speed ``v' = v + s_{dv} g_0`` [m/s]
   (a residual on the current speed) and the next steering ``delta' = s_delta g_1`` (the
   dataset's steering units). The **dynamics context** ``q`` (:meth:`PerceptionNet.dynamics_context`)
   is the rest of the observation that the next step depends on: ``c``, the command applied at
   the previous step ``u_{t-1}`` (steer and throttle - brake; the observation's
   ``last_control``, zero when unknown), the last ``K = 5`` per-step heading and speed changes
   of the ego history (``psi_{t-k+1} - psi_{t-k}`` [rad], ``v_{t-k+1} - v_{t-k}`` [m/s]: they
   reveal the lagged steering angle and acceleration the actuators still hold), the route geometry
   (:func:`.waypoints.route_geometry`: offset, segment headings, curvatures) and the route vector, standardised by
   per-feature statistics of the training set stored in the checkpoint. Since the decoder is
   given ``c``, ``z`` alone must also reconstruct the input state ``c`` (``hat c``): otherwise
   nothing would make the embedding carry the speed that the goal flow, conditioned on ``m``
   only, needs. :meth:`PerceptionNet.vae_loss` is

   .. math::
       L = \mathrm{MSE}(\hat I, I') + w_v \mathrm{MSE}(\hat v / s_{dv}, v' / s_{dv})
         + w_\delta \mathrm{MSE}(\hat\delta / s_\delta, \delta' / s_\delta)
         + w_c \mathrm{MSE}(s_v (\hat c - c) / s_c)
         + \beta \frac{1}{B} \sum_b \sum_d \tfrac12 (\mu^2 + \sigma^2 - 1 - \log \sigma^2)

   with ``z = mu + sigma * eps`` (reparameterisation).

Checkpoints are one safetensors file with the config (JSON) and a content hash in its
metadata; loading never unpickles. ImageNet weights for the ResNet can be read from a local
file (``PerceptionConfig.pretrained_path``: safetensors, or a torchvision ``.pth`` state dict
read with ``weights_only=True``); nothing is ever downloaded.

Example:
    >>> import torch
    >>> net = PerceptionNet(PerceptionConfig()).eval()
    >>> image = torch.zeros(1, 3, 144, 256, dtype=torch.uint8)
    >>> camera = dict(width_px=256, height_px=144, fx_px=128.0, fy_px=128.0, cx_px=127.5,
    ...               cy_px=71.5, mount_x_m=1.5, mount_y_m=0.0, mount_z_m=1.4)
    >>> route = torch.tensor([[[2.0 * k, 0.0] for k in range(20)]])
    >>> with torch.inference_mode():
    ...     m = net(image, camera, route, speed_mps=5.0, target_speed_mps=9.0)
    >>> m.shape
    torch.Size([1, 256])
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from services.perception.oft import BevGrid, OrthographicFeatureTransform, as_camera_batch
from services.perception.waypoints import (
    rasterize_waypoints,
    route_geometry,
    route_geometry_dim,
    route_vector,
)
from services.runtime import checkpoints

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "VAE_BATCH_KEYS",
    "PerceptionConfig",
    "VaeParams",
    "VaeDecoding",
    "PerceptionNet",
    "read_checkpoint_info",
]

CHECKPOINT_FORMAT = "dgp.perception"
"""Value of the ``format`` metadata key of a perception checkpoint."""
CHECKPOINT_FORMAT_VERSION = "4"
"""Version of the checkpoint layout; bump when tensor names or metadata change."""
_VERSION_PREFIX = "perception"
VAE_BATCH_KEYS = (
    "image",
    "camera",
    "waypoints_vehicle",
    "speed_mps",
    "target_speed_mps",
    "last_control",
    "ego_history",
    "next_image",
    "next_speed_mps",
    "next_steer",
)
"""Keys of the mapping :meth:`PerceptionNet.vae_loss` takes."""

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_ATTENTION = ("sigmoid", "softmax")
_PRECISIONS = ("auto", "bf16", "fp32")
_LOG_VAR_RANGE = (-10.0, 10.0)


@dataclass(frozen=True)
class PerceptionConfig:
    """Architecture and loss weights of a :class:`PerceptionNet`; saved in every checkpoint.

    Attributes:
        image_height_px, image_width_px: input image size [px] (the camera info may describe a
            camera of another resolution; its intrinsics are rescaled to the feature map).
        bev_x_min_m, bev_x_max_m: BEV extent forward of the rear axle [m].
        bev_y_min_m, bev_y_max_m: BEV extent to the left (+) and right (-) [m].
        bev_resolution_m: BEV cell side [m].
        voxel_z_min_m, voxel_z_max_m, voxel_layers: height range [m] above the ground and the
            number ``N_z`` of equal voxel layers over it.
        resnet_channels: ``C_resnet``, channels of the fused stride-8 ResNet map.
        attention_channels: ``C_attn``, number of learned self-attention maps.
        attention: ``"sigmoid"`` (per-pixel gates) or ``"softmax"`` (normalised over the image).
        encoder_channels: output channels of the stride-2 BEV encoder blocks.
        encoder_hidden: width of the encoder MLP after flattening.
        embedding_dim: length of the embedding m (and of the VAE latent).
        decoder_height_px, decoder_width_px: size of the reconstructed next frame (multiples of 4).
        decoder_channels: channels of the decoder's first feature map.
        route_vector_points: waypoints ``P_r`` in the route vector (see the module docstring).
        state_hidden: width of the state MLP's output.
        context_headings, context_curvatures: segment headings and curvatures of the route in
            the decoder's dynamics context (:func:`.waypoints.route_geometry`).
        context_history: ``K``, past steps of heading and speed changes in the dynamics context.
        context_route_points: waypoints of :func:`.waypoints.route_vector` also in the dynamics
            context (0: none).
        dynamics_hidden: width of the two hidden layers of the next-speed/steering MLP.
        speed_scale_mps: speed [m/s] that the speeds in ``c`` are divided by.
        speed_delta_scale_mps: scale ``s_dv`` of the next-speed residual and its MSE [m/s].
        steer_scale: scale ``s_delta`` of the steering output and its MSE.
        state_recon_scale_mps: scale ``s_c`` of the state-reconstruction MSE [m/s].
        kl_beta: weight of the KL term (KL summed over latent dimensions, image MSE averaged
            over pixels).
        speed_weight, steer_weight, state_weight: weights of the speed, steering and
            state-reconstruction MSE terms.
        min_depth_m: voxels nearer than this to the camera plane are invisible [m].
        precision: preferred inference precision, ``"auto"``, ``"bf16"`` or ``"fp32"``.
        pretrained_path: optional local file with ImageNet ResNet-18 weights (used when a model
            is built from this config, not when a checkpoint is loaded).
    """

    image_height_px: int = 144
    image_width_px: int = 256
    bev_x_min_m: float = 0.0
    bev_x_max_m: float = 40.0
    bev_y_min_m: float = -20.0
    bev_y_max_m: float = 20.0
    bev_resolution_m: float = 0.5
    voxel_z_min_m: float = 0.0
    voxel_z_max_m: float = 3.0
    voxel_layers: int = 4
    resnet_channels: int = 64
    attention_channels: int = 32
    attention: str = "sigmoid"
    encoder_channels: tuple[int, ...] = (64, 128, 128, 256)
    encoder_hidden: int = 512
    embedding_dim: int = 256
    decoder_height_px: int = 36
    decoder_width_px: int = 64
    decoder_channels: int = 64
    route_vector_points: int = 10
    state_hidden: int = 64
    context_headings: int = 10
    context_curvatures: int = 12
    context_history: int = 5
    context_route_points: int = 10
    dynamics_hidden: int = 256
    speed_scale_mps: float = 10.0
    speed_delta_scale_mps: float = 0.1
    steer_scale: float = 0.1
    state_recon_scale_mps: float = 1.0
    kl_beta: float = 1e-4
    speed_weight: float = 1.0
    steer_weight: float = 1.0
    state_weight: float = 1.0
    min_depth_m: float = 0.1
    precision: str = "auto"
    pretrained_path: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "encoder_channels", tuple(int(c) for c in self.encoder_channels))
        if self.attention not in _ATTENTION:
            raise ValueError(f"attention must be one of {_ATTENTION}, got {self.attention!r}")
        if self.precision not in _PRECISIONS:
            raise ValueError(f"precision must be one of {_PRECISIONS}, got {self.precision!r}")
        if self.image_height_px < 32 or self.image_width_px < 32:
            raise ValueError(
                f"image must be at least 32x32, got {self.image_height_px}x{self.image_width_px}"
            )
        if self.voxel_layers < 1 or not self.voxel_z_max_m > self.voxel_z_min_m:
            raise ValueError("need voxel_layers >= 1 and voxel_z_max_m > voxel_z_min_m")
        if min(self.resnet_channels, self.attention_channels, self.embedding_dim, self.encoder_hidden) < 1:
            raise ValueError("channel counts and embedding_dim must be >= 1")
        if not self.encoder_channels or min(self.encoder_channels) < 1:
            raise ValueError(f"encoder_channels must be positive sizes, got {self.encoder_channels}")
        if self.decoder_height_px % 4 or self.decoder_width_px % 4 or self.decoder_height_px < 4:
            raise ValueError("decoder size must be positive multiples of 4")
        if not (
            self.speed_scale_mps > 0
            and self.speed_delta_scale_mps > 0
            and self.steer_scale > 0
            and self.state_recon_scale_mps > 0
            and self.kl_beta >= 0
        ):
            raise ValueError("speed, speed-delta and steer scales must be > 0 and kl_beta >= 0")
        if self.route_vector_points < 1 or self.state_hidden < 1:
            raise ValueError("route_vector_points and state_hidden must be >= 1")
        if (
            min(self.context_curvatures, self.context_history, self.context_route_points) < 0
            or min(self.context_headings, self.dynamics_hidden) < 1
        ):
            raise ValueError(
                "need context_headings >= 1, dynamics_hidden >= 1 and context_curvatures, "
                "context_history, context_route_points >= 0"
            )
        self.grid  # noqa: B018 - validates the BEV extent

    @property
    def grid(self) -> BevGrid:
        """The BEV grid (``X x Y`` cells)."""
        return BevGrid(
            self.bev_x_min_m, self.bev_x_max_m, self.bev_y_min_m, self.bev_y_max_m, self.bev_resolution_m
        )

    @property
    def z_edges_m(self) -> tuple[float, ...]:
        """``N_z + 1`` voxel layer boundaries [m]."""
        dz = (self.voxel_z_max_m - self.voxel_z_min_m) / self.voxel_layers
        return tuple(self.voxel_z_min_m + k * dz for k in range(self.voxel_layers + 1))

    @property
    def feature_channels(self) -> int:
        """``C_f = C_attn + C_resnet``: channels of the front-view map and of the BEV features."""
        return self.attention_channels + self.resnet_channels

    @property
    def state_dim(self) -> int:
        """Length of the state vector ``s``: the route vector (``2 P_r``) and ``c`` (2)."""
        return 2 * self.route_vector_points + 2

    @property
    def context_dim(self) -> int:
        """Length of the dynamics context ``q``: ``c`` (2), ``u_{t-1}`` (2), the ego history
        (``2 K``), the route geometry and the route vector (``2 P_q``)."""
        geometry = route_geometry_dim(self.context_headings, self.context_curvatures)
        return 4 + 2 * self.context_history + geometry + 2 * self.context_route_points

    @property
    def bev_channels(self) -> int:
        """``C = C_attn + C_resnet + 1``: BEV channels with the route grid."""
        return self.feature_channels + 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PerceptionConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown PerceptionConfig keys: {sorted(unknown)}")
        return cls(**data)


class VaeParams(NamedTuple):
    """Gaussian posterior ``q(z | observation)``: ``mean`` and ``log_var`` (natural log of the
    variance), each ``(B, embedding_dim)``."""

    mean: Tensor
    log_var: Tensor


class VaeDecoding(NamedTuple):
    """Decoder output: next ``image (B, 3, h, w)`` in [0, 1], next ``speed_mps (B,)``, next
    ``steer (B,)``, and ``ego_mps (B, 2)``: the current speed and target speed reconstructed
    from ``z`` alone [m/s]."""

    image: Tensor
    speed_mps: Tensor
    steer: Tensor
    ego_mps: Tensor


# ------------------------------------------------------------------------------------ blocks
def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class _ResNetFPN(nn.Module):
    """ResNet-18 trunk; ``layer2/3/4`` fused top-down into one stride-8 map of ``channels``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        from torchvision.models import resnet18

        self.resnet = resnet18(weights=None)
        self.resnet.fc = nn.Identity()  # type: ignore[assignment]
        self.resnet.avgpool = nn.Identity()  # type: ignore[assignment]
        self.lateral2 = nn.Conv2d(128, channels, 1)
        self.lateral3 = nn.Conv2d(256, channels, 1)
        self.lateral4 = nn.Conv2d(512, channels, 1)
        self.smooth = _conv_bn_relu(channels, channels)

    def forward(self, x: Tensor) -> Tensor:
        r = self.resnet
        x = r.maxpool(r.relu(r.bn1(r.conv1(x))))
        c2 = r.layer2(r.layer1(x))
        c3 = r.layer3(c2)
        c4 = r.layer4(c3)
        p = self.lateral4(c4)
        p = self.lateral3(c3) + F.interpolate(p, size=c3.shape[-2:], mode="bilinear", align_corners=False)
        p = self.lateral2(c2) + F.interpolate(p, size=c2.shape[-2:], mode="bilinear", align_corners=False)
        return self.smooth(p)


class _SelfAttentionMaps(nn.Module):
    """``C_attn`` learned attention maps over the front view gating as many value channels."""

    def __init__(self, c_in: int, maps: int, kind: str) -> None:
        super().__init__()
        self.logits = nn.Conv2d(c_in, maps, 1)
        self.values = nn.Conv2d(c_in, maps, 1)
        self.kind = kind

    def maps(self, x: Tensor) -> Tensor:
        """``(B, C_attn, H, W)`` attention weights: sigmoid gates, or softmax over the image x H W."""
        a = self.logits(x)
        if self.kind == "sigmoid":
            return torch.sigmoid(a)
        h, w = a.shape[-2:]
        return torch.softmax(a.flatten(2), dim=-1).reshape(a.shape) * (h * w)

    def forward(self, x: Tensor) -> Tensor:
        return self.maps(x) * self.values(x)


class _BevEncoder(nn.Module):
    """Stride-2 conv blocks, flatten, MLP -> ``(mean, log_var)``."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        blocks, c, nx, ny = [], config.bev_channels, config.grid.nx, config.grid.ny
        for c_out in config.encoder_channels:
            blocks.append(_conv_bn_relu(c, c_out, stride=2))
            c, nx, ny = c_out, (nx - 1) // 2 + 1, (ny - 1) // 2 + 1
        self.blocks = nn.Sequential(*blocks)
        self.state = nn.Sequential(nn.Linear(config.state_dim, config.state_hidden), nn.ReLU(inplace=True))
        self.hidden = nn.Sequential(
            nn.Linear(c * nx * ny + config.state_hidden, config.encoder_hidden), nn.ReLU(inplace=True)
        )
        self.mean = nn.Linear(config.encoder_hidden, config.embedding_dim)
        self.log_var = nn.Linear(config.encoder_hidden, config.embedding_dim)

    def features(self, h: Tensor, route: Tensor, state: Tensor) -> Tensor:
        """Hidden features ``(B, encoder_hidden)`` of the BEV ``[h, route]`` (``C_f + 1`` channels)
        and the state vector ``(B, state_dim)``.

        The first convolution is applied as ``W_h * h + W_r * route`` (its weight split by input
        channel), the same value as ``W * [h; route]`` without materialising the concatenation.
        """
        conv, norm, act = self.blocks[0]
        w = conv.weight
        x = F.conv2d(h, w[:, :-1], None, conv.stride, conv.padding)
        x = x + F.conv2d(route.to(x.dtype), w[:, -1:].to(x.dtype), None, conv.stride, conv.padding)
        x = act(norm(x))
        for block in self.blocks[1:]:
            x = block(x)
        return self.hidden(torch.cat([x.flatten(1), self.state(state.to(x.dtype))], dim=1))

    def forward(self, h: Tensor, route: Tensor, state: Tensor) -> VaeParams:
        z = self.features(h, route, state)
        return VaeParams(self.mean(z), self.log_var(z).clamp(*_LOG_VAR_RANGE))

    def embed(self, h: Tensor, route: Tensor, state: Tensor) -> Tensor:
        """The mean only (skips the log-variance head)."""
        return self.mean(self.features(h, route, state))


class _Decoder(nn.Module):
    """Latent ``z`` -> next frame (reduced resolution); ``[z, q]`` -> next-speed residual and
    steering (normalised units); ``z`` -> ``hat c``."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        c, self.h0, self.w0 = (
            config.decoder_channels,
            config.decoder_height_px // 4,
            config.decoder_width_px // 4,
        )
        self.c0 = c
        self.project = nn.Sequential(
            nn.Linear(config.embedding_dim, c * self.h0 * self.w0), nn.ReLU(inplace=True)
        )
        self.frame = nn.Sequential(
            nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv2d(c, c // 2, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv2d(c // 2, c // 2, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c // 2, 3, 3, padding=1),
        )
        hidden = config.dynamics_hidden
        self.dynamics = nn.Sequential(
            nn.Linear(config.embedding_dim + config.context_dim, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 2),
        )

        self.state = nn.Sequential(
            nn.Linear(config.embedding_dim, 128), nn.ReLU(inplace=True), nn.Linear(128, 2)
        )

    def forward(
        self, z: Tensor, context: Tensor, image_rows: int | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(frame, [g_0, g_1], hat c)`` from ``z`` and the standardised context ``q``; the frame
        only for the first ``image_rows`` rows when given."""
        x = self.project(z[:image_rows]).reshape(-1, self.c0, self.h0, self.w0)
        dyn = self.dynamics(torch.cat([z, context.to(z.dtype)], dim=1))
        return torch.sigmoid(self.frame(x)), dyn, self.state(z)


# ------------------------------------------------------------------------------------- model
class PerceptionNet(nn.Module):
    """ResNet-18 + self-attention + OFT + route channel + encoder (+ VAE decoder).

    Args:
        config: architecture (defaults: :class:`PerceptionConfig`).
        load_pretrained: read ``config.pretrained_path`` (if set) into the ResNet.

    The stages are public so that a runtime can compile the image and BEV parts and keep the
    data-dependent OFT gather eager: ``encode = head(oft(front(image), camera), route_grid)``.
    """

    mean_rgb: Tensor
    std_rgb: Tensor
    context_mean: Tensor
    context_std: Tensor

    def __init__(self, config: PerceptionConfig | None = None, load_pretrained: bool = True) -> None:
        super().__init__()
        self.config = config = config or PerceptionConfig()
        self.grid = config.grid
        self.backbone = _ResNetFPN(config.resnet_channels)
        self.attention = _SelfAttentionMaps(
            config.resnet_channels, config.attention_channels, config.attention
        )
        c_f = config.feature_channels
        self.height_collapse = nn.Conv2d(c_f, config.voxel_layers * c_f, 1, bias=False)
        self.oft = OrthographicFeatureTransform(self.grid, config.z_edges_m, min_depth_m=config.min_depth_m)
        self.bev_norm = nn.BatchNorm2d(c_f)
        self.encoder = _BevEncoder(config)
        self.decoder = _Decoder(config)
        self.register_buffer("mean_rgb", torch.tensor(_IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std_rgb", torch.tensor(_IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)
        # standardisation of the dynamics context q, set from training data (set_context_normalisation)
        self.register_buffer("context_mean", torch.zeros(config.context_dim))
        self.register_buffer("context_std", torch.ones(config.context_dim))
        self._model_version: str | None = None
        if load_pretrained and config.pretrained_path:
            _load_resnet_weights(self.backbone.resnet, config.pretrained_path)

    # ------------------------------------------------------------------------------ stages
    def front(self, image: Tensor) -> Tensor:
        """Image ``(B, 3, H, W)`` (uint8, or float in [0, 1]) -> per-layer features
        ``(B, N_z, C_f, H/8, W/8)`` (the height-collapse weights ``W_k f`` already applied)."""
        x = self._normalise(image)
        feat = self.backbone(x)
        f = torch.cat([self.attention(feat), feat], dim=1)
        g = self.height_collapse(f)
        return g.unflatten(1, (self.config.voxel_layers, self.config.feature_channels))

    def front_view_features(self, image: Tensor) -> Tensor:
        """The front-view map ``f(u, v)``: ``(B, C_attn + C_resnet, H/8, W/8)``."""
        feat = self.backbone(self._normalise(image))
        return torch.cat([self.attention(feat), feat], dim=1)

    def bev_features(self, layer_features: Tensor, camera: Any) -> Tensor:
        """Per-layer features ``(B, N_z, C_f, H_f, W_f)`` -> raw top-down sum ``(B, C_f, X, Y)``
        (float32, before the BEV batch norm and ReLU)."""
        return self.oft(layer_features, camera)

    def route_grid(self, waypoints_vehicle: Tensor) -> Tensor:
        """Vehicle-frame waypoints ``(B, P, 2)`` [m] -> one-hot grid ``(B, 1, X, Y)``."""
        return rasterize_waypoints(waypoints_vehicle, self.grid)

    def ego_vector(self, speed_mps: Any, target_speed_mps: Any, batch: int) -> Tensor:
        """``c = [v / s_v, v_ref / s_v]`` ``(B, 2)`` float32 from speeds [m/s] (floats or ``(B,)``);
        ``ValueError`` if they are not finite or do not broadcast to the batch."""
        cols = []
        for name, value in (("speed_mps", speed_mps), ("target_speed_mps", target_speed_mps)):
            t = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
            if t.numel() == 1:
                t = t.expand(batch)
            if t.numel() != batch:
                raise ValueError(f"{name} must be a float or ({batch},), got {t.numel()} values")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite")
            cols.append(t / self.config.speed_scale_mps)
        return torch.stack(cols, dim=1)

    def state_vector(self, waypoints_vehicle: Tensor, ego: Tensor) -> Tensor:
        """``s = [route_vector(waypoints), c]`` ``(B, state_dim)`` (see the module docstring)."""
        rv = route_vector(waypoints_vehicle, self.config.route_vector_points)
        return torch.cat([rv.to(ego.device), ego], dim=1)

    def dynamics_context(
        self,
        waypoints_vehicle: Tensor,
        speed_mps: Any,
        target_speed_mps: Any,
        last_control: Any = None,
        ego_history: Any = None,
    ) -> Tensor:
        """The raw dynamics context ``q`` ``(B, context_dim)`` float32 (before standardisation):
        ``[c, u_steer, u_throttle - u_brake, dpsi_1..dpsi_K, dv_1..dv_K, route_geometry(waypoints),
        route_vector(waypoints, P_q)]``
        (``dpsi_k = psi_{t-k+1} - psi_{t-k}`` wrapped to (-pi, pi], ``dv_k`` alike, most recent first).

        Args:
            waypoints_vehicle: ``(B, P, 2)`` route points in the vehicle frame [m].
            speed_mps, target_speed_mps: as in :meth:`ego_vector`.
            last_control: ``(B, 3)`` ``[throttle, brake, steer]`` applied at the previous step, or
                ``None`` (unknown: zeros).
            ego_history: ``(B, H, 4)`` ego states ``[x_m, y_m, speed_mps, yaw_rad]`` at
                ``t - H + 1 .. t`` (oldest first, the **last row the current state**), or ``None``;
                missing steps (``H <= K``) give zero changes.
        """
        wp = torch.as_tensor(waypoints_vehicle)
        if wp.ndim != 3 or wp.shape[-1] != 2:
            raise ValueError(f"waypoints_vehicle must be (B, P, 2), got {tuple(wp.shape)}")
        B = wp.shape[0]
        ego = self.ego_vector(speed_mps, target_speed_mps, B)
        if last_control is None:
            u = torch.zeros(B, 3)
        else:
            u = torch.as_tensor(last_control, dtype=torch.float32).reshape(-1, 3).cpu()
            if u.shape[0] != B:
                raise ValueError(f"last_control must be ({B}, 3), got {tuple(u.shape)}")
            if not bool(torch.isfinite(u).all()):
                raise ValueError("last_control must be finite")
        cfg = self.config
        changes = torch.zeros(B, 2 * cfg.context_history)
        if ego_history is not None and cfg.context_history > 0:
            h = torch.as_tensor(ego_history, dtype=torch.float64).cpu()
            if h.ndim != 3 or h.shape[0] != B or h.shape[-1] != 4:
                raise ValueError(f"ego_history must be ({B}, H, 4), got {tuple(h.shape)}")
            if not bool(torch.isfinite(h).all()):
                raise ValueError("ego_history must be finite")
            d = torch.diff(h[:, -(cfg.context_history + 1) :], dim=1).flip(1)  # most recent first
            k = d.shape[1]
            dyaw = torch.remainder(d[..., 3] + math.pi, 2.0 * math.pi) - math.pi
            changes[:, :k] = dyaw.float()
            changes[:, cfg.context_history : cfg.context_history + k] = d[..., 2].float()
        geometry = route_geometry(wp.cpu(), cfg.context_headings, cfg.context_curvatures)
        route = (
            route_vector(wp.cpu(), cfg.context_route_points) if cfg.context_route_points else geometry[:, :0]
        )
        return torch.cat([ego.cpu(), u[:, 2:3], u[:, 0:1] - u[:, 1:2], changes, geometry, route], dim=1)

    def batch_context(self, batch: Mapping[str, Any]) -> Tensor:
        """:meth:`dynamics_context` of a VAE batch (:data:`VAE_BATCH_KEYS`; ``last_control`` and
        ``ego_history`` may be absent: unknown)."""
        return self.dynamics_context(
            batch["waypoints_vehicle"],
            batch["speed_mps"],
            batch["target_speed_mps"],
            batch.get("last_control"),
            batch.get("ego_history"),
        )

    def set_context_normalisation(self, mean: Tensor, std: Tensor, min_std: float = 1e-3) -> None:
        """Store the per-feature statistics of ``q`` (from training data) used by :meth:`decode`;
        ``std`` is floored at ``min_std`` (a constant feature stays finite)."""
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if mean.shape != self.context_mean.shape or std.shape != self.context_std.shape:
            raise ValueError(f"context statistics must have {self.config.context_dim} values")
        with torch.no_grad():
            self.context_mean.copy_(mean)
            self.context_std.copy_(std.clamp_min(min_std))

    def head(self, bev: Tensor, route: Tensor, state: Tensor) -> VaeParams:
        """Raw BEV ``(B, C_f, X, Y)``, route grid ``(B, 1, X, Y)`` and state vector
        ``(B, state_dim)`` -> ``VaeParams``."""
        return self.encoder(F.relu(self.bev_norm(bev)), route, state)

    def head_mean(self, bev: Tensor, route: Tensor, state: Tensor) -> Tensor:
        """Like :meth:`head` but only the embedding (posterior mean) ``(B, embedding_dim)``."""
        return self.encoder.embed(F.relu(self.bev_norm(bev)), route, state)

    # ------------------------------------------------------------------------------- API
    def encode(
        self, image: Tensor, camera: Any, waypoints_vehicle: Tensor, speed_mps: Any, target_speed_mps: Any
    ) -> VaeParams:
        """Posterior parameters ``(mean, log_var)``, each ``(B, embedding_dim)``.

        Args:
            image: ``(B, 3, H, W)`` RGB, uint8 or float in [0, 1], ``H x W`` the config's size.
            camera: a :class:`~services.perception.oft.CameraBatch`, a dict of ``(B,)`` tensors
                with its fields, or one camera object (``width_px``, ``fx_px``, ..., ``mount_*``).
            waypoints_vehicle: ``(B, P, 2)`` route points in the vehicle frame [m] (NaN rows ignored).
            speed_mps, target_speed_mps: ego speed and route target speed [m/s], floats or ``(B,)``.
        """
        B = self._check_image(image)
        cams = as_camera_batch(camera, B)
        wp = torch.as_tensor(waypoints_vehicle, device=image.device)
        if wp.ndim != 3 or wp.shape[0] != B or wp.shape[-1] != 2:
            raise ValueError(f"waypoints_vehicle must be (B={B}, P, 2), got {tuple(wp.shape)}")
        state = self.state_vector(wp, self.ego_vector(speed_mps, target_speed_mps, B).to(image.device))
        return self.head(self.bev_features(self.front(image), cams), self.route_grid(wp), state)

    def forward(
        self, image: Tensor, camera: Any, waypoints_vehicle: Tensor, speed_mps: Any, target_speed_mps: Any
    ) -> Tensor:
        """The embedding m = posterior mean, ``(B, embedding_dim)`` (see :meth:`encode`)."""
        return self.encode(image, camera, waypoints_vehicle, speed_mps, target_speed_mps).mean

    def decode(self, z: Tensor, context: Tensor, image_rows: int | None = None) -> VaeDecoding:
        """Latent ``(B, embedding_dim)`` and the raw dynamics context ``q`` ``(B, context_dim)``
        (:meth:`dynamics_context`) -> next frame ``(B, 3, h, w)`` in [0, 1], next speed [m/s]
        ``(B,)`` and next steering ``(B,)`` (and ``hat c`` [m/s]). ``image_rows`` decodes the
        frame of the first rows only (the costly part, for training on large batches)."""
        cfg = self.config
        q = torch.as_tensor(context, dtype=torch.float32).to(z.device)
        if q.ndim != 2 or q.shape != (z.shape[0], cfg.context_dim):
            raise ValueError(f"context must be ({z.shape[0]}, {cfg.context_dim}), got {tuple(q.shape)}")
        frame, dyn, c_hat = self.decoder(z, (q - self.context_mean) / self.context_std, image_rows)
        speed = q[:, 0].to(dyn.dtype) * cfg.speed_scale_mps + dyn[:, 0] * cfg.speed_delta_scale_mps
        return VaeDecoding(frame, speed, dyn[:, 1] * cfg.steer_scale, c_hat * cfg.speed_scale_mps)

    def vae_loss(
        self, batch: Mapping[str, Any], beta: float | None = None, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """VAE objective on a batch with :data:`VAE_BATCH_KEYS` (``next_image`` ``(B, 3, H', W')``
        uint8 or [0, 1], resized by area averaging to the decoder size; ``speed_mps``, ``target_speed_mps``
        (current, the inputs ``c``), ``last_control`` ``(B, 3)`` ``[throttle, brake, steer]`` applied
        at the previous step, ``ego_history`` ``(B, H, 4)`` (see :meth:`dynamics_context`),
        ``next_speed_mps`` and ``next_steer`` ``(B,)``).

        Returns scalars ``{"loss", "recon", "speed", "steer", "state", "kl"}`` (see the module docstring;
        ``beta`` overrides ``config.kl_beta``).
        """
        missing = [k for k in VAE_BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"vae_loss batch is missing {missing}")
        params = self.encode(
            batch["image"],
            batch["camera"],
            batch["waypoints_vehicle"],
            batch["speed_mps"],
            batch["target_speed_mps"],
        )
        noise_device = generator.device if generator is not None else params.mean.device
        eps = torch.randn(params.mean.shape, generator=generator, device=noise_device).to(params.mean.device)
        z = params.mean + torch.exp(0.5 * params.log_var) * eps
        return self.decoder_loss(z, params, self.batch_context(batch), batch, beta)

    def decoder_loss(
        self,
        z: Tensor,
        params: VaeParams,
        context: Tensor,
        batch: Mapping[str, Any],
        beta: float | None = None,
        image_rows: int | None = None,
    ) -> dict[str, Tensor]:
        """The terms of :meth:`vae_loss` for a latent sample ``z`` of the posterior ``params``,
        the raw context ``q`` (its first two columns are ``c``, the state target) and the
        batch's targets (``next_image``, ``next_speed_mps``, ``next_steer``); the frame term over
        the first ``image_rows`` rows only when given."""
        cfg = self.config
        out = self.decode(z, context, image_rows)
        target = _as_unit_float(torch.as_tensor(batch["next_image"][:image_rows], device=z.device))
        if target.shape[-2:] != out.image.shape[-2:]:
            target = F.interpolate(target, size=out.image.shape[-2:], mode="area")
        speed = torch.as_tensor(batch["next_speed_mps"], dtype=z.dtype, device=z.device).reshape(-1)
        steer = torch.as_tensor(batch["next_steer"], dtype=z.dtype, device=z.device).reshape(-1)
        recon = F.mse_loss(out.image.float(), target.float())
        speed_mse = F.mse_loss(
            out.speed_mps.float() / cfg.speed_delta_scale_mps, speed / cfg.speed_delta_scale_mps
        )
        steer_mse = F.mse_loss(out.steer.float() / cfg.steer_scale, steer / cfg.steer_scale)
        ego = torch.as_tensor(context, dtype=torch.float32)[:, :2].to(z.device)
        state_mse = F.mse_loss(
            out.ego_mps.float() / cfg.state_recon_scale_mps,
            ego * (cfg.speed_scale_mps / cfg.state_recon_scale_mps),
        )
        lv = params.log_var
        kl = (0.5 * (params.mean.square() + lv.exp() - 1.0 - lv)).sum(-1).mean()
        b = cfg.kl_beta if beta is None else float(beta)
        loss = (
            recon
            + cfg.speed_weight * speed_mse
            + cfg.steer_weight * steer_mse
            + cfg.state_weight * state_mse
            + b * kl
        )
        return {
            "loss": loss,
            "recon": recon,
            "speed": speed_mse,
            "steer": steer_mse,
            "state": state_mse,
            "kl": kl,
        }

    # ---------------------------------------------------------------------------- checkpoint
    @property
    def model_version(self) -> str:
        """``perception-<sha256[:12]>`` of the checkpoint this model was saved to / loaded from;
        for a model never saved, of its current weights."""
        if self._model_version is not None:
            return self._model_version
        return checkpoints.content_version(
            _VERSION_PREFIX, self.config.to_dict(), checkpoints.state_tensors(self)
        )

    def save(self, path: str | os.PathLike[str], *, half: bool = False) -> str:
        """Write a safetensors checkpoint atomically (config JSON and content hash in the
        metadata, :mod:`services.runtime.checkpoints`); returns the model version. ``half`` stores
        floating-point tensors as float16 (half the size; :meth:`load` casts them back to the
        model's float32)."""
        version = checkpoints.save_checkpoint(
            path,
            checkpoints.state_tensors(self, half, keep=("context_mean", "context_std")),
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=_VERSION_PREFIX,
        )
        self._model_version = version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PerceptionNet:
        """Load a checkpoint written by :meth:`save` (eval mode); verifies its content hash."""
        info = read_checkpoint_info(path)
        config = PerceptionConfig.from_dict(info["config"])
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=_VERSION_PREFIX)
        model = cls(config, load_pretrained=False)
        checkpoints.load_state_into(model, tensors, source=path)
        model._model_version = info["model_version"]
        return model.eval()

    # ------------------------------------------------------------------------------ helpers
    def _check_image(self, image: Tensor) -> int:
        cfg = self.config
        if not torch.is_tensor(image) or image.ndim != 4 or image.shape[1] != 3:
            shape = tuple(image.shape) if torch.is_tensor(image) else type(image).__name__
            raise ValueError(f"image must be a (B, 3, H, W) tensor, got {shape}")
        if tuple(image.shape[-2:]) != (cfg.image_height_px, cfg.image_width_px):
            raise ValueError(
                f"image is {image.shape[-2]}x{image.shape[-1]}, the model expects "
                f"{cfg.image_height_px}x{cfg.image_width_px} (HxW)"
            )
        return int(image.shape[0])

    def _normalise(self, image: Tensor) -> Tensor:
        x = _as_unit_float(image)
        return (x - self.mean_rgb.to(x.dtype)) / self.std_rgb.to(x.dtype)


def read_checkpoint_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Metadata of a perception checkpoint without loading its weights:
    ``{"format", "format_version", "config" (dict), "model_version"}``; ``ValueError`` if the
    file is not a perception checkpoint of a known version."""
    return checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_FORMAT_VERSION, kind="perception"
    )


def _as_unit_float(image: Tensor) -> Tensor:
    """uint8 ``[0, 255]`` -> float32 ``[0, 1]``; floating images pass through."""
    if image.dtype == torch.uint8:
        return image.float() / 255.0
    if not image.is_floating_point():
        raise ValueError(f"image must be uint8 or floating, got {image.dtype}")
    return image


def _load_resnet_weights(resnet: nn.Module, path: str) -> None:
    """ImageNet weights from a local safetensors or torchvision ``.pth`` file (``weights_only``)."""
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"pretrained ResNet-18 weights not found: {file}")
    if file.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(file), device="cpu")
    else:
        state = torch.load(str(file), map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping):
        raise ValueError(f"{file}: expected a state dict")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    result = resnet.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{file}: not ResNet-18 weights (missing {result.missing_keys[:5]}, "
            f"unexpected {result.unexpected_keys[:5]})"
        )
