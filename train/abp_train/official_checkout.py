"""The classes of the paper's official code, imported from the user's own checkout at run time.

The official ABPolicy code (github teee000/ABPolicy-code) is not a package: its modules live at the top of
the checkout (``model/policy.py``, ``model/wrapper.py``, ...). :func:`load_classes` puts the checkout first
on ``sys.path``, imports the modules the paper's ``infer_realtime.py`` builds its policy from, and checks
that each expected class is there and takes the constructor arguments the importer passes. Nothing of the
official code is copied into this repository; a checkout without those classes is refused with one line
(:class:`ImportRefused`).
"""

from __future__ import annotations

import importlib
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path

from .import_cli import ImportRefused


#: Module (dotted, relative to the checkout) -> class -> the constructor arguments the importer passes.
EXPECTED: dict[str, dict[str, tuple[str, ...]]] = {
    "model.policy": {
        "CAGE": ("obs_encoders", "perceiver", "backbone", "obs_dim", "obs_horizon", "obs_num", "obs_image_keys"),
    },
    "model.wrapper": {"DinoV2EncoderWrapper": ("dino", "pooled", "out_dim")},
    "model.perceiver": {"ImgObsPerceiver": ("initial_n", "in_channels", "out_channels", "mid_channels")},
    "model.diffusion.conditional_unet1d": {
        "CondDiT": (
            "input_dim", "input_len", "obs_dim", "num_blocks", "conv_kernel_size", "num_norm_groups",
            "num_attn_heads", "self_attn_masks",
        ),
    },
    "utils.data_utils": {"StateActionNorm": ("min_val", "max_val", "target_range")},
    "utils.curve_fitter": {"BSplineFitter": ("T", "k", "n_ctrl")},
}
#: Methods the importer calls on the policy class.
CAGE_METHODS = ("preprocess_obs", "forward")
#: Top-level package names of the checkout; stale modules of these names are dropped before importing.
TOP_LEVEL = ("model", "utils")


@dataclass(frozen=True)
class OfficialClasses:
    """The official classes the importer builds the policy from, and the checkout they came from."""

    checkout: Path
    CAGE: type
    DinoV2EncoderWrapper: type
    ImgObsPerceiver: type
    CondDiT: type
    StateActionNorm: type
    BSplineFitter: type


def _module_file(checkout: Path, dotted: str) -> Path:
    return checkout.joinpath(*dotted.split(".")).with_suffix(".py")


def _import(checkout: Path, dotted: str):
    try:
        return importlib.import_module(dotted)
    except ImportError as err:
        raise ImportRefused(
            f"{checkout}: importing {dotted} failed: {err} (install the checkout's requirements.txt)"
        ) from None
    except Exception as err:  # the checkout's own code raised while importing
        raise ImportRefused(f"{checkout}: importing {dotted} raised {type(err).__name__}: {err}") from None


def load_classes(checkout: Path) -> OfficialClasses:
    """Import the expected classes from ``checkout`` (raises :class:`ImportRefused` naming what is missing)."""
    checkout = Path(checkout).resolve()
    if not checkout.is_dir():
        raise ImportRefused(f"{checkout}: no such directory (expected a checkout of teee000/ABPolicy-code)")
    for dotted in EXPECTED:
        if not _module_file(checkout, dotted).is_file():
            rel = _module_file(checkout, dotted).relative_to(checkout)
            raise ImportRefused(f"{checkout}: {rel} not found: not an ABPolicy-code checkout")
    for name in list(sys.modules):
        if name.split(".")[0] in TOP_LEVEL:
            del sys.modules[name]
    sys.path.insert(0, str(checkout))
    found: dict[str, type] = {}
    for dotted, classes in EXPECTED.items():
        module = _import(checkout, dotted)
        rel = _module_file(checkout, dotted).relative_to(checkout)
        for cls_name, args in classes.items():
            cls = getattr(module, cls_name, None)
            if not inspect.isclass(cls):
                raise ImportRefused(f"{checkout}: {rel} has no class {cls_name}: not the ABPolicy-code the importer knows")
            params = inspect.signature(cls.__init__).parameters
            missing = [a for a in args if a not in params]
            if missing:
                raise ImportRefused(f"{checkout}: {rel}: {cls_name}() takes no argument {', '.join(missing)}")
            found[cls_name] = cls
    for method in CAGE_METHODS:
        if not callable(getattr(found["CAGE"], method, None)):
            raise ImportRefused(f"{checkout}: model/policy.py: CAGE has no method {method}")
    return OfficialClasses(checkout=checkout, **found)
