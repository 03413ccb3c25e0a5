"""The paper's policy built from the official classes, and the two graphs abp serves of it.

:func:`build_policy` assembles the official ``CAGE`` as the paper's ``infer_realtime.py`` does (one
``DinoV2EncoderWrapper`` shared by every camera, ``ImgObsPerceiver`` over the cameras' tokens side by side,
``CondDiT`` over the B-spline control points) on the CPU and loads the checkpoint's weights into it. The
image backbone is a Hugging Face model that the official script downloads from the hub; here it is built
from a local ``config.json`` without pretrained weights (the checkpoint carries every weight).

:class:`EncoderGraph` and :class:`VelocityGraph` are what ``encoder.onnx`` and ``velocity.onnx`` compute:
the official ``preprocess_obs`` (after the official image preprocessing, :class:`CameraPreprocess`) and
the official ``forward`` on given embeddings.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from .official_checkout import ImportRefused, OfficialClasses
from .official_config import OfficialConfig

#: The image-encoder key of ``CAGE.obs_encoders`` (the one ``preprocess_obs`` uses by default).
OBS_ENCODER_KEY = "cam_high"
#: Constructor constants of ``CondDiT`` that ``infer_realtime.py`` writes out rather than configures.
DIT_CONV_KERNEL = 3
DIT_NORM_GROUPS = 8
DIT_ATTN_HEADS = 8
#: ``CondDiT`` block count the official script uses; the importer reads it from the checkpoint instead.
DIT_BLOCK_KEY = re.compile(r"^backbone\.attn_modules\.(\d+)\.")
#: Names of the encoder outputs (velocity inputs besides ``x`` and ``t``).
OBS_EMB = "obs_emb"
QPOS_EMB = "qpos_emb"


def image_key(camera: str) -> str:
    """The observation key the official code gives a camera's frames."""
    return f"/observations/images/{camera}"


#: The official state key.
QPOS_KEY = "/observations/qpos"


def build_backbone(backbone_dir: Path, layers: int) -> nn.Module:
    """The Hugging Face image backbone from a local directory's ``config.json``, random weights, its
    transformer cut to ``layers`` blocks (as the official script cuts it)."""
    config_file = Path(backbone_dir) / "config.json"
    if not config_file.is_file():
        raise ImportRefused(f"{backbone_dir}: no config.json (a local copy of the image backbone is needed offline)")
    try:
        from transformers import AutoConfig, AutoModel
    except ImportError as err:
        raise ImportRefused(f"the image backbone needs transformers: {err}") from None
    try:
        config = AutoConfig.from_pretrained(str(backbone_dir), local_files_only=True)
        model = AutoModel.from_config(config)
    except Exception as err:  # transformers' own errors: an unknown model type, a malformed config
        raise ImportRefused(f"{config_file}: transformers cannot build a model from it: {err}") from None
    blocks = getattr(getattr(model, "encoder", None), "layer", None)
    if blocks is None:
        raise ImportRefused(f"{config_file}: the model has no encoder.layer blocks to keep {layers} of")
    model.encoder.layer = blocks[:layers]
    return model


def _dit_blocks(state_dict: dict, checkpoint: Path) -> int:
    found = {int(m.group(1)) for k in state_dict if (m := DIT_BLOCK_KEY.match(k))}
    if not found:
        raise ImportRefused(f"{checkpoint}: no backbone.attn_modules.* weights: not a CAGE state dict")
    return max(found) + 1


