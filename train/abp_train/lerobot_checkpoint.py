"""A LeRobot ``pretrained_model`` directory, read with the pip ``lerobot`` package and checked for import.

A LeRobot 0.4.x checkpoint is ``config.json`` (the policy config, draccus JSON with its ``type``),
``model.safetensors`` (the weights) and two processor pipelines, ``policy_preprocessor.json`` and
``policy_postprocessor.json``, whose normalizer / unnormalizer steps hold the dataset statistics in their
own ``.safetensors`` files. Since 0.4 the policy network works in normalized units only: the pre-processor
normalizes the observation, the post-processor unnormalizes the action chunk.

:func:`load_checkpoint` loads all of it with LeRobot's own loaders (policy strictly: a missing or extra
weight is an error, where LeRobot's default only logs it) and reduces each normalization to an affine map
(:class:`Affine`) with LeRobot 0.4.4's arithmetic, so that :mod:`abp_train.lerobot_chunk` can bake it into
the exported graph. Everything this importer cannot reproduce exactly is refused with one line
(:class:`ImportRefused`): another policy type, another config version, a checkpoint from before 0.4
(normalization inside the weights), a processor step other than rename / batch / device / (un)normalize,
and statistics missing for a feature that LeRobot would normalize. LeRobot itself silently skips a
feature without statistics; serving such a policy would feed it unnormalized inputs, so it is refused.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .import_cli import ImportRefused

#: The LeRobot release this importer reads (train/requirements-lerobot.txt pins it).
SUPPORTED_LEROBOT_VERSION = "0.4.4"
#: Policy ``type`` values of config.json that can be imported.
SUPPORTED_TYPES = ("act", "diffusion")
#: LeRobot modules whose import registers the supported config types.
CONFIG_MODULES = ("lerobot.policies.act.configuration_act", "lerobot.policies.diffusion.configuration_diffusion")
#: File names of a LeRobot 0.4 ``pretrained_model`` directory.
CONFIG_JSON = "config.json"
WEIGHTS_FILE = "model.safetensors"
PREPROCESSOR_JSON = "policy_preprocessor.json"
POSTPROCESSOR_JSON = "policy_postprocessor.json"
#: Processor steps whose effect the exported graph reproduces (the rest are bookkeeping on the batch).
PREPROCESSOR_STEPS = ("rename_observations_processor", "to_batch_processor", "device_processor", "normalizer_processor")
POSTPROCESSOR_STEPS = ("unnormalizer_processor", "device_processor")
#: Weight-name prefixes of the normalization buffers LeRobot kept inside the model before 0.4.
PRE_04_NORMALIZATION_PREFIXES = ("normalize_inputs.", "normalize_targets.", "unnormalize_outputs.")
#: LeRobot's feature keys.
STATE_KEY = "observation.state"
IMAGE_KEY_PREFIX = "observation.images."
ACTION_KEY = "action"
#: Statistics each normalization mode reads (LeRobot 0.4.4 ``_NormalizationMixin._apply_transform``).
MODE_STATS = {
    "MEAN_STD": ("mean", "std"),
    "MIN_MAX": ("min", "max"),
    "QUANTILES": ("q01", "q99"),
    "QUANTILE10": ("q10", "q90"),
}


@dataclass
class Affine:
    """``y = scale * x + shift`` elementwise (float64, broadcast over the feature's trailing axes)."""

    scale: np.ndarray
    shift: np.ndarray

    @staticmethod
    def identity(shape: tuple[int, ...]) -> "Affine":
        """The map that changes nothing."""
        return Affine(np.ones(shape), np.zeros(shape))

    def then(self, other: "Affine") -> "Affine":
        """``other(self(x))``."""
        return Affine(other.scale * self.scale, other.scale * self.shift + other.shift)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """The map on an array (for tests and the probe)."""
        return self.scale * x + self.shift


@dataclass
class LerobotCheckpoint:
    """A loaded checkpoint: the policy (eval, CPU), its processors and the normalizations it implies.

    ``input_norm[key]`` maps raw values of an input feature to what the network reads;
    ``action_denorm`` maps the network's action output to raw action units (the post-processor);
    ``stats[key][name]`` are the pre-processor's statistics as float64 arrays.
    """

    directory: Path
    policy_type: str
    config: object
    policy: object
    preprocessor: object
    postprocessor: object
    input_norm: dict[str, Affine]
    action_denorm: Affine
    stats: dict[str, dict[str, np.ndarray]]

    @property
    def image_keys(self) -> list[str]:
        """The camera features in the policy's order (config.json ``input_features``)."""
        return list(self.config.image_features)

    @property
    def state_dim(self) -> int:
        """Dimension of ``observation.state``."""
        return int(self.config.robot_state_feature.shape[0])

    @property
    def action_dim(self) -> int:
        """Dimension of ``action``."""
        return int(self.config.action_feature.shape[0])


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ImportRefused(f"{path.name} is missing in {path.parent}: not a LeRobot pretrained_model directory") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ImportRefused(f"{path} is not readable JSON: {e}") from None
    if not isinstance(data, dict):
        raise ImportRefused(f"{path} is not a JSON object")
    return data


def _check_files(directory: Path) -> str:
    """The policy type, after checking the directory has every file of a LeRobot 0.4 checkpoint."""
    if not directory.is_dir():
        raise ImportRefused(f"{directory} is not a directory")
    config = _read_json(directory / CONFIG_JSON)
    policy_type = config.get("type")
    if policy_type not in SUPPORTED_TYPES:
        raise ImportRefused(
            f"config.json type {policy_type!r} is not supported: this importer reads LeRobot {', '.join(SUPPORTED_TYPES)} policies"
        )
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        raise ImportRefused(f"{WEIGHTS_FILE} is missing in {directory}: the checkpoint has no weights")
    if not (directory / PREPROCESSOR_JSON).is_file():
        if _has_pre_04_normalization(weights):
            raise ImportRefused(
                f"{directory} is a LeRobot checkpoint from before 0.4 (normalization inside {WEIGHTS_FILE}, no "
                f"{PREPROCESSOR_JSON}): convert it with LeRobot's migrate_policy_normalization first"
            )
        raise ImportRefused(f"{PREPROCESSOR_JSON} is missing in {directory}: the checkpoint has no normalization statistics")
    if not (directory / POSTPROCESSOR_JSON).is_file():
        raise ImportRefused(f"{POSTPROCESSOR_JSON} is missing in {directory}: the checkpoint has no action statistics")
    return policy_type


def _has_pre_04_normalization(weights: Path) -> bool:
    from safetensors import safe_open

    try:
        with safe_open(str(weights), framework="pt") as f:
            return any(k.startswith(PRE_04_NORMALIZATION_PREFIXES) for k in f.keys())
    except Exception:  # noqa: BLE001 - an unreadable file is reported when the weights are loaded
        return False


def _load_config(directory: Path, policy_type: str, overrides: dict):
    """config.json parsed by LeRobot (draccus); keys of another LeRobot version are refused."""
    from lerobot.configs.policies import PreTrainedConfig
    # Importing the config modules registers their `type` with draccus.
    for module in CONFIG_MODULES:
        importlib.import_module(module)

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            config = PreTrainedConfig.from_pretrained(directory)
    except Exception as e:  # noqa: BLE001 - draccus raises many types; all mean "not this version's config"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ImportRefused(
            f"config.json is not a LeRobot {SUPPORTED_LEROBOT_VERSION} {policy_type} config ({first})"
        ) from None
    # Serving runs on the CPU; the backbone's ImageNet weights would be downloaded at construction, and
    # the checkpoint's own weights replace them anyway.
    config.device = "cpu"
    config.pretrained_backbone_weights = None
    for key, value in overrides.items():
        setattr(config, key, value)
    return config


