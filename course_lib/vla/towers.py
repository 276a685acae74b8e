"""A ResNet vision tower that knows *where* each of its image tokens looks: timm's ResNet plus coordinates.

A language model reads the image tokens as a sequence. Its rotary positions tell it how far back a token is,
not which part of the image that token covers: with a left-padded prompt that distance changes with the
question's length. And a convolution is translation-equivariant: it finds a red cube anywhere, but its
features do not say where. ACT adds a 2D position embedding to its ResNet's feature map for this reason.

So the tower here is timm's ``ResNet`` with two additions, registered as a timm architecture so that
``timm.create_model("course_coord_resnet18", ...)`` -- and so transformers' ``TimmWrapper``, and
``AutoModelForImageTextToText.from_pretrained`` -- build it by name:

* CoordConv (Liu et al., 2018): two input channels holding each pixel's x and y, so the convolutions can
  compute positions, not only detect patterns.
* A fixed 2D sine/cosine position code added to every cell of the final feature map, as ACT does: each image
  token carries which cell it is, whatever its place in the prompt.

Importing :mod:`course_lib.vla.base` registers it (this module); nothing else changes in how the model is
saved, loaded, quantized or adapted with LoRA.
"""

from __future__ import annotations

import math

import torch
from timm.models import register_model
from timm.models.resnet import BasicBlock, ResNet

ARCHITECTURE = "course_coord_resnet18"
COORD_CHANNELS = 2


def coordinate_channels(batch: int, height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W): x then y of every pixel, from -1 (left/top) to +1 (right/bottom)."""
    ys = torch.linspace(-1.0, 1.0, height, dtype=like.dtype, device=like.device)
    xs = torch.linspace(-1.0, 1.0, width, dtype=like.dtype, device=like.device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y]).expand(batch, -1, -1, -1)


def position_code(channels: int, height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(1, C, H, W) fixed sine/cosine code of each cell's row and column (half the channels each), as in ACT/DETR."""
    quarter = channels // 4
    frequencies = torch.exp(-math.log(100.0) * torch.arange(quarter, dtype=like.dtype, device=like.device) / max(quarter, 1))
    rows = torch.arange(height, dtype=like.dtype, device=like.device)[:, None] * frequencies  # (H, C/4)
    cols = torch.arange(width, dtype=like.dtype, device=like.device)[:, None] * frequencies  # (W, C/4)
    row_code = torch.cat([rows.sin(), rows.cos()], dim=1)[:, None, :].expand(height, width, -1)
    col_code = torch.cat([cols.sin(), cols.cos()], dim=1)[None, :, :].expand(height, width, -1)
    code = torch.cat([row_code, col_code], dim=2)  # (H, W, C) when C is a multiple of 4
    padded = torch.zeros(height, width, channels, dtype=like.dtype, device=like.device)
    padded[..., :code.shape[-1]] = code
    return padded.permute(2, 0, 1)[None]


class CoordResNet(ResNet):
    """timm's ResNet fed pixel coordinates, with a position code on its output cells (see the module doc)."""

    def __init__(self, *args, in_chans: int = 3, **kwargs):
        super().__init__(*args, in_chans=in_chans + COORD_CHANNELS, **kwargs)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = x.shape
        features = super().forward_features(torch.cat([x, coordinate_channels(batch, height, width, x)], dim=1))
        return features + position_code(features.shape[1], features.shape[2], features.shape[3], features)


@register_model
def course_coord_resnet18(pretrained: bool = False, **kwargs) -> CoordResNet:
    """ResNet-18's blocks (two per stage), with coordinates in and a position code out; never pretrained."""
    if pretrained:
        raise ValueError(f"{ARCHITECTURE} has no pretrained weights: the course trains it from scratch.")
    for bookkeeping in ("pretrained_cfg", "pretrained_cfg_overlay", "cache_dir"):  # timm's factory passes these
        kwargs.pop(bookkeeping, None)
    return CoordResNet(block=BasicBlock, layers=(2, 2, 2, 2), **kwargs)
