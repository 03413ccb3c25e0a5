"""Dynamo export to a model package: the ONNX contract, dynamic batch, and parity with PyTorch to 1e-4."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from abp_train.export import (
    PARITY_TOLERANCE,
    check_parity,
    export_package,
    load_sessions,
    main as export_main,
    onnx_sample,
)
from abp_train.flow import sample_control_points
from abp_train.model import ABPolicyModel, ModelConfig, condition_names, randomize_weights
from abp_train.package import PolicySpec
from abp_train.train import main as train_main

from conftest import FIXTURES

CAMS = [{"name": "top", "width": 32, "height": 24}, {"name": "wrist", "width": 32, "height": 24}]
CFG = dict(action_dim=3, state_dim=4, num_control_points=6, state_history=5, hidden=32, depth=2, heads=4,
           cameras=CAMS, extras={"goal": [3], "block": [2, 2]}, num_learned_tokens=2,
           vit={"patch_size": 8, "embed_dim": 32, "depth": 1, "num_heads": 2})


def spec_for(cfg: ModelConfig) -> PolicySpec:
    d = cfg.action_dim
    return PolicySpec(
        name="test", version="1", action_names=[f"j{i}" for i in range(d)], degree=3,
        num_control_points=cfg.num_control_points, history_steps=4, horizon_steps=8, control_rate_hz=30.0,
        state_dim=cfg.state_dim, state_history=cfg.state_history,
        action_min=np.array([-1.0, 0.0, 10.0]), action_max=np.array([1.0, 2.0, 30.0]),
        state_min=-np.ones(cfg.state_dim), state_max=np.ones(cfg.state_dim),
        cameras=[dict(c) for c in CAMS], extras=[{"name": k, "shape": v} for k, v in cfg.extras.items()],
        sampler_steps=5, refit_dims=[0, 1],
    )


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[ABPolicyModel, PolicySpec, Path]:
    torch.set_num_threads(1)
    cfg = ModelConfig(**CFG)
    model = ABPolicyModel(cfg)
    randomize_weights(model, seed=5, std=0.1)
    model.encoder.set_extra_normalization("goal", torch.tensor([0.0, 0.0, -3.0]), torch.tensor([1.0, 4.0, 3.0]))
    spec = spec_for(cfg)
    out = tmp_path_factory.mktemp("pkg")
    export_package(model, spec, out)
    return model.eval(), spec, out


def dims(value_info) -> list:
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


def test_package_files_and_onnx_contract(exported) -> None:
    model, spec, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["encoder.onnx", "policy.json", "velocity.onnx"]
    enc, vel = onnx.load(out / "encoder.onnx"), onnx.load(out / "velocity.onnx")
    onnx.checker.check_model(enc)
    onnx.checker.check_model(vel)
    names = condition_names(2)
    assert names == ["cond", "cross_k_0", "cross_v_0", "cross_k_1", "cross_v_1"]
    assert [i.name for i in enc.graph.input] == ["state", "images", "block", "goal"]  # extras sorted by name
    assert [o.name for o in enc.graph.output] == names
    assert [i.name for i in vel.graph.input] == ["x", "t", *names]
    assert [o.name for o in vel.graph.output] == ["v"]
    batch = dims(enc.graph.input[0])[0]
    assert isinstance(batch, str) and batch  # symbolic, not frozen to the example batch
    assert dims(enc.graph.input[0]) == [batch, 5, 4]
    assert dims(enc.graph.input[1]) == [batch, 2, 3, 24, 32]
    assert dims(enc.graph.input[2]) == [batch, 2, 2]
    tokens = 5 + 2 + 2 * (12 + 1) + 2
    assert dims(enc.graph.output[1]) == [batch, 4, tokens, 8]
    vbatch = dims(vel.graph.input[0])[0]
    assert isinstance(vbatch, str)
    assert dims(vel.graph.input[0]) == [vbatch, 6, 3] and dims(vel.graph.input[1]) == [vbatch]
    assert dims(vel.graph.output[0]) == [vbatch, 6, 3]


def test_cross_attention_keys_values_live_in_the_encoder(exported) -> None:
    _, _, out = exported
    enc, vel = onnx.load(out / "encoder.onnx"), onnx.load(out / "velocity.onnx")
    # Biases keep their module names (weights get folded into transposed constants by the optimizer).
    def biases(m, part):
        return sorted(i.name for i in m.graph.initializer if f".cross.{part}.bias" in i.name)
    # One K/V projection per DiT block, run once per request in the encoder and never per step.
    assert biases(enc, "kv") == ["model.dit.blocks.0.cross.kv.bias", "model.dit.blocks.1.cross.kv.bias"]
    assert biases(vel, "kv") == []
    assert biases(vel, "q") == ["model.dit.blocks.0.cross.q.bias", "model.dit.blocks.1.cross.q.bias"]


def test_policy_json_has_exactly_the_contract_keys(exported) -> None:
    _, spec, out = exported
    doc = json.loads((out / "policy.json").read_text())
    assert sorted(doc) == sorted(
        ["name", "version", "action_dim", "action_names", "spline", "control_rate_hz", "observation",
         "normalization", "sampler", "refit_dims", "ccr"]
    )
    assert doc["spline"] == {"degree": 3, "num_control_points": 6, "history_steps": 4, "horizon_steps": 8}
    assert doc["observation"] == {
        "state_dim": 4, "state_history": 5, "cameras": CAMS,
        "extras": [{"name": "block", "shape": [2, 2]}, {"name": "goal", "shape": [3]}],
    }
    assert doc["normalization"] == {
        "type": "minmax", "action_min": [-1.0, 0.0, 10.0], "action_max": [1.0, 2.0, 30.0],
        "state_min": [-1.0] * 4, "state_max": [1.0] * 4,
    }
    assert doc["sampler"] == {"steps": 5} and doc["refit_dims"] == [0, 1]
    assert doc["ccr"] == {"n_free": 4, "last_point_weight": 0.05}
    assert doc["action_dim"] == 3
    assert PolicySpec.read(out).to_json() == doc


def test_onnx_matches_pytorch_to_1e_4(exported) -> None:
    model, spec, out = exported
    report = check_parity(model, spec, out, batch_sizes=(1, 3, 8))
    assert report.ok(PARITY_TOLERANCE), report
    assert report.velocity_max_abs < PARITY_TOLERANCE and report.sampled_max_abs < PARITY_TOLERANCE


def test_onnx_sampler_equals_pytorch_sampler_with_the_same_noise(exported) -> None:
    model, spec, out = exported
    enc, vel = load_sessions(out)
    gen = torch.Generator().manual_seed(9)
    b = 4
    state = torch.rand((b, 5, 4), generator=gen) * 2 - 1
    images = torch.rand((b, 2, 3, 24, 32), generator=gen)
    block = torch.randn((b, 2, 2), generator=gen)
    goal = torch.rand((b, 3), generator=gen) * torch.tensor([1.0, 4.0, 6.0]) - torch.tensor([0.0, 0.0, 3.0])
    z = torch.randn((b, 6, 3), generator=gen)
    with torch.no_grad():
        condition = model.encode(state, images, {"goal": goal, "block": block})
    ref = spec.denormalize_action(sample_control_points(model, condition, z, 5).numpy().astype(np.float64))
    got = onnx_sample(enc, vel, spec, [state.numpy(), images.numpy(), block.numpy(), goal.numpy()], z.numpy(), 5)
    assert got.shape == (b, 6, 3)
    # 1e-4 in normalized units, i.e. 1e-4 of each dimension's half range in action units.
    half_range = (spec.action_max - spec.action_min) / 2
    assert np.abs((got - ref) / half_range).max() < PARITY_TOLERANCE
    # Different noise gives different control points: the sampler really uses z.
    other = onnx_sample(enc, vel, spec, [state.numpy(), images.numpy(), block.numpy(), goal.numpy()], z.numpy() + 1, 5)
    assert np.abs(other - got).max() > 1e-3


def test_large_dynamic_batch_runs(exported) -> None:
    _, spec, out = exported
    enc, vel = load_sessions(out)
    b = 64
    rng = np.random.default_rng(0)
    feeds = {"state": rng.uniform(-1, 1, (b, 5, 4)).astype(np.float32),
             "images": rng.uniform(0, 1, (b, 2, 3, 24, 32)).astype(np.float32),
             "block": rng.normal(size=(b, 2, 2)).astype(np.float32),
             "goal": rng.normal(size=(b, 3)).astype(np.float32)}
    outs = enc.run(None, feeds)
    assert outs[0].shape == (b, 32)
    v = vel.run(None, {"x": np.zeros((b, 6, 3), np.float32), "t": np.zeros(b, np.float32),
                       **{o.name: x for o, x in zip(enc.get_outputs(), outs)}})[0]
    assert v.shape == (b, 6, 3) and np.all(np.isfinite(v))


def test_checkpoint_to_package_cli(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert train_main(["--data", str(FIXTURES / "npy"), "--out", str(run), "--steps", "2", "--hidden", "16",
                       "--depth", "1", "--heads", "2", "--history-steps", "2", "--horizon-steps", "6",
                       "--num-control-points", "4", "--state-history", "2", "--threads", "1", "--no-progress",
                       "--name", "npy-policy"]) == 0
    pkg = tmp_path / "pkg"
    assert export_main(["--checkpoint", str(run / "checkpoints" / "last.pt"), "--out", str(pkg), "--steps", "7"]) == 0
    printed = capsys.readouterr().out
    assert "parity (batch [1, 3, 8])" in printed
    spec = PolicySpec.read(pkg)
    assert spec.name == "npy-policy" and spec.sampler_steps == 7 and spec.extras == [] and spec.cameras == []
    enc = onnx.load(pkg / "encoder.onnx")
    assert [i.name for i in enc.graph.input] == ["state"]


def test_spec_that_does_not_describe_the_model_is_refused(tmp_path: Path) -> None:
    cfg = ModelConfig(**CFG)
    model = ABPolicyModel(cfg)
    spec = spec_for(cfg)
    spec.extras = list(reversed(spec.extras))  # the encoder's inputs would be fed in the wrong order
    with pytest.raises(ValueError, match="policy.json extras is"):
        export_package(model, spec, tmp_path)
    spec = spec_for(cfg)
    spec.state_history = 4
    with pytest.raises(ValueError, match="policy.json state_history is 4 but the model has 5"):
        export_package(model, spec, tmp_path)
    assert list(tmp_path.iterdir()) == []
