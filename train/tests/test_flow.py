"""Flow-matching loss and the Euler sampler (the server's sampler)."""

from __future__ import annotations

import math

import pytest
import torch

from abp_train.flow import euler_sample, flow_matching_loss
from abp_train.model import ABPolicyModel, ModelConfig, randomize_weights
from abp_train.train import lr_lambda


def test_euler_with_the_oracle_field_lands_on_the_target() -> None:
    # v = (target - x) / (1 - t): on the uniform grid t_i = i/K Euler is exact (DESIGN.md's oracle model).
    target = torch.tensor([[[0.3, -0.7], [1.0, 0.25]]], dtype=torch.float64)
    z = torch.randn(1, 2, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for steps in (1, 4, 10):
        out = euler_sample(lambda x, t: (target - x) / (1 - t)[:, None, None], z, steps)
        torch.testing.assert_close(out, target, rtol=0, atol=1e-12)


def test_euler_uses_t_i_equal_i_over_k() -> None:
    seen = []
    euler_sample(lambda x, t: seen.append(t.clone()) or torch.zeros_like(x), torch.zeros(3, 1, 1), 4)
    assert [s.tolist() for s in seen] == [[0.0] * 3, [0.25] * 3, [0.5] * 3, [0.75] * 3]
    out = euler_sample(lambda x, t: torch.ones_like(x), torch.zeros(2, 1, 1), 5)
    torch.testing.assert_close(out, torch.ones(2, 1, 1))  # 5 steps of size 1/5
    with pytest.raises(ValueError, match="steps"):
        euler_sample(lambda x, t: x, torch.zeros(1, 1, 1), 0)


def test_loss_is_the_mse_to_target_minus_noise() -> None:
    model = ABPolicyModel(ModelConfig(action_dim=2, state_dim=3, num_control_points=4, state_history=2, hidden=16, depth=1, heads=2))
    randomize_weights(model, 3, 0.2)
    model.eval()
    condition = model.encode(torch.randn(5, 2, 3))
    target = torch.randn(5, 4, 2)
    loss = flow_matching_loss(model, condition, target, torch.Generator().manual_seed(11))
    gen = torch.Generator().manual_seed(11)
    z = torch.randn(target.shape, generator=gen)
    t = torch.rand((5,), generator=gen)
    x_t = (1 - t)[:, None, None] * z + t[:, None, None] * target
    expected = ((model.velocity(x_t, t, condition) - (target - z)) ** 2).mean()
    torch.testing.assert_close(loss, expected, rtol=0, atol=0)


def test_warmup_then_cosine_schedule() -> None:
    assert lr_lambda(0, 10, 110, 0.1) == pytest.approx(0.1)
    assert lr_lambda(9, 10, 110, 0.1) == pytest.approx(1.0)
    assert lr_lambda(10, 10, 110, 0.1) == pytest.approx(1.0)
    assert lr_lambda(60, 10, 110, 0.1) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_lambda(110, 10, 110, 0.1) == pytest.approx(0.1)
    assert lr_lambda(500, 10, 110, 0.1) == pytest.approx(0.1)
