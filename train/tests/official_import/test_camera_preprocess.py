"""The encoder graph's image preprocessing equals the official one: torchvision's ``CenterCrop`` then
antialiased bilinear ``Resize`` of the 0..255 frame, divided by 255 (``build_img_preprocess`` at inference).

:class:`CameraPreprocess` is a crop and two matrix products (so that it exports to plain ONNX); the
reference here is torchvision itself. Float32 on both sides; measured 8.4e-6 for the paper's frames
(640 x 480, crop 480, 224 px) and 2.1e-6 for the tests' (96 x 72, crop 72, 56 px), in [0, 1] pixel units.
"""

from __future__ import annotations

import pytest
import torch
from torchvision import transforms as T

from abp_train.official_policy import CameraGeometry, CameraPreprocess

TOLERANCE = 2e-5


@pytest.mark.parametrize(
    "width,height,crop,size",
    [(640, 480, (480, 480), 224), (96, 72, (72, 72), 56), (97, 75, (60, 70), 40), (48, 48, (40, 40), 56)],
)
def test_matches_torchvision_center_crop_and_resize(width, height, crop, size) -> None:
    gen = torch.Generator().manual_seed(width * height)
    frames = torch.randint(0, 256, (2, 3, height, width), generator=gen).float()
    theirs = T.Compose([T.CenterCrop(crop), T.Resize((size, size))])(frames) / 255.0
    ours = CameraPreprocess(CameraGeometry(width, height, crop), size)(frames / 255.0)
    assert ours.shape == theirs.shape == (2, 3, size, size)
    assert float((ours - theirs).abs().max()) <= TOLERANCE
