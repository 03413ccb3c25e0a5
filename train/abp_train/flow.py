"""Flow matching on normalized control points: the training loss and the Euler sampler.

Linear path x_t = (1 - t) z + t C* with z ~ N(0, I), target velocity C* - z (rectified flow). The
sampler is the one the server runs (DESIGN.md "Model package"): t_i = i / K, z += (1 / K) v(z, t_i) for
i = 0..K-1, starting from the given noise; denormalization happens outside, with the package's stats.
"""

from __future__ import annotations

from typing import Callable

import torch

from .model import ABPolicyModel, Condition

#: Default number of Euler steps (policy.json ``sampler.steps``).
DEFAULT_SAMPLER_STEPS = 10


def flow_matching_loss(
    model: ABPolicyModel,
    condition: Condition,
    target: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Mean squared error between v(x_t, t) and C* - z for t ~ U[0, 1), z ~ N(0, I); target [B, N, D]."""
    b = target.shape[0]
    z = torch.randn(target.shape, generator=generator, device=target.device, dtype=target.dtype)
    t = torch.rand((b,), generator=generator, device=target.device, dtype=target.dtype)
    x_t = (1.0 - t)[:, None, None] * z + t[:, None, None] * target
    v = model.velocity(x_t, t, condition)
    return torch.mean((v - (target - z)) ** 2)


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], z: torch.Tensor, steps: int
) -> torch.Tensor:
    """Integrate dx/dt = velocity(x, t) from the noise z at t = 0 to t = 1 with K uniform Euler steps."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    x = z.clone()
    b = x.shape[0]
    dt = 1.0 / steps
    for i in range(steps):
        t = torch.full((b,), i / steps, dtype=x.dtype, device=x.device)
        x = x + dt * velocity(x, t)
    return x


@torch.no_grad()
def sample_control_points(model: ABPolicyModel, condition: Condition, z: torch.Tensor, steps: int) -> torch.Tensor:
    """Normalized control points [B, N, D] sampled from the noise z [B, N, D] for a batch's condition."""
    return euler_sample(lambda x, t: model.velocity(x, t, condition), z, steps)
