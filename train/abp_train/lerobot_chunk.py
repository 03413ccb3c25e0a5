"""The chunk graph of an imported LeRobot policy: abp's raw-chunk inputs in, LeRobot's action chunk out.

``chunk.onnx`` of a raw-chunk package (docs/model-package.md, "Raw-chunk packages") reads ``state``
[B, state_history, state_dim] in [-1, 1] over ``normalization.state_min/max``, ``images``
[B, cams, 3, H, W] in [0, 1] (what abp-server feeds: RGB bytes / 255), and ``noise`` when declared; it
returns ``actions`` [B, H', D] in [-1, 1] over ``normalization.action_min/max``. The modules here wrap
LeRobot's own networks with the maps between the two conventions folded into one affine map per input:
our [-1, 1] state back to raw units and then LeRobot's normalization (:class:`~abp_train.lerobot_checkpoint.Affine`
composition), LeRobot's image normalization per camera, and on the way out LeRobot's unnormalization
followed by our [-1, 1] scaling.

- :class:`ActChunk`: ACT's one forward pass (``ACT.forward`` in eval mode: the VAE latent is zero), the
  whole ``chunk_size`` chunk, starting at the observation's tick.
- :class:`DiffusionChunk`: the observation encoder once, then the whole DDIM loop of LeRobot's scheduler
  (``diffusers.DDIMScheduler.step`` at the scheduler's own timesteps, eta 0: no draws inside the loop),
  unrolled, from the initial ``noise`` [B, horizon, D]; then the slice LeRobot's ``generate_actions``
  keeps: ``n_action_steps`` actions from index ``n_obs_steps - 1`` (the observation's tick). abp's
  observation carries one frame per camera, so that frame stands for all ``n_obs_steps`` image slots
  (the state history is the real one).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .lerobot_checkpoint import STATE_KEY, Affine, LerobotCheckpoint

#: LeRobot's batch keys the networks read.
OBS_STATE = "observation.state"
OBS_IMAGES = "observation.images"


def _buffer(module: nn.Module, name: str, value: np.ndarray) -> None:
    module.register_buffer(name, torch.as_tensor(np.asarray(value, dtype=np.float32)), persistent=False)


class _Maps(nn.Module):
    """The affine maps of one checkpoint into and out of LeRobot's normalized units, as float32 buffers.

    ``state_in`` maps our [-1, 1] state to LeRobot's normalized state; ``image_in_i`` normalizes camera i
    from [0, 1]; ``action_out`` maps LeRobot's normalized action to our [-1, 1].
    """

    def __init__(self, ckpt: LerobotCheckpoint, state_min: np.ndarray, state_max: np.ndarray,
                 action_min: np.ndarray, action_max: np.ndarray) -> None:
        super().__init__()
        half = (state_max - state_min) / 2.0
        ours_to_raw = Affine(half, half + state_min)  # (s + 1) / 2 (max - min) + min
        state_in = ours_to_raw.then(ckpt.input_norm[STATE_KEY])
        _buffer(self, "state_scale", state_in.scale)
        _buffer(self, "state_shift", state_in.shift)
        self.n_cams = len(ckpt.image_keys)
        for i, key in enumerate(ckpt.image_keys):
            _buffer(self, f"image_scale_{i}", ckpt.input_norm[key].scale)
            _buffer(self, f"image_shift_{i}", ckpt.input_norm[key].shift)
        width = action_max - action_min
        raw_to_ours = Affine(2.0 / width, -2.0 * action_min / width - 1.0)
        action_out = ckpt.action_denorm.then(raw_to_ours)
        _buffer(self, "action_scale", action_out.scale)
        _buffer(self, "action_shift", action_out.shift)

    def state(self, state: torch.Tensor) -> torch.Tensor:
        """Our normalized state [..., state_dim] -> LeRobot's."""
        return state * self.state_scale + self.state_shift

    def image(self, images: torch.Tensor, i: int) -> torch.Tensor:
        """Camera i of ``images`` [B, cams, 3, H, W] in [0, 1] -> LeRobot's normalized [B, 3, H, W]."""
        return images[:, i] * getattr(self, f"image_scale_{i}") + getattr(self, f"image_shift_{i}")

    def action(self, actions: torch.Tensor) -> torch.Tensor:
        """LeRobot's normalized actions [..., D] -> ours."""
        return actions * self.action_scale + self.action_shift


class ActChunk(nn.Module):
    """``chunk.onnx`` of an ACT policy: ``(state, images) -> actions`` [B, chunk_size, D]."""

    def __init__(self, ckpt: LerobotCheckpoint, maps: _Maps) -> None:
        super().__init__()
        self.model = ckpt.policy.model.eval()
        self.maps = maps

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """One ACT forward pass on the newest state (ACT reads one observation step)."""
        batch = {
            OBS_STATE: self.maps.state(state[:, -1]),
            OBS_IMAGES: [self.maps.image(images, i) for i in range(self.maps.n_cams)],
        }
        actions = self.model(batch)[0]
        return self.maps.action(actions)


class DiffusionChunk(nn.Module):
    """``chunk.onnx`` of a Diffusion Policy: ``(state, images, noise) -> actions`` [B, n_action_steps, D]."""

    def __init__(self, ckpt: LerobotCheckpoint, maps: _Maps) -> None:
        super().__init__()
        self.diffusion = ckpt.policy.diffusion.eval()
        self.maps = maps
        cfg = ckpt.config
        self.n_obs_steps = int(cfg.n_obs_steps)
        self.start = self.n_obs_steps - 1
        self.end = self.start + int(cfg.n_action_steps)
        scheduler = self.diffusion.noise_scheduler
        scheduler.set_timesteps(self.diffusion.num_inference_steps)
        #: The scheduler's timesteps as Python ints: constants of the unrolled loop.
        self.timesteps = [int(t) for t in scheduler.timesteps]

    def forward(self, state: torch.Tensor, images: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Encoder once, the DDIM loop unrolled, LeRobot's executed slice."""
        cams = torch.stack([self.maps.image(images, i) for i in range(self.maps.n_cams)], dim=1)
        frames = cams.unsqueeze(1).expand(-1, self.n_obs_steps, -1, -1, -1, -1)
        batch = {OBS_STATE: self.maps.state(state), OBS_IMAGES: frames}
        global_cond = self.diffusion._prepare_global_conditioning(batch)
        scheduler = self.diffusion.noise_scheduler
        sample = noise
        for t in self.timesteps:
            steps = torch.full((sample.shape[0],), t, dtype=torch.long, device=sample.device)
            model_output = self.diffusion.unet(sample, steps, global_cond=global_cond)
            sample = scheduler.step(model_output, t, sample).prev_sample
        return self.maps.action(sample[:, self.start : self.end])


def chunk_module(ckpt: LerobotCheckpoint, state_min: np.ndarray, state_max: np.ndarray,
                 action_min: np.ndarray, action_max: np.ndarray) -> nn.Module:
    """The chunk graph module of a checkpoint, with the package's normalization ranges baked in."""
    maps = _Maps(ckpt, state_min, state_max, action_min, action_max)
    if ckpt.policy_type == "act":
        return ActChunk(ckpt, maps).eval()
    return DiffusionChunk(ckpt, maps).eval()
