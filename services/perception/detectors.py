r"""Several image detectors of one architecture run as one network: one forward pass for all.

The pedestrian and the vehicle detector (:class:`~services.perception.pedestrians.PedestrianNet`,
:class:`~services.perception.vehicles.VehicleNet`) are the same six-layer CNN with their own
weights, and both read the same camera image. Run one after the other they cost two passes of
small convolutions over the image, each dominated by per-layer overheads and memory traffic.
:class:`StackedDetectors` runs ``M`` of them as one network with the same maths:

* the first convolution of every detector reads the same normalised image, so their kernels are
  concatenated along the output channels: one convolution ``3 -> sum_m c_0``;
* every later layer ``l`` is a grouped convolution (``groups = M``) whose group ``m`` holds
  detector ``m``'s kernel: block-diagonal weights, so no detector sees another's features;
* each batch norm (eval mode) is folded into the convolution before it:
  ``W' = W * g / sqrt(var + eps)``, ``b' = beta - mean * g / sqrt(var + eps)``;
* the ``1x1`` heads are one grouped convolution to ``3 M`` channels, split back per detector;
* it runs in the channels-last memory layout, where oneDNN's grouped convolutions are fast (in
  the default layout they are slower than the separate passes).

So ``StackedDetectors([a, b])(x)`` equals ``[a(x), b(x)]`` up to float rounding (tested), and the
detectors keep their own checkpoints, versions and thresholds. It needs the detectors to share
their ``channels`` and image size; :func:`stackable` says whether they do.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["StackedDetectors", "stackable"]


def stackable(nets: Sequence[Any]) -> bool:
    """Whether ``nets`` (two or more detectors) share the architecture :class:`StackedDetectors` needs."""
    if len(nets) < 2:
        return False
    first = nets[0].config
    return all(
        (n.config.channels, n.config.image_height_px, n.config.image_width_px)
        == (first.channels, first.image_height_px, first.image_width_px)
        and n.stride == nets[0].stride
        for n in nets
    )


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """The weight and bias of ``bn(conv(x))`` as one convolution (``bn`` in eval mode)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale.view(-1, 1, 1, 1)
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return weight, bias


class StackedDetectors(nn.Module):
    """``M`` detectors of one architecture as one network (module docstring).

    ``forward(image (B, 3, H, W))`` (uint8 or [0, 1]) returns the ``M`` detectors' outputs, each
    ``(B, 3, H / stride, W / stride)`` as the detector's own ``forward`` gives it.
    """

    def __init__(self, nets: Sequence[Any]) -> None:
        super().__init__()
        if not stackable(nets):
            raise ValueError(
                "StackedDetectors needs two or more detectors with the same channels and image size"
            )
        m = len(nets)
        self.register_buffer("_mean", nets[0]._mean.clone(), persistent=False)
        self.register_buffer("_std", nets[0]._std.clone(), persistent=False)
        layers: list[nn.Module] = []
        with torch.no_grad():
            for index in range(len(nets[0].body)):
                convs = [n.body[index][0] for n in nets]
                folded = [_fold(conv, n.body[index][1]) for conv, n in zip(convs, nets, strict=True)]
                proto = convs[0]
                groups = 1 if index == 0 else m
                fused = nn.Conv2d(
                    proto.in_channels * (1 if index == 0 else m),
                    proto.out_channels * m,
                    proto.kernel_size,
                    stride=proto.stride,
                    padding=proto.padding,
                    dilation=proto.dilation,
                    groups=groups,
                    bias=True,
                )
                fused.weight.copy_(torch.cat([w for w, _ in folded]))
                fused.bias.copy_(torch.cat([b for _, b in folded]))
                layers += [fused, nn.ReLU(inplace=True)]
            heads = [n.head for n in nets]
            head = nn.Conv2d(heads[0].in_channels * m, heads[0].out_channels * m, 1, groups=m, bias=True)
            head.weight.copy_(torch.cat([h.weight for h in heads]))
            head.bias.copy_(torch.cat([h.bias for h in heads]))
        self.body = nn.Sequential(*layers)
        self.head = head
        self.out_channels = heads[0].out_channels
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        self.to(memory_format=torch.channels_last)

    def forward(self, image: Tensor) -> list[Tensor]:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        x = ((x - self._mean) / self._std).contiguous(memory_format=torch.channels_last)
        out = self.head(self.body(x))
        return list(torch.split(out, self.out_channels, dim=1))
