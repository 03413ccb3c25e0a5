"""Stand-in for the two Hugging Face ``transformers`` calls the importer makes: ``AutoConfig.from_pretrained``
(a local ``config.json``) and ``AutoModel.from_config`` (a tiny vision transformer, its position grid resized
to the frame's as DINOv2 does, whose output has
``last_hidden_state`` [B, 1 + patches, hidden] and whose blocks are ``encoder.layer``)."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import torch
from torch import nn


class AutoConfig:
    @staticmethod
    def from_pretrained(path, **_):
        return SimpleNamespace(**json.loads((Path(path) / "config.json").read_text()))


class _Layer(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x):
        return x + self.mlp(x)


class _TinyViT(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.config = config
        dim, patch = config.hidden_size, config.patch_size
        grid = config.image_size // patch
        self.patches = nn.Conv2d(config.num_channels, dim, kernel_size=patch, stride=patch)
        self.cls = nn.Parameter(0.1 * torch.randn(1, 1, dim))
        self.positions = nn.Parameter(0.1 * torch.randn(1, 1 + grid * grid, dim))
        self.encoder = nn.Module()
        self.encoder.layer = nn.ModuleList([_Layer(dim) for _ in range(config.num_hidden_layers)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, pixel_values):
        x = self.patches(pixel_values).flatten(2).transpose(1, 2)
        grid = math.isqrt(x.shape[1])
        positions = self.positions[:, 1:]
        side = math.isqrt(positions.shape[1])
        if side != grid:  # a frame of another size than the config's: the position grid is resized
            positions = positions.transpose(1, 2).reshape(1, -1, side, side)
            positions = nn.functional.interpolate(positions, size=(grid, grid), mode="bicubic", align_corners=False)
            positions = positions.flatten(2).transpose(1, 2)
        x = torch.cat([self.cls.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + torch.cat([self.positions[:, :1], positions], dim=1)
        for layer in self.encoder.layer:
            x = layer(x)
        return SimpleNamespace(last_hidden_state=self.norm(x))


class AutoModel:
    @staticmethod
    def from_config(config):
        return _TinyViT(config)
