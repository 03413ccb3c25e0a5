"""A camera backbone that trains from scratch on a CPU: a small ResNet with spatial-softmax keypoints.

This is Diffusion Policy's image encoder in miniature (Chi et al., 2023): a ResNet whose BatchNorm is
replaced by GroupNorm (batch statistics do not mix well with the small, highly correlated batches of
robot data, and GroupNorm exports to ONNX as a fixed computation), whose global average pooling is
replaced by a spatial softmax (Levine et al., 2016): each of K learned feature maps becomes the expected
image position (x, y) of its softmax, so the policy receives *where* things are rather than only *what*
is there. The K keypoints of a camera become one condition token.

Chosen over a ViT for simulated scenes rendered at 96 x 96: it needs no pretrained weights, has a few
hundred thousand parameters, and its features are positions, which is what picking a moving block needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class ResNetConfig:
    """Sizes of :class:`ResNetKeypoints` (defaults: about 0.3 M parameters at 96 x 96)."""

    #: Channels of the stem and of each stage; the stem and every stage halve the resolution.
    channels: list[int] = field(default_factory=lambda: [32, 32, 64, 128])
    #: Residual blocks per stage.
    blocks_per_stage: int = 1
    #: Keypoints (feature maps turned into expected positions).
    keypoints: int = 32
    #: GroupNorm groups (must divide every channel count).
    groups: int = 8

    def __post_init__(self) -> None:
        self.channels = [int(c) for c in self.channels]
        if len(self.channels) < 2 or any(c <= 0 for c in self.channels):
            raise ValueError(f"resnet.channels {self.channels}: a stem and at least one stage, all > 0")
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"resnet.groups {self.groups} must divide every channel count {self.channels}")
        if self.keypoints <= 0 or self.blocks_per_stage <= 0:
            raise ValueError("resnet.keypoints and resnet.blocks_per_stage must be > 0")


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with GroupNorm and a shortcut (1x1 when the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, cout)
        self.shortcut = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.GroupNorm(groups, cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """Feature maps [B, K, H, W] -> the expected position (x, y) in [-1, 1] under each map's softmax."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, height), torch.linspace(-1.0, 1.0, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1))  # [H*W, 2]

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        attention = torch.softmax(maps.flatten(2), dim=-1)  # [B, K, H*W]
        return torch.matmul(attention, self.grid)  # [B, K, 2]


class ResNetKeypoints(nn.Module):
    """Frames [N, 3, H, W] (ImageNet-normalized) -> one token [N, 1, out_dim] of K keypoint positions."""

    def __init__(self, cfg: ResNetConfig, image_size: tuple[int, int], out_dim: int) -> None:
        super().__init__()
        width, height = image_size
        c = cfg.channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c[0], 5, stride=2, padding=2, bias=False), nn.GroupNorm(cfg.groups, c[0]), nn.ReLU()
        )
        stages = []
        for cin, cout in zip(c[:-1], c[1:]):
            blocks = [ResidualBlock(cin, cout, 2, cfg.groups)]
            blocks += [ResidualBlock(cout, cout, 1, cfg.groups) for _ in range(cfg.blocks_per_stage - 1)]
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.Sequential(*stages)
        self.to_keypoints = nn.Conv2d(c[-1], cfg.keypoints, 1)
        with torch.no_grad():
            fh, fw = self.features(torch.zeros(1, 3, height, width)).shape[-2:]
        if fh < 2 or fw < 2:
            raise ValueError(
                f"camera frames of {width} x {height} shrink to {fw} x {fh} after {len(c)} halvings;"
                " use fewer resnet.channels stages or larger frames"
            )
        self.spatial_softmax = SpatialSoftmax(int(fh), int(fw))
        self.out = nn.Linear(2 * cfg.keypoints, out_dim)
        self.feature_size = (int(fw), int(fh))

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """The keypoint maps [N, K, h, w]."""
        return self.to_keypoints(self.stages(self.stem(frames)))

    def keypoints(self, frames: torch.Tensor) -> torch.Tensor:
        """Expected keypoint positions [N, K, 2], x then y, in [-1, 1] across the image."""
        return self.spatial_softmax(self.features(frames))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.out(self.keypoints(frames).flatten(1))[:, None, :]
