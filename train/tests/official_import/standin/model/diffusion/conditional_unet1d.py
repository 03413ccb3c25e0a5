"""Stand-in ``CondDiT``: control-point tokens attending to the condition tokens, modulated by the flow time."""

import math

import torch
from torch import nn


def time_features(t, dim):
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=torch.float32) / half)
    angles = t.float()[:, None] * 10.0 * freqs[None]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class Block(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.film = nn.Linear(dim, 2 * dim)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, t_emb, cond):
        b, n, d = x.shape
        h = self.heads
        scale, shift = self.film(t_emb).chunk(2, dim=-1)
        q = (self.norm(x) * (1 + scale[:, None]) + shift[:, None]) @ self.q.weight.T + self.q.bias
        k, v = self.kv(cond).chunk(2, dim=-1)
        q = q.reshape(b, n, h, d // h).transpose(1, 2)
        k = k.reshape(b, -1, h, d // h).transpose(1, 2)
        v = v.reshape(b, -1, h, d // h).transpose(1, 2)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        x = x + (att @ v).transpose(1, 2).reshape(b, n, d)
        return x + self.mlp(x)


class CondDiT(nn.Module):
    def __init__(self, input_dim, input_len, obs_dim, num_blocks=6, conv_kernel_size=3, num_norm_groups=8,
                 num_attn_heads=8, self_attn_masks=None):
        super().__init__()
        self.obs_dim = obs_dim
        self.time_mlp = nn.Sequential(nn.Linear(obs_dim, obs_dim), nn.SiLU(), nn.Linear(obs_dim, obs_dim))
        self.x_in = nn.Conv1d(input_dim, obs_dim, kernel_size=conv_kernel_size, padding=conv_kernel_size // 2)
        self.positions = nn.Parameter(0.1 * torch.randn(1, input_len, obs_dim))
        self.attn_modules = nn.ModuleList([Block(obs_dim, num_attn_heads) for _ in range(num_blocks)])
        self.out = nn.Sequential(nn.LayerNorm(obs_dim), nn.Linear(obs_dim, input_dim))

    def forward(self, sample, timesteps, cond, qpos_cond):
        t_emb = self.time_mlp(time_features(timesteps.expand(sample.shape[0]), self.obs_dim))
        x = self.x_in(sample.transpose(1, 2)).transpose(1, 2) + self.positions
        tokens = torch.cat([cond, qpos_cond], dim=1)
        for block in self.attn_modules:
            x = block(x, t_emb, tokens)
        return self.out(x)
