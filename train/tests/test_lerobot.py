"""LeRobot v2.1 / v3.0 datasets with camera videos: every step gets exactly its own frame, errors are loud."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from abp_train.data import DatasetError, detect_format, load_episodes
from abp_train.lerobot import camera_features, camera_name, load_lerobot

from lerobot_writer import (
    EPISODE_LENGTHS,
    HEIGHT,
    WIDTH,
    expected_action,
    expected_state,
    frame_pixels,
    read_code,
    write_dataset,
    write_video,
)

V2_FRONT_1 = "videos/chunk-000/observation.images.front/episode_000001.mp4"


def assert_own_frames(episodes, cameras=("front", "wrist")) -> None:
    """Every step of every episode shows its own (episode, frame) on each camera."""
    for e, ep in enumerate(episodes.episodes):
        for c, cam in enumerate(cameras):
            got = [read_code(img) for img in ep.images[cam]]
            assert got == [(e, f, c) for f in range(len(ep))], (ep.name, cam)


@pytest.mark.parametrize(
    "version,codec",
    [("v2.1", "libx264"), ("v2.1", "mpeg4"), ("v3.0", "libx264"), ("v3.0", "libsvtav1")],
)
def test_every_step_gets_its_own_frame(tmp_path: Path, version: str, codec: str) -> None:
    root = write_dataset(tmp_path / "ds", version, codec=codec)
    assert detect_format(root) == "lerobot"
    episodes = load_episodes(root)
    assert [len(ep) for ep in episodes.episodes] == EPISODE_LENGTHS
    assert episodes.cameras == ["front", "wrist"]
    assert episodes.episodes[0].images["front"].shape == (EPISODE_LENGTHS[0], HEIGHT, WIDTH, 3)
    assert_own_frames(episodes)
    # State and action load as before, with the names of info.json.
    for e, ep in enumerate(episodes.episodes):
        frames = range(len(ep))
        np.testing.assert_allclose(ep.state, [expected_state(e, f) for f in frames], rtol=1e-6)
        np.testing.assert_allclose(ep.action, [expected_action(e, f) for f in frames], rtol=1e-6, atol=1e-7)
    assert episodes.state_names == ["ep", "frame", "joint"]
    assert episodes.action_names == ["joint_cmd", "gripper_cmd"]
    assert episodes.rate_hz == 30.0


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_frames_are_resized_at_load_time(tmp_path: Path, version: str) -> None:
    root = write_dataset(tmp_path / "ds", version)
    episodes = load_episodes(root, image_size=(32, 24))
    for ep in episodes.episodes:
        assert ep.images["front"].shape == (len(ep), 24, 32, 3) and ep.images["front"].dtype == np.uint8
    assert_own_frames(episodes)


def test_camera_names_drop_the_observation_prefix() -> None:
    assert camera_name("observation.images.front") == "front"
    assert camera_name("observation.image") == "image"
    assert camera_name("top_cam") == "top_cam"
    info = {"features": {"observation.images.front": {"dtype": "video"}, "observation.front": {"dtype": "image"}}}
    with pytest.raises(DatasetError, match="both map to camera 'front'"):
        camera_features(info)


def test_camera_selection_decodes_only_the_named_cameras(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v3.0")
    for path in (root / "videos" / "observation.images.wrist").rglob("*.mp4"):
        path.unlink()  # never opened when the wrist camera is not asked for
    episodes = load_lerobot(root, cameras=["front"])
    assert episodes.cameras == ["front"]
    assert_own_frames(episodes, cameras=("front",))
    assert load_lerobot(root, cameras=[]).cameras == []
    with pytest.raises(DatasetError, match=r"cameras \['side'\] are not in the dataset"):
        load_lerobot(root, cameras=["side"])


def test_video_path_template_of_info_json_is_used(tmp_path: Path) -> None:
    template = "media/{video_key}/c{chunk_index}/f{file_index}.mp4"
    root = write_dataset(tmp_path / "ds", "v3.0", video_path=template)
    assert (root / "media" / "observation.images.front" / "c0" / "f1.mp4").exists()
    assert_own_frames(load_episodes(root))


def test_image_features_in_parquet_are_read_as_encoded_frames(tmp_path: Path) -> None:
    from abp_train.data import decode_image

    root = write_dataset(tmp_path / "ds", "v2.1", image_key="observation.images.top")
    episodes = load_episodes(root, image_size=(32, 24))
    assert episodes.cameras == ["front", "top", "wrist"]
    for e, ep in enumerate(episodes.episodes):
        assert [read_code(decode_image(b)) for b in ep.images["top"]] == [(e, f, 3) for f in range(len(ep))]


# -------------------------------------------------------------------------------------- hostile input


def test_missing_video_file_names_the_file_and_the_episode(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v2.1")
    (root / V2_FRONT_1).unlink()
    with pytest.raises(DatasetError, match=r"episode 1 camera 'front'.*episode_000001\.mp4 is missing"):
        load_episodes(root)


@pytest.mark.parametrize(
    "damage,message",
    [
        ("truncated", r"cannot decode video .*episode_000001\.mp4: .*Invalid data"),  # the index (moov) is lost
        ("garbage", r"cannot decode video .*episode_000001\.mp4: .*Invalid data"),
        # The index survives, frames are cut off: a decoding error or too few frames, never a traceback.
        ("truncated-faststart", r"episode_000001\.mp4.*(Invalid data|fewer frames than rows)"),
    ],
)
def test_truncated_or_corrupt_video_is_a_dataset_error(tmp_path: Path, damage: str, message: str) -> None:
    root = write_dataset(tmp_path / "ds", "v2.1")
    path = root / V2_FRONT_1
    if damage == "truncated-faststart":
        write_video(path, [frame_pixels(1, f, 0) for f in range(EPISODE_LENGTHS[1])], faststart=True)
    data = path.read_bytes()
    path.write_bytes(b"\x00not an mp4" * 50 if damage == "garbage" else data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"episode 1 camera 'front'.*" + message):
        load_episodes(root)


def test_video_shorter_than_the_rows_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v2.1")
    write_video(root / V2_FRONT_1, [frame_pixels(1, f, 0) for f in range(EPISODE_LENGTHS[1] - 3)])
    with pytest.raises(DatasetError, match=r"episode 1 camera 'front'.*ends at 0\.166667 s after 6 decoded frames, but the rows need frames from 0\.000000 to 0\.266667 s"):
        load_episodes(root)


def test_timestamp_off_the_frame_grid_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v3.0")
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    ts = table.column("timestamp").to_numpy().copy()
    ts[4] += 0.01  # episode 0, frame 4: 10 ms off its frame, 100x LeRobot's tolerance
    table = table.set_column(table.column_names.index("timestamp"), "timestamp", pa.array(ts, pa.float32()))
    pq.write_table(table, path)
    with pytest.raises(DatasetError, match=r"episode 0 camera 'front'.*no frame of .*file-000\.mp4 within 0\.0001 s of timestamp 0\.143333 s \(nearest frame at 0\.133333 s\)"):
        load_episodes(root)
    # A looser tolerance accepts it and picks the nearest frame.
    episodes = load_lerobot(root, tolerance_s=0.02)
    assert read_code(episodes.episodes[0].images["front"][4]) == (0, 4, 0)


def test_timestamps_outside_the_episode_span_are_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v3.0")
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    meta = pq.read_table(path).to_pydict()
    meta["videos/observation.images.wrist/to_timestamp"][0] -= 2 / 30  # the span ends before the last rows
    pq.write_table(pa.table(meta), path)
    with pytest.raises(DatasetError, match=r"episode 0 camera 'wrist'.*row timestamps \[0\.000000, 0\.366667\] s fall outside the episode's span \[0, 0\.333333\) s"):
        load_episodes(root)


def test_video_at_another_frame_rate_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v2.1")
    write_video(root / V2_FRONT_1, [frame_pixels(1, f, 0) for f in range(EPISODE_LENGTHS[1])], fps=15)
    with pytest.raises(DatasetError, match=r"episode 1 camera 'front'.*episode_000001\.mp4 runs at 15 fps, the dataset at 30 fps"):
        load_episodes(root)


def test_v3_episode_without_video_metadata_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v3.0")
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    pq.write_table(pq.read_table(path).slice(0, 2), path)  # episode 2 loses its entry
    with pytest.raises(DatasetError, match=r"episodes \[2\] have data rows but no entry in meta/episodes"):
        load_episodes(root)


def test_video_dataset_without_timestamps_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", "v2.1")
    path = root / "data" / "chunk-000" / "episode_000000.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["timestamp"]), path)
    with pytest.raises(DatasetError, match="episode_000000.parquet: no timestamp column"):
        load_episodes(root)


def test_a_vision_policy_trains_on_lerobot_videos(tmp_path: Path) -> None:
    """LeRobot mp4 -> frames at the config's camera size -> the model's images input, for a few steps."""
    import torch

    from abp_train.train import ChunkDataset, TrainConfig, build, load_checkpoint, main

    root = write_dataset(tmp_path / "ds", "v3.0")
    config = tmp_path / "run.toml"
    config.write_text(
        'name = "lerobot-vision"\nsteps = 3\nhidden = 32\ndepth = 1\nheads = 2\nhistory_steps = 2\n'
        "horizon_steps = 6\nnum_control_points = 5\nstate_history = 2\nbatch_size = 4\nval_every = 3\n"
        'image_width = 32\nimage_height = 24\nthreads = 1\ncamera_encoder = "resnet"\n'
        "[resnet]\nchannels = [8, 8]\nblocks_per_stage = 1\nkeypoints = 4\ngroups = 4\n"
    )
    out = tmp_path / "run"
    assert main(["--config", str(config), "--data", str(root), "--out", str(out), "--no-progress"]) == 0
    model, spec, ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["step"] == 3
    assert spec.cameras == [{"name": "front", "width": 32, "height": 24}, {"name": "wrist", "width": 32, "height": 24}]
    # The images the model gets for a step are that step's own frames, at the camera size, in [0, 1].
    cfg = TrainConfig.from_toml(config)
    episodes = load_episodes(root, image_size=(32, 24))
    _, _, state_norm, action_norm = build(cfg, episodes)
    data = ChunkDataset(episodes, cfg, state_norm, action_norm, (32, 24))
    rows = torch.tensor([0, EPISODE_LENGTHS[0] + 4])  # episode 0 step 0, episode 1 step 4
    _, images, _, _ = data.batch(rows)
    assert images.shape == (2, 2, 3, 24, 32) and float(images.max()) <= 1.0
    pixels = (images.permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8).numpy()
    assert [[read_code(pixels[b, c]) for c in range(2)] for b in range(2)] == [
        [(0, 0, 0), (0, 0, 1)],
        [(1, 4, 0), (1, 4, 1)],
    ]
