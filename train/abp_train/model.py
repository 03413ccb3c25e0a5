"""The ABPolicy network: an observation encoder and a conditional DiT velocity field over control points.

Split the way the runtime runs it (DESIGN.md "Model package"): the encoder runs once per request and the
velocity model K times, so everything that depends only on the observation lives in the encoder:

- :class:`ObservationEncoder` turns the observation into condition tokens: a state-history MLP with a
  learned per-step (time) embedding gives one token per history step; each extra observation tensor is
  embedded as one token (extras arrive raw, so their min-max normalization is a buffer inside the model);
  an optional frozen DINOv2-style ViT (built locally with ``timm``) gives patch tokens per camera; an
  optional bank of learned tokens adds capacity. A few self-attention layers mix all tokens, and their
  mean gives a global condition vector ``cond``.
- :meth:`ABPolicyModel.encode` returns ``cond`` plus, for every DiT block, the cross-attention keys and
  values of the condition tokens, already split into heads ([B, heads, M, head_dim]).
- :class:`DiTVelocity` is the DiT of the paper: control-point tokens with a learned position embedding,
  adaLN-Zero conditioning on the flow time (sinusoidal embedding + MLP, plus ``cond``), self-attention over
  control points, cross-attention to the observation tokens (keys/values precomputed), an MLP, and a final
  adaLN + linear layer to the action dimension.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .vision import ResNetConfig, ResNetKeypoints

#: ImageNet mean and std (RGB), the input normalization of DINOv2.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Scale of the flow time before the sinusoidal embedding (t in [0, 1] -> [0, 1000], as in DiT/SD3).
TIME_EMBED_SCALE = 1000.0
#: Width of the sinusoidal time embedding fed to the time MLP.
TIME_EMBED_FREQ_DIM = 256
#: Encoder input names of the contract, which an extra must not take.
RESERVED_INPUT_NAMES = frozenset({"state", "images"})


@dataclass
class CameraSpec:
    """One camera of the observation: its name and the frame size the encoder expects."""

    name: str
    width: int
    height: int


@dataclass
class VitConfig:
    """A DINOv2-style ViT (timm ``VisionTransformer``); defaults are ViT-S/14 at 224 x 224."""

    patch_size: int = 14
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    init_values: float = 1e-5
    num_reg_tokens: int = 0
    weights: str | None = None
    frozen: bool = True


@dataclass
class ModelConfig:
    """Sizes of the whole policy network (all configurable; defaults are a small CPU-trainable model)."""

    action_dim: int
    state_dim: int
    num_control_points: int = 8
    state_history: int = 8
    cameras: list[CameraSpec] = field(default_factory=list)
    extras: dict[str, list[int]] = field(default_factory=dict)
    hidden: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    encoder_layers: int = 1
    num_learned_tokens: int = 0
    #: Camera backbone: ``"vit"`` (DINOv2-style, patch tokens) or ``"resnet"`` (keypoints, one token per
    #: camera; :mod:`abp_train.vision`).
    camera_encoder: str = "vit"
    vit: VitConfig = field(default_factory=VitConfig)
    resnet: ResNetConfig = field(default_factory=ResNetConfig)

    def __post_init__(self) -> None:
        self.cameras = [c if isinstance(c, CameraSpec) else CameraSpec(**c) for c in self.cameras]
        self.extras = {k: [int(s) for s in v] for k, v in sorted(self.extras.items())}
        if isinstance(self.vit, dict):
            self.vit = VitConfig(**self.vit)
        if isinstance(self.resnet, dict):
            self.resnet = ResNetConfig(**self.resnet)
        if self.camera_encoder not in ("vit", "resnet"):
            raise ValueError(f"camera_encoder {self.camera_encoder!r} must be 'vit' or 'resnet'")
        for name in self.extras:
            if name in RESERVED_INPUT_NAMES or not name.isidentifier():
                raise ValueError(
                    f"extra name {name!r} must be an identifier other than {sorted(RESERVED_INPUT_NAMES)}"
                    " (it becomes an encoder input name)"
                )
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        sizes = {(c.width, c.height) for c in self.cameras}
        if len(sizes) > 1:
            raise ValueError(f"all cameras must share one frame size, got {sorted(sizes)}")

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.hidden // self.heads

    def to_dict(self) -> dict:
        """A JSON-ready dict (round-trips through ``ModelConfig.from_dict``)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        """The config a ``to_dict`` wrote."""
        return ModelConfig(**d)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Scaled dot-product attention on [B, heads, L, head_dim] tensors (explicit ops: exports to plain ONNX)."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    weights = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * scale, dim=-1)
    return torch.matmul(weights, v)


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[B, L, heads * hd] -> [B, heads, L, hd]."""
    b, n, c = x.shape
    return x.reshape(b, n, heads, c // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[B, heads, L, hd] -> [B, L, heads * hd]."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN modulation of tokens [B, L, C] by per-sample shift and scale [B, C]."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def timestep_embedding(t: torch.Tensor, dim: int = TIME_EMBED_FREQ_DIM) -> torch.Tensor:
    """Sinusoidal embedding [B, dim] of flow times t [B] in [0, 1]."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    )
    args = (t.float() * TIME_EMBED_SCALE)[:, None] * freqs[None, :]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class Mlp(nn.Module):
    """Linear -> GELU (tanh) -> Linear."""

    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused QKV projection."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        out = attention(split_heads(q, self.heads), split_heads(k, self.heads), split_heads(v, self.heads))
        return self.proj(merge_heads(out))


