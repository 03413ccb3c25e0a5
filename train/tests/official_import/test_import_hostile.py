"""Inputs the official-code importer refuses: one line on stderr naming what is wrong, exit 1, nothing written.

Each case breaks one input of an otherwise good import (``small_policy`` and the stand-in checkout): a
checkout without the expected classes or modules, or whose class takes other arguments; a config without
a key the official script reads, a raw-action policy or another image encoder; statistics without the
action range, of the wrong size or with an empty range; a missing or foreign checkpoint, or weights of
another config; a camera frame smaller than the crop; a hub id for the image backbone without a local copy.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from .conftest import STANDIN, STATS, run_import


def _checkout_copy(tmp: Path) -> Path:
    code = tmp / "ABPolicy-code"
    shutil.copytree(STANDIN, code)
    return code


def _replace(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def _without_cage(tmp, args):
    code = _checkout_copy(tmp)
    _replace(code / "model" / "policy.py", "class CAGE(", "class OtherPolicy(")
    args["--code"] = code


def _without_wrapper_module(tmp, args):
    code = _checkout_copy(tmp)
    (code / "model" / "wrapper.py").unlink()
    args["--code"] = code


def _dit_with_other_arguments(tmp, args):
    code = _checkout_copy(tmp)
    _replace(code / "model" / "diffusion" / "conditional_unet1d.py", "num_blocks=6,", "depth=6,")
    args["--code"] = code


def _not_a_directory(tmp, args):
    args["--code"] = tmp / "no-such-checkout"


def _config_without(key: str):
    def edit(tmp, args):
        text = Path(args["--config"]).read_text()
        lines = [line for line in text.splitlines() if not line.strip().startswith(f"{key}:")]
        assert len(lines) == len(text.splitlines()) - 1
        (tmp / "cage.yaml").write_text("\n".join(lines) + "\n")
        args["--config"] = tmp / "cage.yaml"
    return edit


def _config_with(old: str, new: str):
    def edit(tmp, args):
        text = Path(args["--config"]).read_text()
        assert text.count(old) == 1
        (tmp / "cage.yaml").write_text(text.replace(old, new))
        args["--config"] = tmp / "cage.yaml"
    return edit


def _stats(edit):
    def apply(tmp, args):
        stats = json.loads(json.dumps(STATS))
        edit(stats)
        (tmp / "stats.json").write_text(json.dumps(stats))
        args["--stats"] = tmp / "stats.json"
    return apply


def _missing_checkpoint(tmp, args):
    args["--checkpoint"] = tmp / "final_model_140.bin"


def _checkpoint_without_a_block_weight(tmp, args):
    state = torch.load(args["--checkpoint"], weights_only=True)
    del state[next(k for k in state if k.startswith("backbone.attn_modules.0."))]
    torch.save(state, tmp / "ckpt.bin")
    args["--checkpoint"] = tmp / "ckpt.bin"


def _checkpoint_not_a_state_dict(tmp, args):
    (tmp / "ckpt.bin").write_bytes(b"not a pickle")
    args["--checkpoint"] = tmp / "ckpt.bin"


def _camera_smaller_than_the_crop(tmp, args):
    args["--camera-size"] = "64x48"


def _hub_backbone(tmp, args):
    del args["--backbone"]


CASES = {
    "checkout without CAGE": (_without_cage, "model/policy.py has no class CAGE"),
    "checkout without model/wrapper.py": (_without_wrapper_module, "model/wrapper.py not found: not an ABPolicy-code checkout"),
    "CondDiT with other arguments": (_dit_with_other_arguments, "CondDiT() takes no argument num_blocks"),
    "checkout not a directory": (_not_a_directory, "no such directory"),
    "config without obs_dim": (_config_without("obs_dim"), "missing key model.obs_dim"),
    "config without b_spline_ctrl_n": (_config_without("b_spline_ctrl_n"), "missing key b_spline_ctrl_n"),
    "config of a raw-action policy": (_config_with("use_bspline_flag: true", "use_bspline_flag: false"), "use_bspline_flag is false"),
    "config with a ResNet encoder": (_config_with("name: facebook/dinov2-base", "name: microsoft/resnet-50"), "only the DINOv2 image encoder"),
    "stats without action.max": (_stats(lambda s: s["action"].pop("max")), "no list of numbers at action.max"),
    "stats of 6 dimensions": (_stats(lambda s: s["action"].update(min=s["action"]["min"][:6])), "action.min has 6 values"),
    "stats with max == min": (_stats(lambda s: s["action"]["max"].__setitem__(2, s["action"]["min"][2])), "action dimension 2 has min"),
    "missing checkpoint": (_missing_checkpoint, "no such checkpoint file"),
    "checkpoint not a state dict": (_checkpoint_not_a_state_dict, "not a PyTorch state dict"),
    "checkpoint of another policy": (_checkpoint_without_a_block_weight, "the weights do not fit the config's policy"),
    "camera smaller than the crop": (_camera_smaller_than_the_crop, "img_crop [72, 72] (height, width) does not fit the 64x48 camera frame"),
    "hub backbone without --backbone": (_hub_backbone, "is a hub id and this import is offline: pass --backbone DIR"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused_with_one_line_and_nothing_written(case, small_policy, tmp_path) -> None:
    edit, expected = CASES[case]
    parent = tmp_path / "models"
    out = parent / "official"
    flat = small_policy.import_args(out)
    args = dict(zip(flat[::2], flat[1::2]))
    edit(tmp_path, args)
    result = run_import(*[x for kv in args.items() for x in kv])
    assert result.returncode == 1, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("import_official: ") and expected in lines[0], lines[0]
    assert result.stdout == ""
    assert not parent.exists()
