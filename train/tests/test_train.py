"""Training end to end on the fixtures: loss goes down, checkpoints reload, config file and flags."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from abp_train.data import load_episodes
from abp_train.evaluate import evaluate
from abp_train.train import ChunkDataset, TrainConfig, build, load_checkpoint, main, split_episodes, train

from conftest import FIXTURES
from make_fixtures import EPISODE_LENGTHS

SMALL = dict(hidden=32, depth=2, heads=4, history_steps=4, horizon_steps=8, num_control_points=6, state_history=3, threads=1)


def write_sine_task(root: Path, episodes: int = 12, steps: int = 40) -> None:
    """A learnable task in the simulator's format: the arm tracks a sinusoid whose phase differs per
    episode; the chunk is predictable from the state history and the extra (the sinusoid's phase)."""
    root.mkdir(parents=True)
    meta = {"format": "abp-sim-episodes", "version": 1, "rate_hz": 30.0, "state_names": ["q0", "q1"],
            "action_names": ["a0", "a1"], "extras": [{"name": "phase", "shape": [1]}]}
    (root / "meta.json").write_text(json.dumps(meta))
    rng = np.random.default_rng(5)
    for e in range(episodes):
        phase = rng.uniform(0, 2 * np.pi)
        t = np.arange(steps) * 0.15 + phase
        state = np.stack([np.sin(t), np.cos(t)], 1)
        action = np.stack([np.sin(t + 0.15), np.cos(t + 0.15)], 1)
        extra = np.full((steps, 1), phase)
        np.savez(root / f"episode_{e:06d}.npz", state=state, action=action, **{"extra.phase": extra})


def test_training_lowers_validation_loss_and_checkpoints_reload(tmp_path: Path) -> None:
    write_sine_task(tmp_path / "data")
    cfg = TrainConfig(
        data=str(tmp_path / "data"), out=str(tmp_path / "out"), steps=150, val_every=50, batch_size=32,
        lr=2e-3, warmup_steps=10, val_fraction=0.25, seed=1, **SMALL,
    )
    summary = train(cfg, progress=False)
    steps = [row["step"] for row in summary["history"]]
    assert steps == [0, 50, 100, 150]
    initial, final = summary["history"][0]["val_loss"], summary["history"][-1]["val_loss"]
    assert final < 0.3 * initial, (initial, final)  # 1.42 -> 0.21 here
    with open(tmp_path / "out" / "train_log.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == steps

    model, spec, ckpt = load_checkpoint(Path(summary["last"]))
    assert ckpt["step"] == 150
    assert [(e["name"], e["shape"]) for e in spec.extras] == [("phase", [1])]
    assert spec.action_names == ["a0", "a1"] and spec.control_rate_hz == 30.0
    assert spec.refit_dims == [0, 1]
    # The extra's min-max stats are baked into the encoder (it receives extras raw), and policy.json
    # records the same range so the server can refuse values far outside it.
    train_eps, val_eps = split_episodes(load_episodes(tmp_path / "data"), 0.25, 1)
    assert len(train_eps.episodes) == 9 and len(val_eps.episodes) == 3
    phase = np.concatenate([ep.extras["phase"] for ep in train_eps.episodes])
    np.testing.assert_allclose(model.encoder.extra_low_phase.numpy(), phase.min(0), rtol=1e-6)
    np.testing.assert_allclose(model.encoder.extra_high_phase.numpy(), phase.max(0), rtol=1e-6)
    extra_json = spec.to_json()["observation"]["extras"][0]
    np.testing.assert_allclose(extra_json["min"], phase.min(0), rtol=1e-6)
    np.testing.assert_allclose(extra_json["max"], phase.max(0), rtol=1e-6)
    # Sampled chunks on the held-out episodes beat holding the current action for the whole horizon.
    report = evaluate(Path(summary["last"]), stride=2)
    assert report.chunks == 3 * 20
    assert report.fit_mae < 0.01  # a sinusoid over 40 steps is nearly a cubic spline with 6 points
    assert report.policy_mae < 0.6 * report.hold_mae, report
    best, _, best_ckpt = load_checkpoint(Path(summary["best"]))
    assert best_ckpt["val_loss"] == pytest.approx(min(r["val_loss"] for r in summary["history"][1:]))


def test_split_is_by_whole_episodes() -> None:
    episodes = load_episodes(FIXTURES / "npy")
    train_eps, val_eps = split_episodes(episodes, 0.34, 0)
    assert len(train_eps.episodes) == 2 and len(val_eps.episodes) == 1
    names = {ep.name for ep in train_eps.episodes} | {ep.name for ep in val_eps.episodes}
    assert names == {ep.name for ep in episodes.episodes}
    assert split_episodes(episodes, 0.0, 0)[1] is None


def test_dataset_rows_are_normalized_windows_and_targets() -> None:
    cfg = TrainConfig(**SMALL)
    episodes = load_episodes(FIXTURES / "npy")
    model, spec, state_norm, action_norm = build(cfg, episodes)
    data = ChunkDataset(episodes, cfg, state_norm, action_norm, None)
    assert len(data) == sum(EPISODE_LENGTHS)
    state, images, extras, target = data.batch(torch.tensor([0, 13]))
    assert images is None and extras == {}
    ep0, ep1 = episodes.episodes[0], episodes.episodes[1]
    # Row 0 is step 0 of episode 0: the history repeats the first state.
    np.testing.assert_allclose(state[0].numpy(), np.repeat(state_norm.normalize(ep0.state[:1]), 3, 0), atol=1e-6)
    # Row 13 is step 1 of episode 1 (episode 0 has 12 steps).
    np.testing.assert_allclose(state[1].numpy(), state_norm.normalize(ep1.state[[0, 0, 1]]), atol=1e-6)
    assert target.shape == (2, 6, 2)
    assert float(state.min()) >= -1 - 1e-6 and float(state.max()) <= 1 + 1e-6
    np.testing.assert_allclose(spec.action_min, np.concatenate([e.action for e in episodes.episodes]).min(0), rtol=1e-6)


def test_cli_with_config_file_flags_win_and_cameras_train(tmp_path: Path) -> None:
    config = tmp_path / "run.toml"
    config.write_text(
        'name = "cam-policy"\nsteps = 50\nhidden = 32\ndepth = 1\nheads = 2\nhistory_steps = 2\n'
        "horizon_steps = 6\nnum_control_points = 5\nstate_history = 2\nbatch_size = 4\nval_every = 2\n"
        "image_width = 16\nimage_height = 16\nthreads = 1\n"
        "[vit]\npatch_size = 8\nembed_dim = 16\ndepth = 1\nnum_heads = 2\nfrozen = false\n"
    )
    out = tmp_path / "run"
    assert main(["--config", str(config), "--data", str(FIXTURES / "hdf5"), "--out", str(out), "--steps", "3", "--no-progress", "--refit-dims", "0"]) == 0
    model, spec, ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["step"] == 3 and ckpt["train_config"]["steps"] == 3  # the flag won over the file
    assert spec.name == "cam-policy" and spec.refit_dims == [0]
    assert spec.cameras == [{"name": "top", "width": 16, "height": 16}]
    assert model.encoder.num_tokens == 2 + (4 + 1)  # 2 state tokens + 2 x 2 patches + class token


def test_extras_flag_drops_a_recorded_extra_from_the_policy(tmp_path: Path) -> None:
    # The simulator records privileged extras (the block's pose); a policy trained with `--extras ""`
    # must not take them: the package then asks the robot for none.
    write_sine_task(tmp_path / "data", episodes=4, steps=20)
    small = [f"--{k.replace('_', '-')}={v}" for k, v in SMALL.items()]
    args = ["--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "4",
            "--val-every", "1", "--no-progress", *small]
    assert main([*args, "--extras", ""]) == 0
    _, spec, ckpt = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert spec.extras == [] and ckpt["train_config"]["extras"] == []
    with pytest.raises(Exception, match=r"extras \['blok'\] are not in the recording"):
        main([*args, "--extras", "blok"])


def test_a_frozen_camera_backbone_without_weights_is_refused(tmp_path: Path) -> None:
    config = tmp_path / "run.toml"
    config.write_text(
        "steps = 1\nhidden = 32\ndepth = 1\nheads = 2\nhistory_steps = 2\nhorizon_steps = 6\n"
        "num_control_points = 5\nstate_history = 2\nbatch_size = 4\nimage_width = 16\nimage_height = 16\n"
        "[vit]\npatch_size = 8\nembed_dim = 16\ndepth = 1\nnum_heads = 2\n"
    )
    args = ["--config", str(config), "--data", str(FIXTURES / "hdf5"), "--out", str(tmp_path / "run"), "--no-progress"]
    with pytest.raises(ValueError, match="frozen .* without pretrained weights: set vit.weights"):
        main(args)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_unknown_config_key_is_named(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text("hiden = 3\n")
    with pytest.raises(ValueError, match=r"unknown config keys \['hiden'\]"):
        TrainConfig.from_toml(config)


def test_shipped_configs_parse() -> None:
    configs = sorted((FIXTURES.parents[1] / "configs").glob("*.toml"))
    assert configs
    for path in configs:
        cfg = TrainConfig.from_toml(path)
        assert cfg.history_steps + cfg.horizon_steps >= cfg.num_control_points


def test_resume_continues_from_the_checkpoint(tmp_path: Path) -> None:
    common = dict(data=str(FIXTURES / "npy"), val_every=10, batch_size=8, warmup_steps=2, val_fraction=0.34, **SMALL)
    first = train(TrainConfig(out=str(tmp_path / "a"), steps=20, **common), progress=False)
    resumed = train(TrainConfig(out=str(tmp_path / "b"), steps=40, resume=first["last"], **common), progress=False)
    assert resumed["steps"] == 20
    assert [r["step"] for r in resumed["history"]] == [20, 30, 40]
    # The resumed run starts from the first run's weights: same validation loss at step 20.
    assert resumed["history"][0]["val_loss"] == pytest.approx(first["history"][-1]["val_loss"], rel=1e-6)
    _, _, ckpt = load_checkpoint(Path(resumed["last"]))
    assert ckpt["step"] == 40
    with pytest.raises(ValueError, match="model config differs"):
        train(TrainConfig(out=str(tmp_path / "c"), steps=40, resume=first["last"], **{**common, "hidden": 16}), progress=False)