def _weights_mismatch(directory: Path, policy_class, config) -> str:
    """What differs between the weights file and the network config.json builds (names and shapes)."""
    from safetensors import safe_open

    try:
        expected = {k: tuple(v.shape) for k, v in policy_class(config).state_dict().items()}
        with safe_open(str(directory / WEIGHTS_FILE), framework="pt") as f:
            found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # noqa: BLE001 - an unreadable file: say so
        return f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    shaped = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
    parts = []
    if shaped:
        k = shaped[0]
        parts.append(f"{len(shaped)} of another shape (first {k}: {list(found[k])} in the file, {list(expected[k])} by config.json)")
    if missing:
        parts.append(f"{len(missing)} missing (first {missing[0]})")
    if extra:
        parts.append(f"{len(extra)} unexpected (first {extra[0]})")
    return "; ".join(parts) or "the tensors match by name and shape"


def _load_policy(directory: Path, config):
    from lerobot.policies.factory import get_policy_class

    policy_class = get_policy_class(config.type)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            policy = policy_class.from_pretrained(directory, config=config, strict=True)
    except Exception:  # noqa: BLE001 - safetensors / torch errors: the weights do not fit the config
        why = _weights_mismatch(directory, policy_class, config)
        raise ImportRefused(f"{WEIGHTS_FILE} does not load into the {config.type} policy of config.json: {why}") from None
    return policy.eval()


