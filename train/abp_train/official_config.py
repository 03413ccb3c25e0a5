"""The official code's training config (``configs/cage.yaml``) and statistics (``assets/dataset_stats.json``).

Only the keys the paper's ``infer_realtime.py`` reads to build and run its policy are used; a missing key or
a value of the wrong type is refused with one line naming it. The statistics are what its
``StateActionNorm`` is built from: the **action** min / max, each multiplied by ``stats_scale_factor``
(the official ``scale_stats_values``: both ends times the factor, not a widening about the centre), and
used for the actions and for the joint-position state alike (the file's ``qpos`` entry is not used).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .official_checkout import ImportRefused

#: Dotted config key -> type, the keys the importer reads.
REQUIRED_KEYS: dict[str, type] = {
    "qpos_obs_horizon": int,
    "img_obs_horizon": int,
    "action_history_horizon": int,
    "action_horizon": int,
    "use_bspline_flag": bool,
    "b_spline_ctrl_n": int,
    "b_spline_k": int,
    "action_dim": int,
    "denoise_infer_steps": int,
    "stats_scale_factor": float,
    "image_backbone_used_layers": int,
    "dataset.meta_data.in_hand_views": int,
    "dataset.meta_data.fixed_views": int,
    "dataset.preprocess.img_crop": list,
    "dataset.preprocess.img_size": int,
    "dataset.preprocess.img_patch_size": int,
    "model.obs_dim": int,
    "model.image_encoder.name": str,
    "model.image_encoder.pooled": bool,
}


@dataclass(frozen=True)
class OfficialConfig:
    """The config values the policy is built and sampled with (names as in ``cage.yaml``)."""

    qpos_obs_horizon: int
    img_obs_horizon: int
    action_history_horizon: int
    action_horizon: int
    b_spline_ctrl_n: int
    b_spline_k: int
    action_dim: int
    denoise_infer_steps: int
    stats_scale_factor: float
    image_backbone_used_layers: int
    obs_num: int
    img_crop: tuple[int, int]
    img_size: int
    img_patch_size: int
    obs_dim: int
    image_encoder: str
    pooled: bool

    @property
    def img_patch_num(self) -> int:
        """Image tokens per camera: (img_size / patch)^2, as ``infer_realtime.py`` computes it."""
        return int(self.img_size / self.img_patch_size) ** 2


def _lookup(cfg: dict, dotted: str):
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(dotted)
        node = node[part]
    return node


def read_config(path: Path) -> OfficialConfig:
    """Parse ``cage.yaml`` (raises :class:`ImportRefused` for a missing file, bad YAML or a missing key)."""
    path = Path(path)
    try:
        cfg = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ImportRefused(f"{path}: cannot read the config: {err.strerror or err}") from None
    except yaml.YAMLError as err:
        raise ImportRefused(f"{path}: not YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(cfg, dict):
        raise ImportRefused(f"{path}: not a config mapping")
    values = {}
    for key, kind in REQUIRED_KEYS.items():
        try:
            value = _lookup(cfg, key)
        except KeyError:
            raise ImportRefused(f"{path}: missing key {key} (the official infer_realtime.py reads it)") from None
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) if kind is float else (
            isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        )
        if not ok:
            raise ImportRefused(f"{path}: {key} is {value!r}, expected {kind.__name__}")
        values[key] = value
    crop = values["dataset.preprocess.img_crop"]
    if len(crop) != 2 or not all(isinstance(c, int) and c > 0 for c in crop):
        raise ImportRefused(f"{path}: dataset.preprocess.img_crop is {crop!r}, expected [height, width]")
    if not values["use_bspline_flag"]:
        raise ImportRefused(f"{path}: use_bspline_flag is false: that policy samples raw actions, not control points")
    positive = ("qpos_obs_horizon", "b_spline_ctrl_n", "action_dim", "denoise_infer_steps", "model.obs_dim")
    for key in positive:
        if values[key] < 1:
            raise ImportRefused(f"{path}: {key} is {values[key]}, expected >= 1")
    if values["img_obs_horizon"] != 1:
        raise ImportRefused(f"{path}: img_obs_horizon is {values['img_obs_horizon']}: abp serves one frame per camera")
    return OfficialConfig(
        qpos_obs_horizon=values["qpos_obs_horizon"],
        img_obs_horizon=values["img_obs_horizon"],
        action_history_horizon=values["action_history_horizon"],
        action_horizon=values["action_horizon"],
        b_spline_ctrl_n=values["b_spline_ctrl_n"],
        b_spline_k=values["b_spline_k"],
        action_dim=values["action_dim"],
        denoise_infer_steps=values["denoise_infer_steps"],
        stats_scale_factor=float(values["stats_scale_factor"]),
        image_backbone_used_layers=values["image_backbone_used_layers"],
        obs_num=values["dataset.meta_data.fixed_views"] + values["dataset.meta_data.in_hand_views"],
        img_crop=(int(crop[0]), int(crop[1])),
        img_size=values["dataset.preprocess.img_size"],
        img_patch_size=values["dataset.preprocess.img_patch_size"],
        obs_dim=values["model.obs_dim"],
        image_encoder=values["model.image_encoder.name"],
        pooled=values["model.image_encoder.pooled"],
    )


def read_action_range(path: Path, action_dim: int, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """The action [min, max] of ``dataset_stats.json`` times ``factor`` (float64, ``action_dim`` values each).

    Refused: a missing file or field, a length other than ``action_dim``, a non-finite value, max < min,
    and a dimension with min == max (the official normalizer pins such a dimension; a min-max package
    cannot express it).
    """
    path = Path(path)
    try:
        stats = json.loads(path.read_text())
    except OSError as err:
        raise ImportRefused(f"{path}: cannot read the statistics: {err.strerror or err}") from None
    except json.JSONDecodeError as err:
        raise ImportRefused(f"{path}: not JSON: {err}") from None
    ends = []
    for end in ("min", "max"):
        value = stats.get("action", {}).get(end) if isinstance(stats, dict) and isinstance(stats.get("action"), dict) else None
        if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ImportRefused(f"{path}: no list of numbers at action.{end} (the official normalizer is built from it)")
        if len(value) != action_dim:
            raise ImportRefused(f"{path}: action.{end} has {len(value)} values, the config's action_dim is {action_dim}")
        ends.append(np.asarray([v * factor for v in value], dtype=np.float64))
    lo, hi = ends
    if not all(math.isfinite(v) for v in (*lo, *hi)):
        raise ImportRefused(f"{path}: action.min / action.max hold a non-finite value")
    flat = np.flatnonzero(np.asarray(hi, np.float32) <= np.asarray(lo, np.float32))
    if flat.size:
        i = int(flat[0])
        raise ImportRefused(
            f"{path}: action dimension {i} has min {lo[i]!r} >= max {hi[i]!r}: no [-1, 1] range can be set"
        )
    return lo, hi
