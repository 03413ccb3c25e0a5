"""Fixtures of the official-code importer's tests (``abp_train.import_official``), run in train/.venv.

- The checkout is the stand-in (``standin/``, with ``standin_site/`` on the subprocesses' PYTHONPATH for
  its ``transformers``), or, by hand, a real checkout of teee000/ABPolicy-code named by
  ``$ABP_OFFICIAL_CHECKOUT`` (run in a venv with its requirements; train/README.md, "The paper's own model").
- ``small_policy``: a small config, statistics and image-backbone config.json written per session, and a
  random-weight checkpoint of the official ``CAGE`` saved by ``official_side.py`` from the checkout's classes.
- ``run_import``: ``python -m abp_train.import_official`` as a subprocess, the way a user runs it.
- ``abp_server``: the real ``abp-server`` with the harness of the abpolicy tests (python/tests/conftest.py;
  the binary is ``$ABP_TEST_SERVER_BIN``, else target/debug/abp-server; a missing one fails the test).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
TRAIN = HERE.parents[1]
REPO = TRAIN.parent
STANDIN = HERE / "standin"
STANDIN_SITE = HERE / "standin_site"
#: A real checkout to test against instead of the stand-in (by hand; see train/README.md).
REAL_CHECKOUT = os.environ.get("ABP_OFFICIAL_CHECKOUT")
#: With a real checkout: ``1`` uses its own configs/cage.yaml and assets/dataset_stats.json, a
#: dinov2-base-shaped backbone (:data:`PAPER_BACKBONE_CONFIG`), six DiT blocks and 640 x 480 frames
#: (the paper's policy at full size, random weights) instead of the small policy.
PAPER_SIZE = os.environ.get("ABP_OFFICIAL_PAPER_SIZE") == "1"
CAMERAS = "cam_high_left,cam_high_right"
#: Camera frames (width x height) larger than the crop in one direction, so the crop and the resize matter.
CAMERA_W, CAMERA_H = (640, 480) if PAPER_SIZE else (96, 72)

#: A small config with the keys the importer reads: crop 72 x 72 of the 96 x 72 frame, resized to 56
#: (4 x 4 patches of 14), P = 4, H = 12, N = 6, 4 states of history, 10 steps, obs_dim 32.
SMALL_CONFIG = """\
qpos_obs_horizon: 4
img_obs_horizon: 1
action_history_horizon: 4
action_horizon: 12
execute_action_horizon: 6
use_bspline_flag: true
b_spline_ctrl_n: 6
b_spline_k: 3
action_dim: 7
dataset:
  meta_data: {in_hand_views: 0, fixed_views: 1}
  preprocess: {img_crop: [72, 72], img_size: 56, img_patch_size: 14}
denoise_infer_steps: 10
stats_scale_factor: 1.05
image_backbone_used_layers: 2
model:
  name: attn_unet
  obs_dim: 32
  image_encoder: {name: facebook/dinov2-base, pooled: false}
