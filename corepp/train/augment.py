"""Image augmentation for encoder training, on batches of 4-channel tensors (RGB in [0, 1] + depth).

Geometric transforms (rotation up to ``rotate_deg``, horizontal and vertical flips) are drawn once per image
and applied to all four channels with the same sampling grid and nearest-neighbour interpolation, so RGB,
depth and the implicit mask stay aligned (the reference implementation drew them independently per channel,
a defect). Colour jitter (brightness, saturation, hue) touches the RGB channels only; the hue shift is a
rotation in YIQ space, which is cheap and leaves black background pixels black.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from corepp.train.config import EncoderTrainConfig

_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


def geometric(x: torch.Tensor, generator: torch.Generator, *, rotate_deg: float, flip: bool) -> torch.Tensor:
    """Rotate and flip each image of ``x`` (B, C, H, W), identically across its channels."""
    b = x.shape[0]
    angle = (torch.rand(b, generator=generator) * 2 - 1) * math.radians(rotate_deg)
    sx = torch.where(torch.rand(b, generator=generator) < 0.5, -1.0, 1.0) if flip else torch.ones(b)
    sy = torch.where(torch.rand(b, generator=generator) < 0.5, -1.0, 1.0) if flip else torch.ones(b)
    cos, sin = torch.cos(angle), torch.sin(angle)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 0, 1] = cos * sx, -sin * sy
    theta[:, 1, 0], theta[:, 1, 1] = sin * sx, cos * sy
    grid = F.affine_grid(theta.to(x.dtype), list(x.shape), align_corners=False)
    return F.grid_sample(x, grid.to(x.device), mode="nearest", padding_mode="zeros", align_corners=False)


def colour(
    x: torch.Tensor, generator: torch.Generator, *, brightness: float, saturation: float, hue: float
) -> torch.Tensor:
    """Jitter brightness, saturation and hue of the RGB channels (0..2) of ``x``; depth (3) is untouched."""
    b = x.shape[0]
    rgb = x[:, :3]
    bright = 1.0 + (torch.rand(b, 1, 1, 1, generator=generator) * 2 - 1) * brightness
    sat = 1.0 + (torch.rand(b, 1, 1, 1, generator=generator) * 2 - 1) * saturation
    shift = (torch.rand(b, generator=generator) * 2 - 1) * hue * 2 * math.pi
    rgb = rgb * bright
    grey = (rgb * torch.tensor([0.299, 0.587, 0.114], dtype=rgb.dtype).view(1, 3, 1, 1)).sum(1, keepdim=True)
    rgb = grey + sat * (rgb - grey)
    c, s = torch.cos(shift), torch.sin(shift)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0] = 1.0
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = c, -s, s, c
    m = (_YIQ_TO_RGB @ rot @ _RGB_TO_YIQ).to(rgb.dtype)  # (B, 3, 3)
    rgb = torch.einsum("bij,bjhw->bihw", m, rgb).clamp(0.0, 1.0)
    return torch.cat([rgb, x[:, 3:]], dim=1)


def augment_batch(x: torch.Tensor, generator: torch.Generator, config: EncoderTrainConfig) -> torch.Tensor:
    """The paper's encoder augmentation: geometric on all channels, colour jitter on RGB only."""
    x = geometric(x, generator, rotate_deg=config.rotate_deg, flip=config.flip)
    return colour(x, generator, brightness=config.brightness, saturation=config.saturation, hue=config.hue)