class CrossAttention(nn.Module):
    """Cross-attention from control-point tokens to condition tokens; keys/values come precomputed."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def keys_values(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values [B, heads, M, hd] of condition tokens [B, M, C] (run once, in the encoder)."""
        k, v = self.kv(tokens).chunk(2, dim=-1)
        return split_heads(k, self.heads), split_heads(v, self.heads)

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        out = attention(split_heads(self.q(x), self.heads), k, v)
        return self.proj(merge_heads(out))


class EncoderLayer(nn.Module):
    """Pre-norm transformer layer that mixes the observation tokens."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def build_vit(cfg: VitConfig, image_size: tuple[int, int]) -> nn.Module:
    """A DINOv2-style ViT from timm, built locally (no hub download); weights loaded from cfg.weights if set.

    The weights file is a state dict (``.pth``/``.pt`` via torch.load, or ``.safetensors``) in timm's or
    the original DINOv2 layout; timm's checkpoint filter maps names and resamples the position embedding
    to this image size.
    """
    from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn

    width, height = image_size
    vit = VisionTransformer(
        img_size=(height, width),
        patch_size=cfg.patch_size,
        embed_dim=cfg.embed_dim,
        depth=cfg.depth,
        num_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_ratio,
        init_values=cfg.init_values,
        reg_tokens=cfg.num_reg_tokens,
        num_classes=0,
        global_pool="",
    )
    if cfg.weights:
        path = Path(cfg.weights)
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
            state = state["model"]
        state = checkpoint_filter_fn(state, vit)
        try:
            missing, unexpected = vit.load_state_dict(state, strict=False)
        except RuntimeError as err:  # shape mismatches
            raise ValueError(f"{path}: ViT weights do not match the configured ViT: {err}") from err
        unexpected = [k for k in unexpected if not k.startswith("head")]
        if missing or unexpected:
            raise ValueError(
                f"{path}: ViT weights do not match the configured ViT: missing {missing[:5]},"
                f" unexpected {unexpected[:5]}"
            )
    return vit


class ObservationEncoder(nn.Module):
    """Observation -> condition tokens [B, M, hidden] and a global condition vector [B, hidden]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.hidden
        self.state_in = nn.Linear(cfg.state_dim, c)
        self.state_pos = nn.Parameter(torch.zeros(cfg.state_history, c))
        self.state_mlp = Mlp(c, int(c * cfg.mlp_ratio))
        self.state_norm = nn.LayerNorm(c)
        self.extra_names = list(cfg.extras)
        self.extra_mlps = nn.ModuleDict(
            {name: Mlp(math.prod(shape), c, c) for name, shape in cfg.extras.items()}
        )
        self.extra_type = nn.Parameter(torch.zeros(len(cfg.extras), c))
        for name, shape in cfg.extras.items():
            # Raw extras are normalized inside the model (the server passes them as sent).
            self.register_buffer(f"extra_low_{name}", -torch.ones(math.prod(shape)))
            self.register_buffer(f"extra_high_{name}", torch.ones(math.prod(shape)))
        self.vit: nn.Module | None = None
        self.resnet: ResNetKeypoints | None = None
        if cfg.cameras:
            cam = cfg.cameras[0]
            if cfg.camera_encoder == "resnet":
                self.resnet = ResNetKeypoints(cfg.resnet, (cam.width, cam.height), c)
            else:
                self.vit = build_vit(cfg.vit, (cam.width, cam.height))
                if cfg.vit.frozen:
                    self.vit.requires_grad_(False)
                self.camera_proj = nn.Linear(cfg.vit.embed_dim, c)
            self.camera_type = nn.Parameter(torch.zeros(len(cfg.cameras), c))
            self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
            self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.learned_tokens = (
            nn.Parameter(torch.zeros(cfg.num_learned_tokens, c)) if cfg.num_learned_tokens else None
        )
        self.layers = nn.ModuleList(
            [EncoderLayer(c, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.encoder_layers)]
        )
        self.out_norm = nn.LayerNorm(c)
        self.cond_proj = nn.Linear(c, c)
        nn.init.normal_(self.state_pos, std=0.02)
        nn.init.normal_(self.extra_type, std=0.02)
        if self.learned_tokens is not None:
            nn.init.normal_(self.learned_tokens, std=0.02)

    def train(self, mode: bool = True) -> "ObservationEncoder":
        """Train mode for everything except a frozen ViT, which stays in eval mode."""
        super().train(mode)
        if self.vit is not None and self.cfg.vit.frozen:
            self.vit.eval()
        return self

    def set_extra_normalization(self, name: str, low: torch.Tensor, high: torch.Tensor) -> None:
        """Min-max stats of a raw extra (flattened per-step values), baked into the model."""
        getattr(self, f"extra_low_{name}").copy_(torch.as_tensor(low, dtype=torch.float32).reshape(-1))
        getattr(self, f"extra_high_{name}").copy_(torch.as_tensor(high, dtype=torch.float32).reshape(-1))

    @property
    def num_tokens(self) -> int:
        """Number of condition tokens M."""
        m = self.cfg.state_history + len(self.cfg.extras) + self.cfg.num_learned_tokens
        if self.vit is not None:
            m += len(self.cfg.cameras) * (self.vit.patch_embed.num_patches + self.vit.num_prefix_tokens)
        if self.resnet is not None:
            m += len(self.cfg.cameras)
        return m

    def forward(
        self,
        state: torch.Tensor,
        images: torch.Tensor | None = None,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens [B, M, hidden] and cond [B, hidden] of normalized state [B, S, state_dim], images
        [B, cams, 3, H, W] in [0, 1] (RGB) and raw extras {name: [B, *shape]}."""
        b = state.shape[0]
        h = self.state_in(state) + self.state_pos[None]
        tokens = [self.state_norm(h + self.state_mlp(h))]
        extras = extras or {}
        for i, name in enumerate(self.extra_names):
            low = getattr(self, f"extra_low_{name}")
            high = getattr(self, f"extra_high_{name}")
            flat = extras[name].reshape(b, -1)
            normed = 2.0 * (flat - low) / (high - low) - 1.0
            tokens.append((self.extra_mlps[name](normed) + self.extra_type[i])[:, None, :])
        if self.cfg.cameras:
            if images is None:
                raise ValueError("this encoder has cameras: images [B, cams, 3, H, W] are required")
            cams = images.shape[1]
            frames = images.reshape(b * cams, *images.shape[2:])
            frames = (frames - self.image_mean) / self.image_std
            if self.resnet is not None:
                feats = self.resnet(frames)  # [B*cams, 1, hidden]
            else:
                feats = self.camera_proj(self.vit.forward_features(frames))  # [B*cams, prefix + patches, hidden]
            feats = feats.reshape(b, cams, feats.shape[1], -1)
            feats = feats + self.camera_type[None, :, None, :]
            tokens.append(feats.reshape(b, -1, feats.shape[-1]))
        if self.learned_tokens is not None:
            tokens.append(self.learned_tokens[None].expand(b, -1, -1))
        x = torch.cat(tokens, dim=1)
        for layer in self.layers:
            x = layer(x)
        x = self.out_norm(x)
        cond = self.cond_proj(x.mean(dim=1))
        return x, cond


class DiTBlock(nn.Module):
    """DiT block with adaLN-Zero: self-attention, cross-attention and MLP, each shifted, scaled and gated."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross = CrossAttention(dim, heads)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ada = nn.Linear(dim, 9 * dim)
        nn.init.zeros_(self.ada.weight)  # adaLN-Zero: every block starts as the identity
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        (sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3) = self.ada(F.silu(c)).chunk(9, dim=-1)
        x = x + g1[:, None] * self.attn(modulate(self.norm1(x), sh1, sc1))
        x = x + g2[:, None] * self.cross(modulate(self.norm2(x), sh2, sc2), k, v)
        return x + g3[:, None] * self.mlp(modulate(self.norm3(x), sh3, sc3))


class DiTVelocity(nn.Module):
    """The velocity field v(x, t | condition) over normalized control points x [B, N, D]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.x_in = nn.Linear(cfg.action_dim, c)
        self.pos = nn.Parameter(torch.zeros(cfg.num_control_points, c))
        self.time_mlp = Mlp(TIME_EMBED_FREQ_DIM, c, c)
        self.blocks = nn.ModuleList([DiTBlock(c, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.final_norm = nn.LayerNorm(c, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Linear(c, 2 * c)
        self.out = nn.Linear(c, cfg.action_dim)
        nn.init.normal_(self.pos, std=0.02)
        for layer in (self.final_ada, self.out):  # DiT: the output starts at zero
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, kv: list[tuple[torch.Tensor, torch.Tensor]]
    ) -> torch.Tensor:
        c = self.time_mlp(timestep_embedding(t)) + cond
        h = self.x_in(x) + self.pos[None]
        for block, (k, v) in zip(self.blocks, kv):
            h = block(h, c, k, v)
        shift, scale = self.final_ada(F.silu(c)).chunk(2, dim=-1)
        return self.out(modulate(self.final_norm(h), shift, scale))


@dataclass
class Condition:
    """What the encoder hands to the velocity model: ``cond`` [B, C] and per-block keys/values."""

    cond: torch.Tensor
    kv: list[tuple[torch.Tensor, torch.Tensor]]

    def flat(self) -> list[torch.Tensor]:
        """``[cond, k_0, v_0, k_1, v_1, ...]``, the order of :func:`condition_names`."""
        out = [self.cond]
        for k, v in self.kv:
            out += [k, v]
        return out

    @staticmethod
    def from_flat(tensors: list[torch.Tensor]) -> "Condition":
        """Inverse of :meth:`flat`."""
        rest = tensors[1:]
        return Condition(tensors[0], [(rest[i], rest[i + 1]) for i in range(0, len(rest), 2)])

    def repeat(self, n: int) -> "Condition":
        """Each sample repeated n times along the batch (for several noise draws per observation)."""
        return Condition.from_flat([t.repeat_interleave(n, dim=0) for t in self.flat()])


def condition_names(depth: int) -> list[str]:
    """Names of the encoder outputs / velocity condition inputs: cond, cross_k_0, cross_v_0, ..."""
    names = ["cond"]
    for i in range(depth):
        names += [f"cross_k_{i}", f"cross_v_{i}"]
    return names


class ABPolicyModel(nn.Module):
    """Encoder + DiT velocity; ``encode`` once per observation, ``velocity`` once per denoising step."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = ObservationEncoder(cfg)
        self.dit = DiTVelocity(cfg)

    def encode(
        self,
        state: torch.Tensor,
        images: torch.Tensor | None = None,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> Condition:
        """The condition of an observation (state normalized, images in [0, 1], extras raw)."""
        tokens, cond = self.encoder(state, images, extras)
        return Condition(cond, [blk.cross.keys_values(tokens) for blk in self.dit.blocks])

    def velocity(self, x: torch.Tensor, t: torch.Tensor, condition: Condition) -> torch.Tensor:
        """v(x, t) [B, N, D] for normalized control points x [B, N, D] and flow times t [B]."""
        return self.dit(x, t, condition.cond, condition.kv)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimizer updates (a frozen ViT excluded)."""
        return [p for p in self.parameters() if p.requires_grad]


def randomize_weights(model: nn.Module, seed: int, std: float = 0.02) -> None:
    """Overwrite every parameter with N(0, std^2) (LayerNorm scales with 1 + N(0, std^2)): a random-weight
    model whose outputs are not trivially zero, for benchmarks and parity tests (the zero-initialised
    adaLN gates and output layer would otherwise hide most of the network)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            for name, p in module.named_parameters(recurse=False):
                noise = torch.randn(p.shape, generator=gen) * std
                if isinstance(module, nn.LayerNorm) and name == "weight":
                    p.copy_(1.0 + noise)
                else:
                    p.copy_(noise)
