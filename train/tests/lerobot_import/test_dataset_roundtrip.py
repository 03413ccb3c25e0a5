"""Sim recordings written as a LeRobot v3.0 dataset by LeRobot's own API, read back by ours and by LeRobot's.

``abp_train.lerobot_dataset`` writes an ``abp-sim record``-format directory (built here: meta.json, episode
CSVs and JPEG frame files, as the simulator writes them) with ``LeRobotDataset.create / add_frame /
save_episode / finalize``. Our reader (``abp_train.lerobot.load_lerobot``) must return, for every index,
exactly what LeRobot's ``LeRobotDataset.__getitem__`` returns: state, action and every camera's frame.
The independent source is the recording itself: state and action equal its float32 values, PNG image
frames equal its decoded JPEGs; video frames (lossy) must match LeRobot's decode exactly and be nearer to
their own recorded frame than to a neighbour's, so an off-by-one frame fails. LeRobot's loader runs with
``video_backend="pyav"`` (torchcodec's library does not load in this venv).
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from abp_train.data import load_sim_recordings
from abp_train.episode import decode_image
from abp_train.lerobot import load_lerobot
from abp_train.lerobot_dataset import write_dataset

from conftest import TRAIN

SIDE = 64
CAMERAS = ("front", "side")
STEPS = (23, 17, 30)
NAMES = ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]
RATE = 30


def _frame(episode: int, step: int, cam: int) -> np.ndarray:
    """A smooth frame with a bright square that moves 5 px a step (neighbouring frames differ a lot)."""
    yy, xx = np.mgrid[0:SIDE, 0:SIDE]
    img = np.stack([xx * 3, yy * 3, np.full_like(xx, 40 + 60 * cam + 20 * episode)], axis=-1)
    x0 = (5 * step + 7 * episode) % (SIDE - 16)
    y0 = (3 * step + 11 * cam) % (SIDE - 16)
    img[y0 : y0 + 16, x0 : x0 + 16] = [250, 240, 30]
    return img.astype(np.uint8)


def _jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def write_recording(out: Path, seed: int = 0) -> Path:
    """An ``abp-sim record``-format directory: meta.json, CSV episodes, one JPEG frame file per camera."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True)
    meta = {
        "format": "abp-sim-episodes",
        "version": 1,
        "state_names": NAMES,
        "action_names": NAMES,
        "extras": [],
        "rate_hz": float(RATE),
        "cameras": [{"name": c, "width": SIDE, "height": SIDE, "encoding": "jpeg"} for c in CAMERAS],
    }
    (out / "meta.json").write_text(json.dumps(meta))
    for e, steps in enumerate(STEPS):
        state = rng.normal(size=(steps, 7))
        action = state + rng.normal(scale=0.1, size=(steps, 7))
        header = ["time_s", *(f"state.{j}" for j in range(7)), *(f"action.{j}" for j in range(7))]
        cols: dict[str, list[str]] = {}
        for c_i, cam in enumerate(CAMERAS):
            blob, offsets = b"", []
            for t in range(steps):
                jpg = _jpeg(_frame(e, t, c_i))
                offsets.append((len(blob), len(jpg)))
                blob += jpg
            (out / f"episode_{e:06d}.{cam}.jpgs").write_bytes(blob)
            header += [f"frame.{cam}.offset", f"frame.{cam}.bytes"]
            cols[cam] = [f"{o},{n}" for o, n in offsets]
        lines = [",".join(header)]
        for t in range(steps):
            values = [repr(t / RATE), *(repr(float(v)) for v in (*state[t], *action[t]))]
            lines.append(",".join(values + [cols[c][t] for c in CAMERAS]))
        (out / f"episode_{e:06d}.csv").write_text("\n".join(lines) + "\n")
    return out


def lerobot_items(root: Path) -> list[dict]:
    """Every item LeRobot's own loader returns for the dataset at ``root``, in index order."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("abp/test", root=root, video_backend="pyav")
    return [ds[i] for i in range(len(ds))]


def as_uint8(chw) -> np.ndarray:
    """LeRobot's [3, H, W] float frame in [0, 1] as [H, W, 3] uint8; it must be k / 255 exactly."""
    scaled = chw.numpy().transpose(1, 2, 0).astype(np.float64) * 255.0
    rounded = np.round(scaled)
    assert np.abs(scaled - rounded).max() < 1e-4
    return rounded.astype(np.uint8)


