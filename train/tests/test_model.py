"""The encoder / DiT split, adaLN-Zero initialisation, the frozen camera encoder and its weight loading."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from abp_train.model import ABPolicyModel, ModelConfig, randomize_weights, timestep_embedding

SMALL = dict(action_dim=3, state_dim=4, num_control_points=6, state_history=5, hidden=32, depth=2, heads=4)
TINY_VIT = {"patch_size": 8, "embed_dim": 32, "depth": 2, "num_heads": 2}


def small_model(**overrides) -> ABPolicyModel:
    model = ABPolicyModel(ModelConfig(**{**SMALL, **overrides}))
    randomize_weights(model, seed=7, std=0.1)
    return model.eval()


def test_condition_shapes_and_token_count() -> None:
    model = small_model(extras={"goal": [3], "block": [2, 2]}, num_learned_tokens=6)
    assert model.encoder.num_tokens == 5 + 2 + 6
    b = 3
    condition = model.encode(torch.randn(b, 5, 4), None, {"goal": torch.randn(b, 3), "block": torch.randn(b, 2, 2)})
    assert condition.cond.shape == (b, 32)
    assert len(condition.kv) == 2
    for k, v in condition.kv:
        assert k.shape == v.shape == (b, 4, 13, 8)  # [B, heads, M, head_dim]
    v = model.velocity(torch.randn(b, 6, 3), torch.rand(b), condition)
    assert v.shape == (b, 6, 3)


def test_adaln_zero_initialisation_outputs_zero_velocity() -> None:
    model = ABPolicyModel(ModelConfig(**SMALL)).eval()
    condition = model.encode(torch.randn(2, 5, 4))
    v = model.velocity(torch.randn(2, 6, 3), torch.rand(2), condition)
    torch.testing.assert_close(v, torch.zeros(2, 6, 3), rtol=0, atol=0)


def test_samples_do_not_interact_within_a_batch() -> None:
    model = small_model(num_learned_tokens=3)
    state, x, t = torch.randn(4, 5, 4), torch.randn(4, 6, 3), torch.rand(4)
    with torch.no_grad():
        batched = model.velocity(x, t, model.encode(state))
        single = torch.cat([model.velocity(x[i : i + 1], t[i : i + 1], model.encode(state[i : i + 1])) for i in range(4)])
    torch.testing.assert_close(batched, single, rtol=0, atol=1e-5)


def test_velocity_depends_on_observation_time_and_position() -> None:
    model = small_model(extras={"goal": [3]})
    state, goal, x = torch.randn(1, 5, 4), torch.randn(1, 3), torch.randn(1, 6, 3)
    with torch.no_grad():
        base = model.velocity(x, torch.tensor([0.3]), model.encode(state, None, {"goal": goal}))
        other_goal = model.velocity(x, torch.tensor([0.3]), model.encode(state, None, {"goal": goal + 1}))
        other_t = model.velocity(x, torch.tensor([0.7]), model.encode(state, None, {"goal": goal}))
    assert (base - other_goal).abs().max() > 1e-3
    assert (base - other_t).abs().max() > 1e-3


def test_extras_are_normalized_inside_the_encoder() -> None:
    model = small_model(extras={"goal": [3]})
    low, high = torch.tensor([0.0, 10.0, -5.0]), torch.tensor([2.0, 30.0, 5.0])
    model.encoder.set_extra_normalization("goal", low, high)
    raw = torch.tensor([[1.0, 20.0, 0.0]])  # the middle of the range: normalized to 0
    reference = small_model(extras={"goal": [3]})  # same weights, default stats [-1, 1]
    state = torch.randn(1, 5, 4)
    with torch.no_grad():
        a = model.encode(state, None, {"goal": raw}).cond
        b = reference.encode(state, None, {"goal": torch.zeros(1, 3)}).cond
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_timestep_embedding_is_cos_sin_of_scaled_time() -> None:
    emb = timestep_embedding(torch.tensor([0.0, 0.5]), dim=8)
    torch.testing.assert_close(emb[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    freqs = torch.exp(-torch.log(torch.tensor(10000.0)) * torch.arange(4) / 4)
    torch.testing.assert_close(emb[1, :4], torch.cos(500.0 * freqs))


def test_camera_encoder_is_frozen_and_stays_in_eval_mode() -> None:
    cams = [{"name": "top", "width": 32, "height": 24}, {"name": "wrist", "width": 32, "height": 24}]
    model = ABPolicyModel(ModelConfig(**SMALL, cameras=cams, vit=TINY_VIT))
    vit_params = {id(p) for p in model.encoder.vit.parameters()}
    assert vit_params and not vit_params & {id(p) for p in model.trainable_parameters()}
    model.train()
    assert not model.encoder.vit.training and model.encoder.training
    # 4 x 3 patches of 8 px + the class token, per camera, plus the 5 state tokens
    assert model.encoder.num_tokens == 5 + 2 * (12 + 1)
    condition = model.encode(torch.randn(2, 5, 4), torch.rand(2, 2, 3, 24, 32))
    assert condition.kv[0][0].shape == (2, 4, 31, 8)


def test_vit_weights_load_from_a_path(tmp_path: Path) -> None:
    cams = [{"name": "top", "width": 32, "height": 24}]
    source = ABPolicyModel(ModelConfig(**SMALL, cameras=cams, vit=TINY_VIT))
    path = tmp_path / "vit.pth"
    torch.save(source.encoder.vit.state_dict(), path)
    loaded = ABPolicyModel(ModelConfig(**SMALL, cameras=cams, vit={**TINY_VIT, "weights": str(path)}))
    for (name, a), (_, b) in zip(source.encoder.vit.state_dict().items(), loaded.encoder.vit.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    wrong_shape = tmp_path / "wrong_shape.pth"
    torch.save({**source.encoder.vit.state_dict(), "blocks.0.attn.qkv.weight": torch.zeros(3, 3)}, wrong_shape)
    with pytest.raises(ValueError, match="(?s)do not match the configured ViT.*size mismatch for blocks.0.attn.qkv.weight"):
        ABPolicyModel(ModelConfig(**SMALL, cameras=cams, vit={**TINY_VIT, "weights": str(wrong_shape)}))
    partial = tmp_path / "partial.pth"
    state = source.encoder.vit.state_dict()
    del state["blocks.1.mlp.fc2.weight"]
    torch.save(state, partial)
    with pytest.raises(ValueError, match="missing \\['blocks.1.mlp.fc2.weight'\\]"):
        ABPolicyModel(ModelConfig(**SMALL, cameras=cams, vit={**TINY_VIT, "weights": str(partial)}))


def test_config_round_trip_and_validation() -> None:
    cfg = ModelConfig(**SMALL, cameras=[{"name": "top", "width": 32, "height": 24}], extras={"goal": [3]})
    again = ModelConfig.from_dict(cfg.to_dict())
    assert again == cfg
    with pytest.raises(ValueError, match="extra name 'state' must be an identifier other than"):
        ModelConfig(**SMALL, extras={"state": [3]})
    with pytest.raises(ValueError, match="extra name 'my goal'"):
        ModelConfig(**SMALL, extras={"my goal": [3]})
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(**{**SMALL, "heads": 5})
    with pytest.raises(ValueError, match="one frame size"):
        ModelConfig(**SMALL, cameras=[{"name": "a", "width": 32, "height": 24}, {"name": "b", "width": 16, "height": 24}])
