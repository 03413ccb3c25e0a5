"""Reference control points for server parity: PyTorch (checkpoint) and ONNX (package) agree per seed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from abp_train.export import PARITY_TOLERANCE, export_package
from abp_train.noise import server_noise
from abp_train.sample import main as sample_main
from abp_train.train import load_checkpoint, main as train_main

from conftest import FIXTURES


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("sample")
    run = root / "run"
    assert train_main(["--data", str(FIXTURES / "sim"), "--out", str(run), "--steps", "20", "--hidden", "32",
                       "--depth", "2", "--heads", "4", "--history-steps", "4", "--horizon-steps", "8",
                       "--num-control-points", "6", "--state-history", "3", "--threads", "1", "--no-progress",
                       "--lr", "3e-3", "--warmup-steps", "2"]) == 0
    ckpt = run / "checkpoints" / "last.pt"
    model, spec, _ = load_checkpoint(ckpt)
    export_package(model, spec, root / "pkg")
    return ckpt, root / "pkg"


def requests() -> list[dict]:
    rng = np.random.default_rng(3)
    out = []
    for seed in (0, 42, 2**64 - 1):
        state = rng.uniform(-1.0, 2.5, (3, 3))  # raw units, partly outside the training range
        out.append({"state": state.tolist(), "extras": {"block": rng.normal(size=3).tolist()}, "seed": seed})
    out[1]["steps"] = 3
    return out


def run_cli(args: list[str], capsys) -> dict:
    assert sample_main(args) == 0
    return json.loads(capsys.readouterr().out)


def test_pytorch_and_onnx_references_agree_per_seed(trained, tmp_path: Path, capsys) -> None:
    ckpt, pkg = trained
    req = tmp_path / "req.json"
    req.write_text(json.dumps({"requests": requests()}))
    torch_out = run_cli(["--checkpoint", str(ckpt), "--requests", str(req)], capsys)["results"]
    onnx_out = run_cli(["--package", str(pkg), "--requests", str(req)], capsys)["results"]
    assert [r["seed"] for r in torch_out] == [0, 42, 2**64 - 1]
    assert [r["steps"] for r in torch_out] == [10, 3, 10]
    spec = load_checkpoint(ckpt)[1]
    half_range = (spec.action_max - spec.action_min) / 2
    for a, b in zip(torch_out, onnx_out):
        np.testing.assert_array_equal(np.asarray(a["noise"], np.float32), server_noise(a["seed"], 6, 2))
        pa, pb = np.asarray(a["control_points"]), np.asarray(b["control_points"])
        assert pa.shape == (6, 2)
        assert np.abs((pa - pb) / half_range).max() < PARITY_TOLERANCE
    # Different seeds give different chunks for the same model.
    assert np.abs(np.asarray(torch_out[0]["control_points"]) - np.asarray(torch_out[2]["control_points"])).max() > 1e-3


def test_bad_requests_name_the_field(trained, tmp_path: Path, capsys) -> None:
    _, pkg = trained
    bad = requests()[:1]
    bad[0]["state"] = bad[0]["state"][:2]
    req = tmp_path / "bad.json"
    req.write_text(json.dumps({"requests": bad}))
    assert sample_main(["--package", str(pkg), "--requests", str(req)]) == 2
    assert "requests[0].state: expected [3, 3], got [2, 3]" in capsys.readouterr().err
    no_seed = requests()[:1]
    del no_seed[0]["seed"]
    req.write_text(json.dumps({"requests": no_seed}))
    assert sample_main(["--package", str(pkg), "--requests", str(req)]) == 2
    assert "requests[0].seed: required" in capsys.readouterr().err
    req.write_text("[]")
    assert sample_main(["--package", str(pkg), "--requests", str(req)]) == 2


def test_image_files_load_as_pixels_over_255_and_bad_files_are_named(tmp_path: Path) -> None:
    from PIL import Image

    from abp_train.sample import RequestError, load_requests

    pixels = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3) * 4
    Image.fromarray(pixels, "RGB").save(tmp_path / "a.png")
    Image.fromarray(pixels[..., 0], "L").save(tmp_path / "grey.png")
    req = tmp_path / "req.json"
    req.write_text(json.dumps({"requests": [{"seed": 1, "image_files": ["a.png", "a.png"]}]}))
    images = np.asarray(load_requests(req)[0]["images"], dtype=np.float32)
    assert images.shape == (2, 3, 4, 5)
    # Channel-first, and exactly what the server computes: f32(byte) / 255.
    np.testing.assert_array_equal(images[1], pixels.transpose(2, 0, 1).astype(np.float32) / np.float32(255))
    for files, want in [(["missing.png"], "missing.png"), (["grey.png"], "grey.png is L, expected RGB8")]:
        req.write_text(json.dumps({"requests": [{"seed": 1, "image_files": files}]}))
        with pytest.raises(RequestError, match=want):
            load_requests(req)