def _load_pipeline(directory: Path, filename: str, allowed: tuple[str, ...]):
    from lerobot.processor import PolicyProcessorPipeline

    steps = _read_json(directory / filename).get("steps")
    if not isinstance(steps, list) or not all(isinstance(step, dict) for step in steps):
        raise ImportRefused(f"{filename} has no list of steps")
    for step in steps:
        state_file = step.get("state_file")
        if state_file is not None and not (directory / str(state_file)).is_file():
            raise ImportRefused(
                f"{filename}: the {step.get('registry_name')} step's statistics file {state_file} is missing: "
                "the checkpoint has no normalization statistics"
            )
    try:
        pipeline = PolicyProcessorPipeline.from_pretrained(directory, config_filename=filename)
    except Exception as e:  # noqa: BLE001 - a missing state file, a bad step: all refuse the checkpoint
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ImportRefused(f"{filename} does not load: {first}") from None
    for step in steps:
        name = step.get("registry_name") or step.get("class")
        if name not in allowed:
            raise ImportRefused(f"{filename} step {name!r} is not supported (only {', '.join(allowed)})")
    return pipeline


def _normalizer(pipeline, cls_name: str):
    found = [s for s in pipeline.steps if type(s).__name__ == cls_name]
    return found[0] if found else None


def _mode_name(mode) -> str:
    return getattr(mode, "name", str(mode)).upper()


def _feature_map(step, key: str, feature_type: str, shape: tuple[int, ...], inverse: bool, filename: str) -> Affine:
    """The affine map LeRobot's (un)normalizer step applies to feature ``key`` (identity when it applies none)."""
    if step is None:
        return Affine.identity(shape)
    if step.normalize_observation_keys is not None and key != ACTION_KEY and key not in step.normalize_observation_keys:
        return Affine.identity(shape)
    modes = {getattr(k, "name", str(k)).upper(): _mode_name(v) for k, v in step.norm_map.items()}
    mode = modes.get(feature_type, "IDENTITY")
    if mode == "IDENTITY":
        return Affine.identity(shape)
    if mode not in MODE_STATS:
        raise ImportRefused(f"{filename}: normalization mode {mode} of {key} is not supported")
    stats = {k: v.detach().double().cpu().numpy() for k, v in step._tensor_stats.get(key, {}).items()}
    needed = MODE_STATS[mode]
    missing = [s for s in needed if s not in stats]
    if missing:
        raise ImportRefused(f"{filename}: {key} is normalized {mode} but its statistics lack {', '.join(missing)}")
    lo, hi = (np.asarray(stats[s], dtype=np.float64) for s in needed)
    # Vectors: one value per dimension; images: one per channel [3, 1, 1], or one for all channels.
    sizes = {1, shape[0]} if feature_type == "VISUAL" else {int(np.prod(shape))}
    if lo.size not in sizes or hi.size not in sizes:
        raise ImportRefused(f"{filename}: the {mode} statistics of {key} have {lo.size} values, the feature needs {shape[0]}")
    if feature_type == "VISUAL":
        lo, hi = (np.broadcast_to(v.reshape(-1, 1, 1), shape).copy() for v in (lo, hi))
    else:
        lo, hi = lo.reshape(shape), hi.reshape(shape)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ImportRefused(f"{filename}: the {mode} statistics of {key} are not finite")
    eps = float(step.eps)
    if mode == "MEAN_STD":
        mean, std = lo, hi
        if inverse:  # tensor * std + mean
            return Affine(std, mean)
        denom = std + eps  # (tensor - mean) / (std + eps)
        return Affine(1.0 / denom, -mean / denom)
    denom = np.where(hi - lo == 0, eps, hi - lo)
    if inverse:  # (tensor + 1) / 2 * denom + low
        return Affine(denom / 2.0, denom / 2.0 + lo)
    return Affine(2.0 / denom, -2.0 * lo / denom - 1.0)  # 2 (tensor - low) / denom - 1


