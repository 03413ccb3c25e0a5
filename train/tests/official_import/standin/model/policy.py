"""Stand-in ``CAGE``: image tokens of every camera through the perceiver, state tokens, then the velocity net."""

import torch
from torch import nn


class JointMLP(nn.Module):
    """Per-step state encoder [B, T, dim_in] -> [B, T, dim_out]."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.dim_in = dim_in
        self.net = nn.Sequential(nn.Linear(dim_in, 2 * dim_out), nn.Tanh(), nn.Linear(2 * dim_out, dim_out))

    def forward(self, x):
        return self.net(x)


class CAGE(nn.Module):
    """The policy: ``preprocess_obs`` gives (image tokens, state tokens); ``forward`` the velocity."""

    def __init__(self, obs_encoders, perceiver, backbone, obs_dim=512, obs_horizon=1, obs_num=1, obs_image_keys=()):
        super().__init__()
        self.obs_encoders = obs_encoders
        self.perceiver = perceiver
        self.backbone = backbone
        self.qpos_encoder = JointMLP(7, obs_dim)
        self.qpos_steps = nn.Parameter(0.1 * torch.randn(1, obs_horizon, obs_dim))
        self.obs_image_keys = list(obs_image_keys)

    def preprocess_obs(self, obs_dict, obs_type="cam_high"):
        encoder = self.obs_encoders[obs_type]
        tokens = [encoder(obs_dict[key][:, -1]) for key in self.obs_image_keys]
        obs_emb = self.perceiver(torch.cat(tokens, dim=-1))
        qpos_emb = self.qpos_encoder(obs_dict["/observations/qpos"]) + self.qpos_steps
        return obs_emb, qpos_emb

    def forward(self, timesteps, noisy_actions, obs_emb=None, qpos_emb=None, obs_dict=None):
        if obs_emb is None:
            obs_emb, qpos_emb = self.preprocess_obs(obs_dict)
        return self.backbone(noisy_actions, timesteps, cond=obs_emb, qpos_cond=qpos_emb)
