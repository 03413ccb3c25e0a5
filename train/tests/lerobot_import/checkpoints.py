"""Small LeRobot ACT and Diffusion Policy checkpoints with random weights, written by LeRobot itself.

Each is built from LeRobot's own config class (no pretrained backbone: nothing is downloaded), with
seeded random weights and normalization statistics chosen here, and saved with LeRobot's
``save_pretrained`` (the policy, then its pre- and post-processor pipelines), exactly the layout of a
``pretrained_model`` directory LeRobot's training writes. The weights are LeRobot's own initialization under
``torch.manual_seed(seed)``. One 96 x 96 camera ``top``, 7-D state, 7-D action.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.act.processor_act import make_act_pre_post_processors
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

STATE_DIM = 7
ACTION_DIM = 7
IMAGE_HW = 96
CAMERA = "top"
IMAGE_KEY = f"observation.images.{CAMERA}"
#: ACT: chunk_size actions from the observation's tick.
ACT_CHUNK = 16
#: Diffusion Policy: horizon, observation steps, executed steps, DDIM steps.
DP_HORIZON = 16
DP_OBS_STEPS = 2
DP_ACTION_STEPS = 8
DP_INFERENCE_STEPS = 10


def features() -> tuple[dict, dict]:
    """LeRobot input and output features of the test policies."""
    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_HW, IMAGE_HW)),
    }
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}


def dataset_stats(seed: int) -> dict[str, dict[str, torch.Tensor]]:
    """Statistics as a LeRobot dataset holds them (min, max, mean, std; images per channel [3, 1, 1])."""
    rng = np.random.default_rng(seed)

    def vector(center: float, half: float) -> dict[str, np.ndarray]:
        mean = rng.uniform(-0.5, 0.5, STATE_DIM) + center
        return {
            "mean": mean,
            "std": rng.uniform(0.3, 1.5, STATE_DIM),
            "min": mean - half - rng.uniform(0.0, 0.5, STATE_DIM),
            "max": mean + half + rng.uniform(0.0, 0.5, STATE_DIM),
        }

    image = {
        "mean": np.array([0.45, 0.40, 0.50]).reshape(3, 1, 1),
        "std": np.array([0.22, 0.25, 0.20]).reshape(3, 1, 1),
        "min": np.zeros((3, 1, 1)),
        "max": np.ones((3, 1, 1)),
    }
    raw = {"observation.state": vector(0.3, 2.0), IMAGE_KEY: image, "action": vector(-0.2, 3.0)}
    return {k: {s: torch.tensor(v, dtype=torch.float32) for s, v in d.items()} for k, d in raw.items()}


def act_config() -> ACTConfig:
    """A small ACT: dim_model 64, one encoder and one decoder layer, resnet18 without pretrained weights."""
    inputs, outputs = features()
    return ACTConfig(
        input_features=inputs,
        output_features=outputs,
        chunk_size=ACT_CHUNK,
        n_action_steps=ACT_CHUNK,
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )


def diffusion_config(scheduler: str = "DDIM") -> DiffusionConfig:
    """A small Diffusion Policy: U-Net (32, 64), resnet18 with GroupNorm, 84 x 84 centre crop, DDIM 10 steps."""
    inputs, outputs = features()
    return DiffusionConfig(
        input_features=inputs,
        output_features=outputs,
        n_obs_steps=DP_OBS_STEPS,
        horizon=DP_HORIZON,
        n_action_steps=DP_ACTION_STEPS,
        drop_n_last_frames=DP_HORIZON - DP_ACTION_STEPS - DP_OBS_STEPS + 1,
        crop_shape=(84, 84),
        down_dims=(32, 64),
        kernel_size=3,
        n_groups=8,
        diffusion_step_embed_dim=32,
        spatial_softmax_num_keypoints=16,
        noise_scheduler_type=scheduler,
        num_train_timesteps=100,
        num_inference_steps=DP_INFERENCE_STEPS,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )


def save(policy, pre, post, out: Path) -> Path:
    """LeRobot's save_pretrained of the policy and both processor pipelines into ``out``."""
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def write_act(out: Path, seed: int = 0, stats: dict | None = None) -> Path:
    """An ACT checkpoint directory (``stats`` None: :func:`dataset_stats`)."""
    torch.manual_seed(seed)
    cfg = act_config()
    policy = ACTPolicy(cfg)
    pre, post = make_act_pre_post_processors(cfg, dataset_stats=dataset_stats(seed) if stats is None else stats)
    return save(policy, pre, post, out)


def write_diffusion(out: Path, seed: int = 1, scheduler: str = "DDIM") -> Path:
    """A Diffusion Policy checkpoint directory."""
    torch.manual_seed(seed)
    cfg = diffusion_config(scheduler)
    policy = DiffusionPolicy(cfg)
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=dataset_stats(seed))
    return save(policy, pre, post, out)