def load_checkpoint(directory: Path, overrides: dict | None = None) -> LerobotCheckpoint:
    """Load and check a LeRobot 0.4 ``pretrained_model`` directory; :class:`ImportRefused` says why not.

    ``overrides`` set config fields before the policy is built (for Diffusion Policy: the sampler,
    ``noise_scheduler_type`` and ``num_inference_steps``).
    """
    import lerobot

    if getattr(lerobot, "__version__", None) != SUPPORTED_LEROBOT_VERSION:
        raise ImportRefused(
            f"lerobot {getattr(lerobot, '__version__', '?')} is installed; this importer is pinned to {SUPPORTED_LEROBOT_VERSION} (make venv-lerobot)"
        )
    directory = Path(directory)
    policy_type = _check_files(directory)
    config = _load_config(directory, policy_type, overrides or {})
    if config.robot_state_feature is None:
        raise ImportRefused("the policy has no observation.state input: abp packages always carry the robot state")
    if config.env_state_feature is not None:
        raise ImportRefused("observation.environment_state inputs are not supported yet")
    if config.action_feature is None:
        raise ImportRefused("the policy has no action output")
    unknown = [k for k in config.input_features if k != STATE_KEY and not k.startswith(IMAGE_KEY_PREFIX)]
    if unknown:
        raise ImportRefused(f"input features {', '.join(unknown)} are not supported (only observation.state and observation.images.*)")
    preprocessor = _load_pipeline(directory, PREPROCESSOR_JSON, PREPROCESSOR_STEPS)
    postprocessor = _load_pipeline(directory, POSTPROCESSOR_JSON, POSTPROCESSOR_STEPS)
    policy = _load_policy(directory, config)
    normalizer = _normalizer(preprocessor, "NormalizerProcessorStep")
    unnormalizer = _normalizer(postprocessor, "UnnormalizerProcessorStep")
    state_dim = int(config.robot_state_feature.shape[0])
    input_norm = {STATE_KEY: _feature_map(normalizer, STATE_KEY, "STATE", (state_dim,), False, PREPROCESSOR_JSON)}
    for key in config.image_features:
        input_norm[key] = _feature_map(normalizer, key, "VISUAL", (3, 1, 1), False, PREPROCESSOR_JSON)
    action_dim = int(config.action_feature.shape[0])
    action_denorm = _feature_map(unnormalizer, ACTION_KEY, "ACTION", (action_dim,), True, POSTPROCESSOR_JSON)
    stats = {}
    if normalizer is not None:
        stats = {
            key: {k: v.detach().double().cpu().numpy() for k, v in sub.items()}
            for key, sub in normalizer._tensor_stats.items()
        }
    return LerobotCheckpoint(
        directory=directory,
        policy_type=policy_type,
        config=config,
        policy=policy,
        preprocessor=preprocessor,
        postprocessor=postprocessor,
        input_norm=input_norm,
        action_denorm=action_denorm,
        stats=stats,
    )
