"""Stand-in ``ImgObsPerceiver``: tokens on their square grid, one strided convolution, back to tokens."""

import math

from torch import nn


class ImgObsPerceiver(nn.Module):
    def __init__(self, initial_n, in_channels, out_channels, mid_channels=None):
        super().__init__()
        self.side = math.isqrt(initial_n)
        if self.side * self.side != initial_n:
            raise ValueError(f"{initial_n} tokens are not a square grid")
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels or in_channels, kernel_size=3, stride=2, padding=1),
            nn.BatchNorm2d(mid_channels or in_channels),
            nn.GELU(),
            nn.Conv2d(mid_channels or in_channels, out_channels, kernel_size=1),
        )

    def forward(self, x):
        b, n, c = x.shape
        grid = x.transpose(1, 2).reshape(b, c, self.side, self.side)
        return self.conv(grid).flatten(2).transpose(1, 2)
