"""Checkpoints the LeRobot importer must refuse: one clear line on stderr, exit 1, no package written.

Each case starts from a good ACT checkpoint written by LeRobot (checkpoints.py) and breaks one thing:
statistics missing (saved without them, or the statistics file gone), a policy type the importer does
not read, a config.json of another LeRobot version (a key 0.4.4 does not know), a checkpoint laid out
as LeRobot wrote them before 0.4 (normalization buffers inside the weights, no processor files), the
weights file gone, weights that do not fit the config, a DDPM Diffusion Policy without
``--scheduler ddim``; and flags that do not fit a good checkpoint, up to a spline too coarse for the
chunk (found after the export, by the check of abp-server's probe: still nothing is written).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import checkpoints as ck
from conftest import run_import


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A good ACT checkpoint (copied by each case before it is broken)."""
    return ck.write_act(tmp_path_factory.mktemp("good") / "pretrained_model")


def _edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def no_state_stats(d: Path) -> None:
    """Saved with statistics for every feature but observation.state."""
    shutil.rmtree(d)
    stats = ck.dataset_stats(0)
    del stats["observation.state"]
    ck.write_act(d, stats=stats)


def short_state_stats(d: Path) -> None:
    """Saved with 5 values per statistic of the 7-D state."""
    shutil.rmtree(d)
    stats = ck.dataset_stats(0)
    stats["observation.state"] = {k: v[:5] for k, v in stats["observation.state"].items()}
    ck.write_act(d, stats=stats)


def no_stats_file(d: Path) -> None:
    next(d.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")).unlink()


def unsupported_type(d: Path) -> None:
    _edit_json(d / "config.json", lambda c: c.update(type="vqbet"))


def newer_config(d: Path) -> None:
    _edit_json(d / "config.json", lambda c: c.update(action_expert_layers=2))


def pre_04_layout(d: Path) -> None:
    for p in d.glob("policy_*processor*"):
        p.unlink()
    weights = load_file(d / "model.safetensors")
    weights["normalize_inputs.buffer_observation_state.mean"] = torch.zeros(ck.STATE_DIM)
    save_file(weights, d / "model.safetensors")


def no_weights(d: Path) -> None:
    (d / "model.safetensors").unlink()


def mismatched_weights(d: Path) -> None:
    _edit_json(d / "config.json", lambda c: c.update(dim_model=32))


def ddpm(d: Path) -> None:
    shutil.rmtree(d)
    ck.write_diffusion(d, scheduler="DDPM")


def nothing(d: Path) -> None:
    """A good checkpoint: the flags are what is wrong."""


#: (breakage, the refusal's words, extra flags).
CASES = {
    "no_state_stats": (no_state_stats, "observation.state is normalized MEAN_STD but its statistics lack mean, std", ()),
    "short_state_stats": (short_state_stats, "MEAN_STD statistics of observation.state have 5 values, the feature needs 7", ()),
    "no_stats_file": (no_stats_file, "statistics file policy_preprocessor_step_3_normalizer_processor.safetensors is missing", ()),
    "unsupported_type": (unsupported_type, "config.json type 'vqbet' is not supported", ()),
    "newer_config": (newer_config, "config.json is not a LeRobot 0.4.4 act config", ()),
    "pre_04_layout": (pre_04_layout, "is a LeRobot checkpoint from before 0.4", ()),
    "no_weights": (no_weights, "model.safetensors is missing", ()),
    "mismatched_weights": (
        mismatched_weights,
        "does not load into the act policy of config.json: 57 of another shape (first model.action_head.weight: [7, 64] in the file, [7, 32] by config.json)",
        (),
    ),
    "ddpm": (ddpm, "samples with DDPM, which draws fresh noise inside every step", ()),
    "scheduler_flag_on_act": (
        nothing,
        "--scheduler and --inference-steps apply to Diffusion Policy checkpoints only",
        ("--scheduler", "ddim"),
    ),
    "too_many_control_points": (nothing, "--control-points 17 must be in 4..=16", ("--control-points", "17")),
    # Exported and checked, then refused: 4 control points cannot carry this chunk within 1e-9.
    "spline_too_coarse": (
        nothing,
        "the spline (N = 4) does not carry the chunk",
        ("--control-points", "4", "--fit-max-rms", "1e-9"),
    ),
}


@pytest.mark.parametrize(("breakage", "message", "flags"), list(CASES.values()), ids=list(CASES))
def test_a_broken_checkpoint_is_refused_in_one_line(good, tmp_path, breakage, message, flags) -> None:
    ckpt = tmp_path / "pretrained_model"
    shutil.copytree(good, ckpt)
    breakage(ckpt)
    out = tmp_path / "package"
    result = run_import("--checkpoint", ckpt, "--out", out, *flags)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1, result.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("import_lerobot: ") and message in lines[0], result.stderr[-2000:]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".package.")]  # no staging left behind
