"""The official side of the importer's tests, run as a subprocess against a checkout (stand-in or real).

``python official_side.py checkpoint --code C --config CFG --backbone DIR --cameras a,b --out CKPT --seed S``
builds the official ``CAGE`` the way the paper's ``infer_realtime.py`` does (written here from its
``initialize_model``, not taken from the importer), with seeded random weights (batch-norm statistics
included), and saves its state dict as the official training does.

``python official_side.py sample --code C --config CFG --stats STATS --backbone DIR --cameras a,b
--checkpoint CKPT --requests REQ.json --out OUT.json`` answers each request with the official inference
path: the state normalized by the official ``StateActionNorm`` over the action statistics times
``stats_scale_factor``, each RGB frame through torchvision's ``CenterCrop`` + ``Resize`` on 0..255 floats,
then / 255 (the official ``build_img_preprocess`` at inference), ``preprocess_obs``, the official sampling
loop from the request's noise (``abp_train.noise.server_noise``), and the official denormalization.
A subprocess keeps the checkout's top-level ``model`` / ``utils`` modules out of the test process.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn

TRAIN = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(TRAIN))


def build(args) -> tuple[nn.Module, dict]:
    sys.path.insert(0, str(Path(args.code).resolve()))
    from transformers import AutoConfig, AutoModel

    from model.diffusion.conditional_unet1d import CondDiT
    from model.perceiver import ImgObsPerceiver
    from model.policy import CAGE
    from model.wrapper import DinoV2EncoderWrapper

    conf = yaml.safe_load(Path(args.config).read_text())
    cameras = args.cameras.split(",")
    dino = AutoModel.from_config(AutoConfig.from_pretrained(args.backbone, local_files_only=True))
    dino.encoder.layer = dino.encoder.layer[: conf["image_backbone_used_layers"]]
    obs_dim = conf["model"]["obs_dim"]
    pre = conf["dataset"]["preprocess"]
    model = CAGE(
        nn.ModuleDict({"cam_high": DinoV2EncoderWrapper(dino, pooled=conf["model"]["image_encoder"]["pooled"], out_dim=obs_dim)}),
        ImgObsPerceiver(initial_n=int(pre["img_size"] / pre["img_patch_size"]) ** 2, in_channels=obs_dim * len(cameras),
                        out_channels=obs_dim, mid_channels=obs_dim),
        CondDiT(input_dim=conf["action_dim"], input_len=conf["b_spline_ctrl_n"], obs_dim=obs_dim, num_blocks=args.blocks,
                conv_kernel_size=3, num_norm_groups=8, num_attn_heads=8, self_attn_masks=None),
        obs_dim=obs_dim,
        obs_horizon=conf["qpos_obs_horizon"],
        obs_num=len(cameras),
        obs_image_keys=[f"/observations/images/{c}" for c in cameras],
    )
    return model.eval(), conf


def checkpoint(args) -> None:
    torch.manual_seed(args.seed)
    model, _ = build(args)
    with torch.no_grad():
        for name, buf in model.named_buffers():
            if name.endswith("running_mean"):
                buf.copy_(0.1 * torch.randn_like(buf))
            elif name.endswith("running_var"):
                buf.copy_(1.0 + 0.2 * torch.rand_like(buf))
        for p in model.parameters():  # away from the zero / identity inits, so that every block matters
            p.add_(0.05 * torch.randn_like(p))
    torch.save(model.state_dict(), args.out)


def sample(args) -> None:
    from torchvision import transforms as T

    from abp_train.noise import server_noise

    model, conf = build(args)
    model.load_state_dict(torch.load(args.checkpoint, map_location="cpu", weights_only=True))
    from utils.data_utils import StateActionNorm

    stats = json.loads(Path(args.stats).read_text())["action"]
    f = conf["stats_scale_factor"]
    normer = StateActionNorm(min_val=[v * f for v in stats["min"]], max_val=[v * f for v in stats["max"]], target_range="-1_1")
    pre = conf["dataset"]["preprocess"]
    images_tf = T.Compose([T.CenterCrop(tuple(pre["img_crop"])), T.Resize((pre["img_size"], pre["img_size"]))])
    cameras = args.cameras.split(",")
    n, d = conf["b_spline_ctrl_n"], conf["action_dim"]
    results = []
    for req in json.loads(Path(args.requests).read_text())["requests"]:
        batch = {"/observations/qpos": normer.normalize(torch.tensor(req["state"], dtype=torch.float32)[None])}
        for cam in cameras:
            frame = torch.tensor(np.asarray(req["images"][cam], dtype=np.uint8)).permute(2, 0, 1)[None].float()
            batch[f"/observations/images/{cam}"] = (images_tf(frame) / 255.0)[:, None]
        steps = req.get("steps", conf["denoise_infer_steps"])
        z = torch.from_numpy(server_noise(req["seed"], n, d))[None]
        with torch.no_grad():
            obs_emb, qpos_emb = model.preprocess_obs(batch)
            t_vals = torch.linspace(0.0, 1.0, steps + 1)
            for i in range(steps):
                t = torch.full((1,), t_vals[i])
                r = torch.full((1,), t_vals[i + 1])
                v = model(t, z, obs_emb=obs_emb, qpos_emb=qpos_emb)
                z = z - (t - r)[:, None, None] * v
            points = normer.denormalize(z)[0]
        results.append(points.double().tolist())
    Path(args.out).write_text(json.dumps({"control_points": results}))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=["checkpoint", "sample"])
    for flag in ("--code", "--config", "--backbone", "--cameras", "--out"):
        p.add_argument(flag, required=True)
    p.add_argument("--stats")
    p.add_argument("--checkpoint")
    p.add_argument("--requests")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--blocks", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    checkpoint(args) if args.what == "checkpoint" else sample(args)


if __name__ == "__main__":
    main()
