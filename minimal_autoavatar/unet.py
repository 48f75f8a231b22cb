"""The UNet of the dynamic feature encoder: UV input map -> feature map Z_uv (paper Sec. 3.2).

A plain UNet (Ronneberger et al., the paper's [41]): an encoder of residual conv blocks
that halves the resolution `depth` times, a decoder that doubles it back and concatenates
the encoder's map of the same size (the skip connections keep the UV map's fine detail),
and a 3 x 3 head. From the authors' released code: LeakyReLU(0.2), residual blocks, 4 down
levels from 256^2, 64 output channels through tanh, and the head zero-initialised, so
every feature is exactly 0 before training and the decoder starts from a body that does
not depend on the inputs.

Sizes (`UNetConfig`): the paper's is ``UNetConfig(in_channels, depth=4, width=64)`` on
256^2 maps; the tutorial's, ``depth=3, width=16`` on 128^2, runs a forward and backward
pass on a laptop CPU in a fraction of a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from geometry3d import check_shape

__all__ = ["UNetConfig", "ResBlock", "UNet"]

SLOPE = 0.2  # LeakyReLU negative slope (authors' code)


@dataclass(frozen=True)
class UNetConfig:
    """in_channels, out_channels: channels of the input map and of Z_uv.
    depth: number of down levels; the input's side must be divisible by 2^depth.
    width: channels at full resolution, doubled at every level down, capped at max_width.
    """

    in_channels: int
    out_channels: int = 64
    depth: int = 4
    width: int = 64
    max_width: int = 512

    def __post_init__(self):
        for name in ("in_channels", "out_channels", "width", "max_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"UNetConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if self.depth < 0:
            raise ValueError(f"UNetConfig.depth must be >= 0 down levels, got {self.depth}.")

    def level_widths(self) -> list[int]:
        """Channels at each level, full resolution first (depth + 1 entries)."""
        return [min(self.width * 2**level, self.max_width) for level in range(self.depth + 1)]


class ResBlock(nn.Module):
    """x -> act(x' + conv(act(conv(x)))), x' = x or a 1 x 1 projection when widths differ."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv2(F.leaky_relu(self.conv1(x), SLOPE))
        return F.leaky_relu(self.skip(x) + h, SLOPE)


class UNet(nn.Module):
    """(B, in_channels, R, R) -> (B, out_channels, R, R) in (-1, 1), R divisible by 2^depth."""

    def __init__(self, config: UNetConfig):
        super().__init__()
        self.config = config
        w = config.level_widths()
        # The inputs have many channels (hundreds for the full model: one quaternion per
        # joint and frame), most of them zero at any texel: a 1 x 1 conv mixes them per
        # texel first, so the 3 x 3 convolutions run at the UNet's own width.
        self.stem = nn.Conv2d(config.in_channels, w[0], 1)
        self.down = nn.ModuleList(
            [ResBlock(w[0], w[0])] + [ResBlock(w[i - 1], w[i]) for i in range(1, len(w))]
        )
        self.up = nn.ModuleList([ResBlock(w[i + 1] + w[i], w[i]) for i in range(len(w) - 1)])
        self.head = nn.Conv2d(w[0], config.out_channels, 3, padding=1)
        nn.init.zeros_(self.head.weight)  # Z = tanh(0) = 0 at initialisation (authors' code)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in_channels, R, R) float. Returns Z_uv (B, out_channels, R, R), tanh'd."""
        cfg = self.config
        check_shape("x", x, (cfg.in_channels, -1, -1), "Pass a (B, C_in, R, R) UV map.")
        R = x.shape[-1]
        if x.dim() != 4 or x.shape[-2] != R or R % 2**cfg.depth:
            raise ValueError(
                f"x must be (B, {cfg.in_channels}, R, R) with R divisible by 2^depth = "
                f"{2**cfg.depth}, got {tuple(x.shape)}: pick a UV resolution that is a "
                f"multiple of {2**cfg.depth} or fewer levels (UNetConfig.depth)."
            )
        h = self.stem(x)
        skips = []
        for level, block in enumerate(self.down):
            if level:
                h = F.max_pool2d(h, 2)
            h = block(h)
            skips.append(h)
        for level in reversed(range(cfg.depth)):
            h = F.interpolate(h, scale_factor=2.0, mode="bilinear", align_corners=False)
            h = self.up[level](torch.cat((h, skips[level]), dim=1))
        return torch.tanh(self.head(h))
