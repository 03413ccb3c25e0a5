"""The ResNet + spatial-softmax camera backbone: keypoints in closed form, tokens, training and export."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from abp_train.export import PARITY_TOLERANCE, check_parity, export_package
from abp_train.model import ABPolicyModel, ModelConfig, randomize_weights
from abp_train.package import PolicySpec
from abp_train.train import load_checkpoint, main
from abp_train.vision import ResNetConfig, ResNetKeypoints, SpatialSoftmax

from conftest import FIXTURES
from test_export import spec_for

SMALL = dict(action_dim=3, state_dim=4, num_control_points=6, state_history=5, hidden=32, depth=1, heads=4)
CAMS = [{"name": "top", "width": 32, "height": 24}, {"name": "wrist", "width": 32, "height": 24}]
TINY_RESNET = {"channels": [8, 8, 16], "keypoints": 4, "groups": 4}


def test_spatial_softmax_finds_a_peak_and_centres_a_flat_map() -> None:
    soft = SpatialSoftmax(height=5, width=9)
    maps = torch.zeros(2, 2, 5, 9)
    maps[0, 0, 1, 6] = 60.0  # a peak at row 1, column 6: x = -1 + 2 * 6 / 8, y = -1 + 2 * 1 / 4
    maps[0, 1, 4, 0] = 60.0
    points = soft(maps)
    torch.testing.assert_close(points[0, 0], torch.tensor([0.5, -0.5]), atol=1e-6, rtol=0)
    torch.testing.assert_close(points[0, 1], torch.tensor([-1.0, 1.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(points[1], torch.zeros(2, 2), atol=1e-6, rtol=0)  # flat: the centre


def test_resnet_gives_one_token_per_camera_and_moves_with_the_scene() -> None:
    torch.manual_seed(0)
    net = ResNetKeypoints(ResNetConfig(**TINY_RESNET), (32, 24), out_dim=16)
    assert net.feature_size == (4, 3)  # 32 x 24 halved three times (stem + two stages)
    frames = torch.zeros(2, 3, 24, 32)
    frames[0, :, 2:6, 2:6] = 1.0
    frames[1, :, 18:22, 26:30] = 1.0
    tokens = net(frames)
    assert tokens.shape == (2, 1, 16)
    points = net.keypoints(frames)
    assert points.shape == (2, 4, 2) and points.abs().max() <= 1.0
    assert not torch.allclose(points[0], points[1])  # the bright square moved, so did the keypoints
    model = ABPolicyModel(ModelConfig(**SMALL, cameras=CAMS, camera_encoder="resnet", resnet=TINY_RESNET))
    assert model.encoder.num_tokens == 5 + 2  # state history + one token per camera
    tokens, cond = model.encoder(torch.zeros(3, 5, 4), torch.rand(3, 2, 3, 24, 32))
    assert tokens.shape == (3, 7, 32) and cond.shape == (3, 32)
    assert all(p.requires_grad for p in model.encoder.resnet.parameters())


def test_bad_resnet_settings_are_named() -> None:
    with pytest.raises(ValueError, match="camera_encoder 'cnn'"):
        ModelConfig(**SMALL, cameras=CAMS, camera_encoder="cnn")
    with pytest.raises(ValueError, match="groups 3 must divide"):
        ResNetConfig(channels=[8, 16], groups=3)
    with pytest.raises(ValueError, match="shrink to"):
        ABPolicyModel(ModelConfig(**SMALL, cameras=CAMS, camera_encoder="resnet",
                                  resnet={"channels": [8, 8, 8, 8, 8], "groups": 4}))


def test_a_resnet_policy_trains_from_scratch_and_exports_to_1e_4(tmp_path: Path) -> None:
    config = tmp_path / "run.toml"
    config.write_text(
        'name = "cam-resnet"\nsteps = 3\nhidden = 32\ndepth = 1\nheads = 2\nhistory_steps = 2\n'
        "horizon_steps = 6\nnum_control_points = 5\nstate_history = 2\nbatch_size = 4\nval_every = 2\n"
        'image_width = 32\nimage_height = 24\nthreads = 1\ncamera_encoder = "resnet"\n'
        '[resnet]\nchannels = [8, 8, 16]\nkeypoints = 4\ngroups = 4\n'
    )
    out = tmp_path / "run"
    # No ViT weights needed: the frozen-backbone check is the ViT's.
    assert main(["--config", str(config), "--data", str(FIXTURES / "hdf5"), "--out", str(out), "--no-progress",
                 "--refit-dims", "0"]) == 0
    model, spec, ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["model_config"]["camera_encoder"] == "resnet"
    assert model.encoder.resnet is not None and model.encoder.num_tokens == 2 + 1

    torch.set_num_threads(1)
    cfg = ModelConfig(**SMALL, cameras=CAMS, camera_encoder="resnet", resnet=TINY_RESNET)
    random = ABPolicyModel(cfg)
    randomize_weights(random, seed=3, std=0.1)
    package = tmp_path / "pkg"
    spec = spec_for(cfg)
    spec.extras = []
    export_package(random.eval(), spec, package)
    report = check_parity(random, PolicySpec.read(package), package, batch_sizes=(1, 3))
    assert report.ok(PARITY_TOLERANCE), report