def check_same(root: Path, recording: Path, lossless: bool) -> None:
    """Our reader and LeRobot's agree on every index, and both agree with the recording."""
    source = load_sim_recordings(recording)
    ours = load_lerobot(root)
    items = lerobot_items(root)
    assert [len(ep) for ep in ours.episodes] == list(STEPS)
    assert len(items) == sum(STEPS)
    assert ours.rate_hz == RATE and ours.state_names == NAMES and ours.action_names == NAMES
    i = 0
    for e, (mine, rec) in enumerate(zip(ours.episodes, source.episodes)):
        assert sorted(mine.images) == sorted(CAMERAS)
        for t in range(len(mine)):
            item = items[i]
            i += 1
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t
            theirs_state = item["observation.state"].numpy()
            theirs_action = item["action"].numpy()
            assert theirs_state.dtype == np.float32
            np.testing.assert_array_equal(mine.state[t].astype(np.float32), theirs_state)
            np.testing.assert_array_equal(mine.action[t].astype(np.float32), theirs_action)
            np.testing.assert_array_equal(theirs_state, rec.state[t].astype(np.float32))
            np.testing.assert_array_equal(theirs_action, rec.action[t].astype(np.float32))
            for cam in CAMERAS:
                frame = decode_image(mine.images[cam][t])
                theirs = as_uint8(item[f"observation.images.{cam}"])
                np.testing.assert_array_equal(frame, theirs)
                recorded = [decode_image(rec.images[cam][k]).astype(np.int16) for k in range(len(rec))]
                if lossless:
                    np.testing.assert_array_equal(frame, recorded[t])
                else:
                    err = [np.abs(frame.astype(np.int16) - r).mean() for r in recorded]
                    assert int(np.argmin(err)) == t, (e, t, cam, err)
                    assert err[t] < 4.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "sim")


def test_video_dataset_reads_as_lerobot_reads_it(recording, tmp_path):
    """The CLI's video dataset (LeRobot's default AV1 mp4s): ours equals LeRobot's loader, index by index."""
    out = tmp_path / "ds"
    run = subprocess.run(
        [sys.executable, "-m", "abp_train.lerobot_dataset", "--recordings", str(recording), "--out", str(out),
         "--repo-id", "abp/test"],
        cwd=TRAIN, capture_output=True, text=True, timeout=600,
    )
    assert run.returncode == 0, run.stderr
    assert f"wrote 3 episodes, {sum(STEPS)} frames" in run.stdout
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert {k: v["dtype"] for k, v in info["features"].items() if k.startswith("observation.images.")} == {
        "observation.images.front": "video", "observation.images.side": "video"
    }
    check_same(out, recording, lossless=False)


def test_image_dataset_is_lossless_and_reads_as_lerobot_reads_it(recording, tmp_path):
    """``use_videos=False``: PNG frames in the parquet equal the recorded JPEGs decoded, in both readers."""
    ds = write_dataset(load_sim_recordings(recording), tmp_path / "ds", "abp/test", RATE, video=False)
    assert ds.meta.total_episodes == 3
    check_same(tmp_path / "ds", recording, lossless=True)


def test_existing_out_is_refused_in_one_line(recording, tmp_path):
    """LeRobot creates the dataset directory itself: an existing one is refused, nothing written."""
    out = tmp_path / "ds"
    out.mkdir()
    run = subprocess.run(
        [sys.executable, "-m", "abp_train.lerobot_dataset", "--recordings", str(recording), "--out", str(out)],
        cwd=TRAIN, capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "exists" in run.stderr
    assert list(out.iterdir()) == []


def test_not_a_recording_is_refused_in_one_line(tmp_path):
    """A directory without the simulator's meta.json: one line, exit 2, no dataset."""
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "meta.json").write_text("{not json")
    run = subprocess.run(
        [sys.executable, "-m", "abp_train.lerobot_dataset", "--recordings", str(tmp_path / "rec"), "--out",
         str(tmp_path / "ds")],
        cwd=TRAIN, capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and run.stderr.startswith("error: ")
    assert not (tmp_path / "ds").exists()