"""
#: A DINOv2 config (valid for transformers' Dinov2Config and the stand-in): patch 14, 3 blocks, position
#: embeddings for 98 px (7 x 7 patches), which the backbone resizes to the 56 px frames' 4 x 4 grid (as
#: dinov2-base's 518 px grid is resized to the paper's 224 px frames).
BACKBONE_CONFIG = {
    "model_type": "dinov2", "hidden_size": 32, "num_hidden_layers": 3, "num_attention_heads": 2,
    "mlp_ratio": 2, "patch_size": 14, "image_size": 98, "num_channels": 3,
}
#: facebook/dinov2-base's architecture (hidden 768, 12 blocks of 12 heads, patch 14, 518 px grid).
PAPER_BACKBONE_CONFIG = {
    "model_type": "dinov2", "hidden_size": 768, "num_hidden_layers": 12, "num_attention_heads": 12,
    "mlp_ratio": 4, "patch_size": 14, "image_size": 518, "num_channels": 3, "layerscale_value": 1.0,
    "layer_norm_eps": 1e-6, "hidden_act": "gelu", "qkv_bias": True, "use_swiglu_ffn": False,
}
#: Action statistics of a 7-dimensional arm (6 joints, gripper), before the config's 1.05 factor.
STATS = {
    "qpos": {"min": [-1.0] * 7, "max": [1.0] * 7},
    "action": {
        "min": [-0.65, 0.01, -1.9, -0.3, -0.26, -1.05, 0.0],
        "max": [0.02, 2.26, -0.01, 0.8, 0.57, 0.13, 1.0],
    },
}


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # served_package.py
from served_package import abp_server  # noqa: E402,F401 - the fixture, offered to these tests


def checkout() -> Path:
    """The official checkout under test."""
    return Path(REAL_CHECKOUT).resolve() if REAL_CHECKOUT else STANDIN


def _env() -> dict:
    env = dict(os.environ)
    if not REAL_CHECKOUT:
        env["PYTHONPATH"] = os.pathsep.join([str(STANDIN_SITE), *filter(None, [env.get("PYTHONPATH")])])
    return env


def run_import(*args: str | Path) -> subprocess.CompletedProcess:
    """``python -m abp_train.import_official ARGS`` in train/ (stdout and stderr captured)."""
    return subprocess.run(
        [sys.executable, "-m", "abp_train.import_official", *map(str, args)],
        cwd=TRAIN, capture_output=True, text=True, timeout=900, env=_env(),
    )


def run_side(*args: str | Path) -> None:
    """``official_side.py ARGS`` (the official classes, in their own process)."""
    result = subprocess.run(
        [sys.executable, str(HERE / "official_side.py"), *map(str, args)],
        cwd=TRAIN, capture_output=True, text=True, timeout=900, env=_env(),
    )
    assert result.returncode == 0, result.stderr[-3000:]


@dataclass
class SmallPolicy:
    """The inputs of an import: config, statistics, backbone directory and checkpoint."""

    root: Path
    config: Path
    stats: Path
    backbone: Path
    checkpoint: Path
    #: ``CondDiT`` blocks of the checkpoint (the importer reads the count from the weights).
    blocks: int = 2

    def import_args(self, out: Path) -> list:
        """The importer's arguments for this policy (checkout under test, the small camera)."""
        return [
            "--code", checkout(), "--config", self.config, "--checkpoint", self.checkpoint, "--stats", self.stats,
            "--backbone", self.backbone, "--camera-size", f"{CAMERA_W}x{CAMERA_H}", "--cameras", CAMERAS, "--out", out,
        ]

    def side_args(self) -> list:
        """``official_side.py``'s common arguments."""
        return ["--code", checkout(), "--config", self.config, "--backbone", self.backbone, "--cameras", CAMERAS,
                "--blocks", self.blocks]


@pytest.fixture(scope="session")
def small_policy(tmp_path_factory) -> SmallPolicy:
    """Config, statistics, backbone config and a seeded random-weight checkpoint of the official CAGE."""
    root = tmp_path_factory.mktemp("official")
    if PAPER_SIZE:
        assert REAL_CHECKOUT, "ABP_OFFICIAL_PAPER_SIZE=1 needs ABP_OFFICIAL_CHECKOUT"
        shutil.copy(checkout() / "configs" / "cage.yaml", root / "cage.yaml")
        shutil.copy(checkout() / "assets" / "dataset_stats.json", root / "dataset_stats.json")
    else:
        (root / "cage.yaml").write_text(SMALL_CONFIG)
        (root / "dataset_stats.json").write_text(json.dumps(STATS))
    (root / "backbone").mkdir()
    (root / "backbone" / "config.json").write_text(json.dumps(PAPER_BACKBONE_CONFIG if PAPER_SIZE else BACKBONE_CONFIG))
    policy = SmallPolicy(
        root, root / "cage.yaml", root / "dataset_stats.json", root / "backbone", root / "final_model_0.bin",
        blocks=6 if PAPER_SIZE else 2,
    )
    run_side("checkpoint", *policy.side_args(), "--out", policy.checkpoint, "--seed", "3")
    return policy