def load_state_dict(checkpoint: Path) -> dict:
    """The checkpoint's state dict (``torch.save(model.state_dict())``, as the official training writes it)."""
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ImportRefused(f"{checkpoint}: no such checkpoint file")
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as err:  # torch's unpickler raises many kinds
        raise ImportRefused(f"{checkpoint}: not a PyTorch state dict: {str(err).splitlines()[0]}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ImportRefused(f"{checkpoint}: not a state dict of tensors")
    return state


def build_policy(
    classes: OfficialClasses,
    cfg: OfficialConfig,
    backbone: nn.Module,
    cameras: list[str],
    state_dict: dict,
    checkpoint: Path,
) -> nn.Module:
    """The official ``CAGE`` with the checkpoint's weights, in eval mode on the CPU."""
    encoder = classes.DinoV2EncoderWrapper(backbone, pooled=cfg.pooled, out_dim=cfg.obs_dim)
    perceiver = classes.ImgObsPerceiver(
        initial_n=cfg.img_patch_num,
        in_channels=len(cameras) * cfg.obs_dim,
        out_channels=cfg.obs_dim,
        mid_channels=cfg.obs_dim,
    )
    dit = classes.CondDiT(
        input_dim=cfg.action_dim,
        input_len=cfg.b_spline_ctrl_n,
        obs_dim=cfg.obs_dim,
        num_blocks=_dit_blocks(state_dict, checkpoint),
        conv_kernel_size=DIT_CONV_KERNEL,
        num_norm_groups=DIT_NORM_GROUPS,
        num_attn_heads=DIT_ATTN_HEADS,
        self_attn_masks=None,
    )
    policy = classes.CAGE(
        nn.ModuleDict({OBS_ENCODER_KEY: encoder}),
        perceiver,
        dit,
        obs_dim=cfg.obs_dim,
        obs_horizon=cfg.qpos_obs_horizon,
        obs_num=cfg.obs_num,
        obs_image_keys=[image_key(c) for c in cameras],
    )
    try:
        policy.load_state_dict(state_dict, strict=True)
    except RuntimeError as err:
        detail = " ".join(str(err).split())
        raise ImportRefused(f"{checkpoint}: the weights do not fit the config's policy: {detail[:300]}") from None
    return policy.eval()


def resize_matrix(source: int, target: int) -> torch.Tensor:
    """[target, source] matrix of torchvision's tensor ``Resize`` along one axis (bilinear, antialiased,
    ``align_corners=False``): the resize is separable and linear, so a frame's resize is exactly
    ``rows @ frame @ cols.T``. The matrix is the resize of the identity image along its rows only (the
    columns keep their size, so that pass is the identity; a one-pixel-wide image is not used: PyTorch's
    antialiased kernel treats it differently)."""
    eye = torch.eye(source, dtype=torch.float64)[None, None]
    rows = nn.functional.interpolate(eye, size=(target, source), mode="bilinear", align_corners=False, antialias=True)
    return rows[0, 0].contiguous().float()


@dataclass(frozen=True)
class CameraGeometry:
    """Where the official center crop lies in a camera frame (torchvision ``CenterCrop``'s rounding)."""

    width: int
    height: int
    crop: tuple[int, int]  # (height, width)

    @property
    def top(self) -> int:
        """First row of the crop."""
        return int(round((self.height - self.crop[0]) / 2.0))

    @property
    def left(self) -> int:
        """First column of the crop."""
        return int(round((self.width - self.crop[1]) / 2.0))


class CameraPreprocess(nn.Module):
    """The official inference preprocessing of one frame: ``CenterCrop(img_crop)``, ``Resize(img_size)``,
    divide by 255. abp-server already divides by 255; crop and resize are linear, so their order with the
    division does not matter."""

    def __init__(self, geometry: CameraGeometry, size: int) -> None:
        super().__init__()
        self.top, self.left = geometry.top, geometry.left
        self.crop = geometry.crop
        self.register_buffer("rows", resize_matrix(geometry.crop[0], size))
        self.register_buffer("cols", resize_matrix(geometry.crop[1], size))

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] in [0, 1] -> [B, 3, size, size]."""
        crop = frame[:, :, self.top : self.top + self.crop[0], self.left : self.left + self.crop[1]]
        return torch.matmul(torch.matmul(self.rows, crop), self.cols.T)


class EncoderGraph(nn.Module):
    """``encoder.onnx``: (state [B, history, 7] normalized, images [B, cams, 3, H, W]) -> (obs_emb, qpos_emb)."""

    def __init__(self, policy: nn.Module, cameras: list[str], geometry: CameraGeometry, size: int) -> None:
        super().__init__()
        self.policy = policy
        self.cameras = list(cameras)
        self.preprocess = CameraPreprocess(geometry, size)

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = {QPOS_KEY: state}
        for i, camera in enumerate(self.cameras):
            batch[image_key(camera)] = self.preprocess(images[:, i])[:, None]  # B, N = 1 frame, 3, S, S
        obs_emb, qpos_emb = self.policy.preprocess_obs(batch)
        return obs_emb, qpos_emb


class VelocityGraph(nn.Module):
    """``velocity.onnx``: the official ``CAGE.forward(t, x, obs_emb=, qpos_emb=)`` as (x, t, obs_emb, qpos_emb)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs_emb: torch.Tensor, qpos_emb: torch.Tensor) -> torch.Tensor:
        return self.policy(t, x, obs_emb=obs_emb, qpos_emb=qpos_emb)
