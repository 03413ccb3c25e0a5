"""The DiT-sized benchmark package: the architecture issue 3 asks for, exported and loadable at every batch."""

from __future__ import annotations

from pathlib import Path

import onnx

from abp_train.bench_model import bench_config, bench_spec, build_bench_model
from abp_train.export import check_parity, export_package


def test_bench_config_has_the_issue_3_sizes() -> None:
    cfg = bench_config()
    assert (cfg.hidden, cfg.depth, cfg.heads) == (512, 6, 8)
    assert (cfg.num_control_points, cfg.action_dim, cfg.state_dim, cfg.state_history) == (8, 7, 7, 8)
    assert cfg.cameras == [] and cfg.extras == {}
    model = build_bench_model(cfg)
    assert model.encoder.num_tokens == 256  # 8 state tokens + 248 learned tokens
    spec = bench_spec()
    assert spec.encoder_input_names() == ["state"] and spec.sampler_steps == 10


def test_reduced_bench_package_exports_and_runs_every_batch(tmp_path: Path) -> None:
    # Same structure with a narrow width, so the test exports in seconds; 256 tokens kept.
    model = build_bench_model(bench_config(hidden=64, depth=2, heads=8))
    spec = bench_spec(steps=3)
    export_package(model, spec, tmp_path)
    enc = onnx.load(tmp_path / "encoder.onnx")
    k0 = next(o for o in enc.graph.output if o.name == "cross_k_0")
    assert [d.dim_value for d in k0.type.tensor_type.shape.dim][1:] == [8, 256, 8]
    # The batch sizes of the server benchmark: ONNX Runtime equals PyTorch at each (sampler included).
    report = check_parity(model, spec, tmp_path, batch_sizes=(1, 4, 16, 64))
    assert report.batch_sizes == [1, 4, 16, 64]
    assert report.ok(), report
